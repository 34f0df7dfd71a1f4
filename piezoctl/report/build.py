"""Which figures a run folder allows, and writing them with the page.

:func:`plan_figures` decides from the data alone, and simulates nothing;
:func:`write_report` draws the figures (on a pool of forked workers when the
caller gives one, the figures that run the simulator here meanwhile; else one
after another), saves them to ``figures/`` and embeds them in ``report.html``.
The report is written beside the data in a hidden staging folder and moved
into place at the end, so a failed report leaves the previous one (if any)
intact.
"""

from __future__ import annotations

import base64
import gc
import io
import os
import shutil
import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import matplotlib

from piezoctl.errors import DataError
from piezoctl.report import figures_model as fm
from piezoctl.report import figures_tracking as ft
from piezoctl.report.html import FigureEntry, render_page
from piezoctl.report.loaders import RunFolder, grid_runs, load_run_folder
from piezoctl.report.openloop import DeferredOpenLoops, calibration_open_loop, config_from_text
from piezoctl.report.style import DPI, STYLE, display_name, set_omegas

FORMATS = ("png", "svg", "pdf")
MIME = {"png": "image/png", "svg": "image/svg+xml"}
#: zlib level 3 instead of 6: a third of the encoding time for ~10 % larger files.
PNG_COMPRESS_LEVEL = 3
#: Palette size of the figures' PNG files (see :func:`png_bytes`).
PNG_COLOURS = 256


@dataclass
class PlannedFigure:
    """A figure to draw: where it goes on the page and how to make it."""

    section: str
    name: str
    caption: str
    make: Callable[[], Any]
    #: Drawn in the planning process, never on a worker: it runs the simulator's kernels (the open loops, eq
    #: 6's look-up), which cost a start (~0.6 s, numba's first dispatch) that process then pays once, while the
    #: workers draw the runs, instead of every worker paying it.
    local: bool = False


def _slug(x: float) -> str:
    return f"{x:g}".replace(".", "p").replace("-", "m")


def _omegas(rf: RunFolder, cfg) -> list[float]:
    ws = sorted({r.omega_rad_s for r in rf.runs})
    if not ws and cfg is not None:
        ws = sorted(set(cfg.reference.omega_rad_s))
    return ws


def plan_figures(rf: RunFolder) -> tuple[list[PlannedFigure], list[str]]:
    """The figures the folder's data allow, in page order, and notes on what was left out.

    Also fixes the colour of every ω the figures show (:func:`~piezoctl.report.style.set_omegas`).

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
    _plan_identification(rf, plan)
    loops = None
    if rf.hysteresis is not None or rf.runs:
        loops = DeferredOpenLoops(cfg, omegas, rf.hysteresis, rf.device_simulated, cfg_problem, notes)
    shown = set(omegas)
    if rf.hysteresis is not None:
        shown |= _plan_calibration(rf, cfg, omegas, loops, plan)
    grid = grid_runs(rf.runs)
    if len(grid) < len(rf.runs):
        notes.append(f"{len(rf.runs)} runs in traces.h5: figures show one per (controller, ω), "
                     f"{len(grid)} in all; the table lists every run.")
    _plan_runs(grid, plan)
    _plan_comparisons(grid, loops, plan)
    if rf.mae_rows:
        keys = {r.name for r in grid} if len(grid) < len(rf.runs) else None
        plan.append(PlannedFigure("MAE against ω", "mae-vs-omega",
                                  "MAE against ω per controller (log axes), with the paper's values.",
                                  lambda: ft.mae_figure(rf.mae_rows, keys)))
    set_omegas(shown)
    return plan, notes


def _plan_identification(rf: RunFolder, plan: list[PlannedFigure]) -> None:
    if rf.frf is not None:
        plan.append(PlannedFigure("Identification", "bode", "Measured frequency response (points) with the fitted "
                                  "model (line): magnitude, phase and coherence.", lambda: fm.bode_figure(rf.frf)))
    if rf.identify_traces and {"t", "u", "y"} <= set(rf.identify_traces):
        plan.append(PlannedFigure("Identification", "identify-traces", "Identification input and output.",
                                  lambda: fm.identify_traces_figure(rf.identify_traces)))


def _plan_calibration(rf: RunFolder, cfg, omegas: list[float], loops: DeferredOpenLoops | None,
                      plan: list[PlannedFigure]) -> set:
    """The calibration's figures; returns the ω (rad/s) they show."""
    h = rf.hysteresis
    assert h is not None and loops is not None
    cal = calibration_open_loop(h)
    simulated = cfg is not None and rf.device_simulated
    slow = [0.5 * h.omega_rad_s] + ([h.omega_rad_s] if cal is None else []) if simulated else []

    def calibration_loops():
        from piezoctl.report.openloop import simulate_open_loop

        extra = [simulate_open_loop(cfg, w, h.attrs) for w in slow]
        run = [lp for lp in loops.get().values() if lp.source != "calibration loop"]
        return fm.calibration_loops_figure(cal, extra + run)

    if cal is not None or simulated:  # simulated: the slow loops at least
        plan.append(PlannedFigure(
            "Calibration", "hysteresis-loops",
            "Open-loop hysteresis loops, input against output (Fig 1-2 style): slow loops coincide (static "
            "hysteresis); faster ones widen with the dynamics.", calibration_loops, local=True))
    ws = sorted({h.omega_rad_s, *omegas})
    plan.append(PlannedFigure(
        "Calibration", "static-hysteresis",
        f"Periodic static hysteresis function H of eq (6) at ω = {', '.join(f'{w:g}' for w in ws)} rad/s (Fig 3).",
        lambda: fm.static_hysteresis_figure(h, ws), local=True))
    return set(ws) | set(slow)


