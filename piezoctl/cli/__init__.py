"""The ``piezoctl`` command line: one thin module per command, all on one Typer app.

To add a command, write ``piezoctl/cli/<name>.py`` decorating a function with
``@app.command()`` (``from piezoctl.cli.app import app``) and import it below.
"""

from piezoctl.cli import check, compare, identify, report, rtcheck, simulate, track, tune  # noqa: F401  (register commands)
from piezoctl.cli.app import app


def main() -> None:
    """Console-script entry point."""
    app()


__all__ = ["app", "main"]
