"""``report``: the paper's figures and an HTML page for any run folder."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import app, fail
from piezoctl.errors import PiezoctlError


class FigureFormat(str, Enum):
    """File formats of figures/."""

    png = "png"
    svg = "svg"
    pdf = "pdf"


@app.command()
def report(
    run_dir: Annotated[Path, typer.Argument(help="Run folder (calibrate, simulate, compare, identify or a hardware "
                                                 "session).", show_default=False)],
    fmt: Annotated[FigureFormat, typer.Option("--format", "-f", help="Format of the files in figures/.")]
    = FigureFormat.png,
) -> None:
    """Write RUN_DIR/report.html (self-contained) and RUN_DIR/figures/ from whatever the run folder holds."""
    from piezoctl.report import write_report

    try:
        page = write_report(run_dir, fmt.value)
    except PiezoctlError as exc:
        fail(exc)
    n = len(list((run_dir / "figures").glob(f"*.{fmt.value}")))
    typer.echo(f"wrote {page} ({n} figures in {run_dir / 'figures'})")