def _plan_runs(grid: list, plan: list[PlannedFigure]) -> None:
    for r in grid:
        names = _dataset_names(r)
        parts = " and its parts u1, u2 and u3 (u3, the learning term, on its own axis)" if "u1" in names else ""
        plan.append(PlannedFigure(
            "Tracking runs", f"tracking-{r.controller}-w{_slug(r.omega_rad_s)}",
            f"{display_name(r.controller)} at {r.omega_rad_s:g} rad/s: reference and output, tracking error "
            f"(min..max and mean |e| per period over the run), control input{parts}; left the whole run, right "
            "its last period (Fig 6, 10-12).", partial(ft.tracking_figure, r, reuse=True)))
        if set(ft.TIMING_DATASETS) & names:
            plan.append(PlannedFigure("Tracking runs", f"timing-{r.controller}-w{_slug(r.omega_rad_s)}",
                                      f"Real-time timing of {r.name}: lateness and compute time per sample.",
                                      partial(ft.timing_figure, r)))


def _loops_figure(loops: DeferredOpenLoops | None, omega_rad_s: float, closed):
    return ft.loops_figure(loops.get().get(omega_rad_s) if loops is not None else None, closed)


def _plan_comparisons(grid: list, loops: DeferredOpenLoops | None, plan: list[PlannedFigure]) -> None:
    by_w: dict[float, list] = {}
    for r in grid:
        by_w.setdefault(r.omega_rad_s, []).append(r)
    for w, rs in sorted(by_w.items()):
        if len(rs) >= 2:
            plan.append(PlannedFigure(
                "Comparisons", f"compare-w{_slug(w)}",
                f"The controllers at {w:g} rad/s: outputs and errors overlaid, zoomed at a peak (Fig 7-8, 13-15).",
                partial(ft.comparison_figure, rs)))
    for w, rs in sorted(by_w.items()):
        closed = next((r for r in rs if r.controller == "proposed"), None)
        if closed is None:
            closed = min(rs, key=lambda r: r.metric("mae_um") or float("inf"))
        plan.append(PlannedFigure(
            "Hysteresis compensation", f"loops-w{_slug(w)}",
            f"Hysteresis loops at {w:g} rad/s, open loop and closed loop with {display_name(closed.controller)} "
            "(Fig 16-18).", partial(_loops_figure, loops, w, closed), local=True))


def _dataset_names(run) -> set:
    """The run's datasets, as listed when the folder was loaded (nothing is read)."""
    return set(run.traces)


def png_bytes(fig) -> bytes:
    """``fig`` drawn by Agg at its own dpi, as a PNG file's bytes.

    An opaque figure (alpha 255 in every pixel, as the report's white figures
    are) is stored with a palette of 256 colours chosen for it (Pillow's fast
    octree quantizer): plots are a few line colours on white, and only the
    anti-aliased edges between them take in-between shades, so the image is
    the one matplotlib draws to the eye (PSNR ~45 dB against it on the report's
    figures) in a third of the bytes, and a third of the time to encode
    (PNG filtering and deflate run over one byte a pixel instead of four).
    Anything not opaque is kept as RGBA, exactly.
    """
    import numpy as np
    from matplotlib import __version__ as mpl_version
    from PIL import Image, PngImagePlugin

    from piezoctl import __version__

    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    if np.all(rgba[..., 3] == 255):
        image = Image.fromarray(np.ascontiguousarray(rgba[..., :3])).quantize(PNG_COLOURS,
                                                                              method=Image.Quantize.FASTOCTREE)
    else:
        image = Image.fromarray(rgba)
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"piezoctl {__version__} (matplotlib {mpl_version})")
    buf = io.BytesIO()
    image.save(buf, format="png", compress_level=PNG_COMPRESS_LEVEL, dpi=(fig.dpi, fig.dpi), pnginfo=info)
    return buf.getvalue()


def _encode(fig, fmt: str, path: Path) -> str:
    """Save ``fig`` to ``path`` and return a data URI for the page (PNG for a PDF)."""
    if fmt == "png":
        data = png_bytes(fig)
        path.write_bytes(data)
    else:
        fig.savefig(path, format=fmt, dpi=DPI)
        data = path.read_bytes() if fmt in MIME else png_bytes(fig)
    return f"data:{MIME.get(fmt, 'image/png')};base64," + base64.b64encode(data).decode("ascii")


