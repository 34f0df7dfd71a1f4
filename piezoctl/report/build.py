"""Which figures a run folder allows, and writing them with the page.

:func:`plan_figures` decides from the data alone; :func:`write_report` draws
each figure in turn (one in memory at a time), saves it to ``figures/`` and
embeds it in ``report.html``.  The report is written beside the data in a
hidden staging folder and moved into place at the end, so a failed report
leaves the previous one (if any) intact.
"""

from __future__ import annotations

import base64
import io
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from piezoctl.errors import DataError
from piezoctl.report import figures_model as fm
from piezoctl.report import figures_tracking as ft
from piezoctl.report.html import FigureEntry, render_page
from piezoctl.report.loaders import RunFolder, grid_runs, load_run_folder
from piezoctl.report.openloop import calibration_open_loop, config_from_text, open_loops
from piezoctl.report.style import display_name

FORMATS = ("png", "svg", "pdf")
DPI = 150
MIME = {"png": "image/png", "svg": "image/svg+xml"}


@dataclass
class PlannedFigure:
    """A figure to draw: where it goes on the page and how to make it."""

    section: str
    name: str
    caption: str
    make: Callable[[], object]


def _slug(x: float) -> str:
    return f"{x:g}".replace(".", "p").replace("-", "m")


def _omegas(rf: RunFolder, cfg) -> list[float]:
    ws = sorted({r.omega_rad_s for r in rf.runs})
    if not ws and cfg is not None:
        ws = sorted(set(cfg.reference.omega_rad_s))
    return ws


def plan_figures(rf: RunFolder) -> tuple[list[PlannedFigure], list[str]]:
    """The figures the folder's data allow, in page order, and notes on what was left out.

    Parameters
    ----------
    rf : RunFolder

    Returns
    -------
    figures : list of PlannedFigure
    notes : list of str
    """
    plan: list[PlannedFigure] = []
    notes: list[str] = []
    cfg, cfg_problem = config_from_text(rf.config_yaml)
    omegas = _omegas(rf, cfg)
    if rf.frf is not None:
        plan.append(PlannedFigure("Identification", "bode", "Measured frequency response (points) with the fitted "
                                  "model (line): magnitude, phase and coherence.", lambda: fm.bode_figure(rf.frf)))
    if rf.identify_traces and {"t", "u", "y"} <= set(rf.identify_traces):
        plan.append(PlannedFigure("Identification", "identify-traces", "Identification input and output.",
                                  lambda: fm.identify_traces_figure(rf.identify_traces)))
    loops: dict = {}
    if rf.hysteresis is not None or rf.runs:
        loops, note = open_loops(cfg, omegas, rf.hysteresis, rf.device_simulated, cfg_problem)
        notes.append(note)
    h = rf.hysteresis
    if h is not None:
        cal = calibration_open_loop(h)
        extra = []
        if cfg is not None and rf.device_simulated:
            from piezoctl.report.openloop import simulate_open_loop

            extra = [simulate_open_loop(cfg, 0.5 * h.omega_rad_s, h.attrs)]
            if cal is None:
                extra.append(simulate_open_loop(cfg, h.omega_rad_s, h.attrs))
        slow_and_run = extra + [lp for lp in loops.values() if lp.source != "calibration loop"]
        if cal is not None or slow_and_run:
            plan.append(PlannedFigure(
                "Calibration", "hysteresis-loops",
                "Open-loop hysteresis loops, input against output (Fig 1-2 style): slow loops coincide (static "
                "hysteresis); faster ones widen with the dynamics.",
                lambda: fm.calibration_loops_figure(cal, slow_and_run)))
        ws = sorted({h.omega_rad_s, *omegas})
        plan.append(PlannedFigure(
            "Calibration", "static-hysteresis",
            f"Periodic static hysteresis function H of eq (6) at ω = {', '.join(f'{w:g}' for w in ws)} rad/s (Fig 3).",
            lambda: fm.static_hysteresis_figure(h, ws)))
    grid = grid_runs(rf.runs)
    if len(grid) < len(rf.runs):
        notes.append(f"{len(rf.runs)} runs in traces.h5: figures show one per (controller, ω), "
                     f"{len(grid)} in all; the table lists every run.")
    for r in grid:
        parts = " and its parts u1, u2, u3" if "u1" in _dataset_names(r) else ""
        plan.append(PlannedFigure(
            "Tracking runs", f"tracking-{r.controller}-w{_slug(r.omega_rad_s)}",
            f"{display_name(r.controller)} at {r.omega_rad_s:g} rad/s: reference and output, tracking error, "
            f"control input{parts} (Fig 6, 10-12).", lambda r=r: ft.tracking_figure(r)))
        if set(ft.TIMING_DATASETS) & _dataset_names(r):
            plan.append(PlannedFigure("Tracking runs", f"timing-{r.controller}-w{_slug(r.omega_rad_s)}",
                                      f"Real-time timing of {r.name}: lateness and compute time per sample.",
                                      lambda r=r: ft.timing_figure(r)))
    by_w: dict[float, list] = {}
    for r in grid:
        by_w.setdefault(r.omega_rad_s, []).append(r)
    for w, rs in sorted(by_w.items()):
        if len(rs) >= 2:
            plan.append(PlannedFigure(
                "Comparisons", f"compare-w{_slug(w)}",
                f"The controllers at {w:g} rad/s: outputs and errors overlaid, zoomed at a peak (Fig 7-8, 13-15).",
                lambda rs=rs: ft.comparison_figure(rs)))
    for w, rs in sorted(by_w.items()):
        closed = next((r for r in rs if r.controller == "proposed"), None)
        if closed is None:
            closed = min(rs, key=lambda r: r.metric("mae_um") or float("inf"))
        ol = loops.get(w)
        plan.append(PlannedFigure(
            "Hysteresis compensation", f"loops-w{_slug(w)}",
            f"Hysteresis loops at {w:g} rad/s, open loop and closed loop with {display_name(closed.controller)} "
            "(Fig 16-18).", lambda ol=ol, closed=closed: ft.loops_figure(ol, closed)))
    if rf.mae_rows:
        keys = {r.name for r in grid} if len(grid) < len(rf.runs) else None
        plan.append(PlannedFigure("MAE against ω", "mae-vs-omega",
                                  "MAE against ω per controller (log axes), with the paper's values.",
                                  lambda: ft.mae_figure(rf.mae_rows, keys)))
    return plan, notes


