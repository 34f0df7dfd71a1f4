"""The ``piezoctl`` command line: one thin module per command, all on one Typer app.

To add a command, write ``piezoctl/cli/<name>.py`` decorating a function with
``@app.command()`` (``from piezoctl.cli.app import app``) and import it below.
"""

from piezoctl.cli import (  # noqa: F401  (register commands)
    check,
    compare,
    identify,
    recover,
    report,
    rtcheck,
    schema,
    simulate,
    track,
    tune,
    warmup,
)
from piezoctl.cli.app import app


def main() -> None:
    """Console-script entry point."""
    app()


__all__ = ["app", "main"]