#: The plan being drawn.  A forked worker inherits it (figures are closures over loaded data,
#: which do not pickle); tasks name figures by their index in it.
_PLAN: list[PlannedFigure] = []
#: Fewest figures worth a pool of worker processes.
POOL_FROM_FIGURES = 4
#: Figures drawn between two collections of their reference cycles.
COLLECT_EVERY = 6
_DRAWN = [0]


def render_figure(index: int, fmt: str, stage_dir: str) -> tuple[int, str]:
    """Draw figure ``index`` of the current plan into ``stage_dir/figures``; ``(index, data URI)``.

    The cyclic garbage collector is held off while the figure is built and
    saved (matplotlib allocates tens of thousands of short-lived objects, and
    collections scanning the loaded data took half the drawing time); the
    figures' own cycles are collected every :data:`COLLECT_EVERY` figures.
    """
    p = _PLAN[index]
    enabled = gc.isenabled()
    gc.disable()
    try:
        fig = p.make()
        with matplotlib.rc_context(STYLE):  # type: ignore[arg-type]  # the draw-time settings: paths, text
            uri = _encode(fig, fmt, Path(stage_dir) / "figures" / f"{p.name}.{fmt}")
        del fig  # not fig.clear(): it empties every Axes (~8 ms each) only to drop them; the collection below frees it
    finally:
        if enabled:
            gc.enable()
    _DRAWN[0] += 1
    if _DRAWN[0] % COLLECT_EVERY == 0:  # a collection costs ~0.1 s: free the figures' cycles in batches
        gc.collect(1)
    return index, uri


class _Tally:
    """``progress(done, total)`` over figures finished in this process and on the workers (thread-safe)."""

    def __init__(self, total: int, progress: Callable[[int, int], None] | None) -> None:
        self.total, self.progress, self.done = total, progress, 0
        self.lock = threading.Lock()
        if progress:
            progress(0, total)

    def tick(self) -> None:
        with self.lock:
            self.done += 1
            if self.progress:
                self.progress(self.done, self.total)


def _collect(results, uris: list[str], tally: _Tally, errors: list[BaseException]) -> None:
    """Store the workers' data URIs as they arrive (run in a thread while this process draws its own)."""
    try:
        for i, uri in results:
            uris[i] = uri
            tally.tick()
    except BaseException as exc:  # noqa: BLE001  (re-raised by the main thread)
        errors.append(exc)


def _draw_all(plan: list[PlannedFigure], fmt: str, stage: Path, make_pool: Callable[[], Any] | None,
              progress: Callable[[int, int], None] | None) -> list[str]:
    """Data URIs of every planned figure, in plan order.

    With a pool (when at least :data:`POOL_FROM_FIGURES` figures can go to
    it), the workers draw every figure not marked ``local`` while this process
    draws the local ones (simulating the open loops they need) and a thread
    collects the workers' results; without one, all are drawn here in order.
    """
    _PLAN[:] = plan
    gc.freeze()  # the loaded data and modules: never scanned again, never copied into forked workers by it
    uris = [""] * len(plan)
    remote = [i for i, p in enumerate(plan) if not p.local]
    pool = make_pool() if make_pool is not None and len(remote) >= POOL_FROM_FIGURES else None
    here = [i for i, p in enumerate(plan) if pool is None or p.local]
    tally = _Tally(len(plan), progress)
    errors: list[BaseException] = []
    collector = None
    try:
        if pool is not None:
            results = pool.map_unordered(render_figure, [(i, fmt, str(stage)) for i in remote])  # forks here
            collector = threading.Thread(target=_collect, args=(results, uris, tally, errors), daemon=True)
            collector.start()
        for i in here:
            uris[i] = render_figure(i, fmt, str(stage))[1]
            tally.tick()
        if collector is not None:
            collector.join()
            if errors:
                raise errors[0]
    finally:
        if pool is not None:
            pool.close()
        if collector is not None:
            collector.join()
        _PLAN.clear()
        gc.unfreeze()
    return uris


def write_report(run_dir: Path, fmt: str = "png", *, make_pool: Callable[[], Any] | None = None,
                 progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``run_dir/report.html`` and ``run_dir/figures/`` for any run folder.

    Parameters
    ----------
    run_dir : Path
        A folder written by calibrate, simulate, compare, identify or a
        hardware session.
    fmt : {"png", "svg", "pdf"}
        Format of the files in figures/ (the page embeds PNG for PDF).
    make_pool : callable, optional
        Returns an executor (``map_unordered(fn, tasks)``, ``close()``, as in
        :mod:`piezoctl.batch.executors`) whose workers are forked after it is
        called; the figures not marked ``local`` are drawn on it when there
        are at least :data:`POOL_FROM_FIGURES` of them, the local ones here
        at the same time.  None: all drawn one after another here.
    progress : callable, optional
        ``progress(done, total)`` over the figures.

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
        uris = _draw_all(plan, fmt, stage, make_pool, progress)
        entries = [FigureEntry(p.section, p.name, p.caption, uri, f"figures/{p.name}.{fmt}")
                   for p, uri in zip(plan, uris, strict=True)]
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
