"""The Typer application and what its commands share: options, error mapping, config loading.

Commands compute through :mod:`piezoctl.experiment` and write through
:mod:`piezoctl.io`; a command module only parses options, prints and maps
errors to exit codes.  A user's mistake (a bad config, an out-of-range
option, a missing file) is one line on stderr and a non-zero exit code,
never a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

try:  # recent typer carries its own copy of click, whose exceptions are the ones raised
    from typer._click import exceptions as click
except ImportError:  # pragma: no cover - typer on the real click
    from click import exceptions as click  # type: ignore[no-redef]

import piezoctl
from piezoctl.errors import PiezoctlError

#: Exit code of every user error: a bad option value, a bad config, a missing file.
USAGE_EXIT = 2


class OneLineErrors(TyperGroup):
    """The command group, printing every usage error as one ``error: ...`` line on stderr, exit 2.

    Click reports a bad option value with its usage block and a hint on three
    lines; piezoctl's own errors are one line.  Both now read the same, in a
    terminal, a log or CI (``-h`` still prints the usage).
    """

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True, windows_expand_args: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        try:
            code = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except click.NoArgsIsHelpError as exc:
            exc.show()  # `piezoctl` alone: the help, as before
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            where = f" (see '{exc.ctx.command_path} -h')" if exc.ctx is not None else ""
            typer.echo(f"error: {' '.join(exc.format_message().split())}{where}", err=True)
            sys.exit(USAGE_EXIT)
        except click.ClickException as exc:
            typer.echo(f"error: {' '.join(exc.format_message().split())}", err=True)
            sys.exit(exc.exit_code)
        except typer.Abort:
            typer.echo("error: aborted", err=True)
            sys.exit(130)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    name="piezoctl",
    cls=OneLineErrors,
    help="Experiment runner for observer-based repetitive-learning control of piezo nanopositioning stages.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish, PowerShell
    context_settings={"help_option_names": ["-h", "--help"]},
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain one-line usage errors, also in logs and CI
)


class ControllerName(str, Enum):
    """The paper's controllers, and the PID baseline."""

    emk = "emk"
    observer = "observer"
    proposed = "proposed"
    pid = "pid"


ConfigArg = Annotated[
    Path | None,
    typer.Argument(help="Experiment config (YAML). Omitted: the paper's set-up on the built-in virtual stage.",
                   show_default=False),
]
OutOpt = Annotated[
    Path | None,
    typer.Option("--out", help="Run folder to create (new or empty). Default: runs/<time>-<config>-..."),
]


def bounded(name: str, unit: str, lo: float, hi: float):
    """Option callback refusing values outside [lo, hi], naming the value, the limits and the unit."""

    def check(value: float | None) -> float | None:
        if value is not None and not (lo <= value <= hi):
            raise typer.BadParameter(f"{name} = {value:g} {unit} outside {lo:g} {unit} <= {name} <= {hi:g} {unit}")
        return value

    return check


ControllerOpt = Annotated[ControllerName, typer.Option("--controller", "-c", help="Control law.")]
OmegaOpt = Annotated[float | None, typer.Option(
    "--omega", "-w", callback=bounded("omega", "rad/s", 1e-3, 1e4),
    help="Reference angular velocity, rad/s (0.001..10000). Default: the config's first.")]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"piezoctl {piezoctl.__version__}")  # read only when asked (importlib.metadata)
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """piezoctl: identify, calibrate and control a piezo stage (virtual by default)."""


def fail(exc: PiezoctlError) -> None:
    for line in str(exc).splitlines() or [type(exc).__name__]:
        typer.echo(f"error: {line}", err=True)
    raise typer.Exit(code=exc.exit_code)


def load(config: Path | None):
    from piezoctl.config import Config, dump_config, load_config

    cfg = Config() if config is None else load_config(config)  # Config(): the paper's set-up, Table 1 gains
    return cfg, dump_config(cfg)
