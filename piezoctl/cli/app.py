"""The Typer application and what its commands share: options, error mapping, config loading.

Commands compute through :mod:`piezoctl.experiment` and write through
:mod:`piezoctl.io`; a command module only parses options, prints and maps
errors to exit codes.  A user's mistake (a bad config, an out-of-range
option, a missing file) is one line on stderr and a non-zero exit code,
never a traceback.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from piezoctl import __version__
from piezoctl.errors import PiezoctlError

app = typer.Typer(
    name="piezoctl",
    help="Experiment runner for observer-based repetitive-learning control of piezo nanopositioning stages.",
    no_args_is_help=True,
    add_completion=False,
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
        typer.echo(f"piezoctl {__version__}")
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
    from piezoctl.config import Config, default_gains, dump_config, load_config

    cfg = Config(gains=default_gains()) if config is None else load_config(config)
    return cfg, dump_config(cfg)