def _dataset_names(run) -> set:
    import h5py

    with h5py.File(run.path, "r") as f:
        return set(f["runs"][run.name])


def _encode(fig, fmt: str, path: Path) -> str:
    """Save ``fig`` to ``path`` and return a data URI for the page (PNG for a PDF)."""
    fig.savefig(path, format=fmt, dpi=DPI)
    if fmt in MIME:
        data, mime = path.read_bytes(), MIME[fmt]
    else:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI)
        data, mime = buf.getvalue(), "image/png"
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def write_report(run_dir: Path, fmt: str = "png") -> Path:
    """Write ``run_dir/report.html`` and ``run_dir/figures/`` for any run folder.

    Parameters
    ----------
    run_dir : Path
        A folder written by calibrate, simulate, compare, identify or a
        hardware session.
    fmt : {"png", "svg", "pdf"}
        Format of the files in figures/ (the page embeds PNG for PDF).

    Returns
    -------
    Path
        The report.html written.

    Raises
    ------
    DataError
        Unknown format, not a run folder, unreadable data, or a folder that
        cannot be written.
    """
    if fmt not in FORMATS:
        raise DataError(f"--format = {fmt!r} unknown; allowed: {', '.join(FORMATS)}")
    run_dir = Path(run_dir)
    rf = load_run_folder(run_dir)
    plan, notes = plan_figures(rf)
    stage = run_dir / f".report.partial-{os.getpid()}"
    try:
        shutil.rmtree(stage, ignore_errors=True)
        (stage / "figures").mkdir(parents=True)
        entries = []
        for p in plan:
            fig = p.make()
            file = Path("figures") / f"{p.name}.{fmt}"
            entries.append(FigureEntry(p.section, p.name, p.caption, _encode(fig, fmt, stage / file), file.as_posix()))
            fig.clear()
        (stage / "report.html").write_text(render_page(rf, entries, notes), encoding="utf-8")
        old = run_dir / f".figures.old-{os.getpid()}"
        if (run_dir / "figures").exists():
            os.rename(run_dir / "figures", old)
        os.rename(stage / "figures", run_dir / "figures")
        os.replace(stage / "report.html", run_dir / "report.html")
        shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        raise DataError(f"{run_dir}: cannot write the report ({exc.strerror or exc})") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return run_dir / "report.html"
