"""``report``: the paper's figures and an HTML page for any run folder."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import app, fail
from piezoctl.cli.progress import Progress, make_progress, report_pool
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
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress; print only the page written.")] = False,
) -> None:
    """Write RUN_DIR/report.html (self-contained) and RUN_DIR/figures/ from whatever the run folder holds."""
    progress = make_progress("report", "figures", quiet)
    try:
        page = build_report(run_dir, fmt.value, progress)
    except PiezoctlError as exc:
        fail(exc)
    if quiet:
        typer.echo(str(page))
        return
    n = len(list((run_dir / "figures").glob(f"*.{fmt.value}")))
    typer.echo(f"wrote {page} ({n} figures in {run_dir / 'figures'})")


def build_report(run_dir: Path, fmt: str = "png", progress: Progress | None = None) -> Path:
    """:func:`piezoctl.report.write_report` with its figures drawn on forked workers, progress on stderr."""
    from piezoctl.report import write_report

    try:
        return write_report(run_dir, fmt, make_pool=report_pool(), progress=progress)
    finally:
        if progress is not None:
            progress.stop()


def write_report_or_warn(folder: Path, quiet: bool = False) -> None:
    """Add report.html to a finished run folder; a failure warns (stderr) and keeps the run's data."""
    try:
        page = build_report(folder, progress=make_progress("report", "figures", quiet))
    except PiezoctlError as exc:
        warn_no_report(folder, str(exc))
        return
    if not quiet:
        typer.echo(f"wrote {page}")


def warn_no_report(folder: Path, why: str) -> None:
    """The one warning of a run folder left without its report (its data is kept)."""
    typer.echo(f"warning: no report for {folder}: {why}", err=True)
