"""Figures of tracking runs: Figures 6-8, 10-18 of the paper, and the MAE against ω.

Every function takes data objects from :mod:`piezoctl.report.loaders` (or
:class:`~piezoctl.report.openloop.OpenLoop`) and returns a
:class:`matplotlib.figure.Figure`; nothing is shown or saved here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from piezoctl.paper import paper_mae_um
from piezoctl.report.decimate import minmax_envelope, period_envelope
from piezoctl.report.loaders import TrackingRun
from piezoctl.report.openloop import OpenLoop
from piezoctl.report.style import (
    COLORS,
    E_LABEL,
    PART_COLORS,
    T_LABEL,
    U_LABEL,
    X_LABEL,
    color,
    display_name,
    new_figure,
    omega_color,
    place_legend,
    styled,
)

#: Plain Unicode, not mathtext: parsing "$u_1$" costs ~12 ms a label at every draw.
PART_LABELS = {"u1": "u₁ state feedback (eq 19)", "u2": "u₂ hysteresis feedforward (eq 20)",
               "u3": "u₃ repetitive learning (eq 21)"}


def headroom(ax, frac: float = 0.22) -> None:
    """Raise the top of the y-axis by ``frac`` of its span, room for a legend above the data."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + frac * (hi - lo))


def _title(run: TrackingRun) -> str:
    mae = run.metric("mae_um")
    tail = f", MAE = {mae:.4g} µm" if mae is not None else ""
    return f"{display_name(run.controller)} at ω = {run.omega_rad_s:g} rad/s{tail}"


def line(ax, t, y, **kwargs):
    """``ax.plot`` of a long trace through its min/max envelope per pixel column (every peak kept)."""
    return ax.plot(*minmax_envelope(t, y), **kwargs)


def envelope_band(ax, t, y, period_s: float, color: str, label: str | None = None, mean_label: str | None = None):
    """The per-period min..max band of ``y`` (and its mean |y| per period as a line) over a whole run."""
    env = period_envelope(t, y, period_s)
    tl, lo = env.steps("lo")
    _, hi = env.steps("hi")
    ax.fill_between(tl, lo, hi, color=color, alpha=0.28, lw=0, label=label)
    ax.plot(tl, lo, color=color, lw=0.6)
    ax.plot(tl, hi, color=color, lw=0.6)
    if mean_label is not None:
        ax.plot(*env.steps("mean_abs"), color=color, lw=1.4, ls="--", label=mean_label)
    return env


def last_period(run: TrackingRun) -> tuple[float, float]:
    """The last full period of the run, s (all of it if shorter than a period)."""
    t = run.traces["t"]
    return max(float(t[0]), float(t[-1]) - run.period_s), float(t[-1])


def _zoomed(ax, t, y, lo, hi, **kwargs):
    sel = (t >= lo) & (t <= hi)
    return ax.plot(t[sel], y[sel], **kwargs)


#: Tracking-figure layouts already built in this process, by their rows (see ``reuse``).
_LAYOUTS: dict[tuple, Figure] = {}


def _tracking_layout(rows: list[tuple[str, str]], reuse: bool) -> Figure:
    """The tracking figure's empty axes: built once per layout and emptied for each run when ``reuse``.

    A new Axes costs ~25 ms and its ticks ~3 ms each to create; an emptied one
    keeps them.  The emptied figure is marked ``piezoctl_reused`` (whoever saves
    it must not ``clear()`` it).
    """
    key = tuple(k for k, _ in rows)
    fig = _LAYOUTS.get(key) if reuse else None
    if fig is not None:
        for ax in fig.axes:
            for artist in [*ax.lines, *ax.collections, *ax.patches, *ax.texts]:
                artist.remove()
            legend = ax.get_legend()
            if legend is not None:
                legend.remove()
            ax.set_title("")
            ax.relim()
            ax.set_autoscale_on(True)
        return fig
    n = 2 + len(rows)
    height = 1.8 * n + 1.1
    fig = new_figure(10.0, height, top_in=0.5, left_in=0.85)
    gap_in = 0.55  # between the zoomed rows (their time labels) and the rows below
    outer = fig.add_gridspec(2, 1, height_ratios=[2.0, len(rows)], hspace=gap_in / ((height - 1.05 - gap_in) / 2))
    top = outer[0].subgridspec(2, 2, width_ratios=[2.5, 1.0], hspace=0.16, wspace=0.2)
    bottom = outer[1].subgridspec(len(rows), 1, hspace=0.16)
    for i in range(2):
        fig.add_subplot(top[i, 0]), fig.add_subplot(top[i, 1])
    for i in range(len(rows)):
        fig.add_subplot(bottom[i, 0])
    if reuse:
        fig.piezoctl_reused = True  # type: ignore[attr-defined]
        _LAYOUTS[key] = fig
    return fig


@styled
def tracking_figure(run: TrackingRun, reuse: bool = False) -> Figure:
    """One run over its whole length, with its last period zoomed (Fig 6, 10-12).

    Parameters
    ----------
    run : TrackingRun
        Uses ``t`` (s), ``x_d``, ``x``, ``e`` (µm), ``u`` (V) and, where
        present, ``u1``, ``u2`` (V) in a fourth row and ``u3`` (V) in a fifth,
        on its own axis (it is ~1 % of u).

    Returns
    -------
    Figure
        Rows: position (reference and output) and tracking error (the whole
        run as the min..max band and mean |e| per period), each beside its
        last period sample by sample (shaded on the left); then u and the
        parts of u over the whole run.  With ``reuse``, the same Figure
        object (emptied) for every run of the same layout in this process:
        save it before drawing the next.
    """
    tr = run.traces
    t = tr["t"]
    rows = [("u", U_LABEL)]
    if "u1" in tr or "u2" in tr:
        rows.append(("u12", "u₁, u₂ (V)"))
    if "u3" in tr:
        rows.append(("u3", "u₃ learning (V)"))
    fig = _tracking_layout(rows, reuse)
    ax_x, z_x, ax_e, z_e, *lower = fig.axes
    lo, hi = last_period(run)
    c = color(run.controller)
    _tracking_row(ax_x, z_x, "x", tr, run, lo, hi, c)
    _tracking_row(ax_e, z_e, "e", tr, run, lo, hi, c)
    for (key, _), ax in zip(rows, lower, strict=True):
        _tracking_row(ax, None, key, tr, run, lo, hi, c)
    for ax, (_, ylabel) in zip([ax_x, ax_e, *lower], [("x", X_LABEL), ("e", E_LABEL), *rows], strict=True):
        ax.set_ylabel(ylabel)
        ax.set_xlim(t[0], t[-1])
    for ax in (ax_x, ax_e):
        ax.axvspan(lo, hi, color="#999999", alpha=0.15, lw=0)
    for ax in (ax_x, z_x, *lower[:-1]):
        ax.tick_params(labelbottom=False)
    for z in (z_x, z_e):
        z.set_xlim(lo, hi)
    z_e.tick_params(axis="x", labelrotation=30)
    ax_x.set_title(_title(run) + ": the whole run")
    z_x.set_title("last period (shaded, left)")
    lower[-1].set_xlabel(T_LABEL)
    tidy_ticks(fig)
    for ax in fig.axes:  # last: the limits are final
        place_legend(ax, fontsize=7.5)
    return fig


def tidy_ticks(fig, nbins: int = 4) -> None:
    """At most ``nbins`` intervals on each linear y-axis: legible, and half the tick labels to lay out."""
    from matplotlib.ticker import MaxNLocator

    for ax in fig.axes:
        if ax.get_yscale() == "linear":
            ax.yaxis.set_major_locator(MaxNLocator(nbins=nbins))


def _tracking_row(ax, z, key: str, tr: Mapping, run: TrackingRun, lo: float, hi: float, c: str) -> None:
    """One row of :func:`tracking_figure`: the whole run on ``ax``, the last period on ``z`` (if any)."""
    t = tr["t"]
    if key == "x":
        line(ax, t, tr["x_d"], color=COLORS["reference"], lw=1.4, label="reference x_d")
        line(ax, t, tr["x"], color=c, lw=0.9, ls="--", label="output x")
        _zoomed(z, t, tr["x_d"], lo, hi, color=COLORS["reference"], lw=1.6)
        _zoomed(z, t, tr["x"], lo, hi, color=c, lw=1.1, ls="--")
    elif key == "e":
        envelope_band(ax, t, tr["e"], run.period_s, c, label="min..max of e per period",
                      mean_label="mean |e| per period")
        ax.axhline(0.0, color="#888888", lw=0.6)
        _zoomed(z, t, tr["e"], lo, hi, color=c, lw=0.9)
    elif key == "u":
        line(ax, t, tr["u"], color="#444444", lw=0.8)
    elif key == "u3":  # one line: its y-label names it (a legend costs ~40 ms to draw)
        line(ax, t, tr["u3"], color=PART_COLORS["u3"], lw=0.8, label="_" + PART_LABELS["u3"])
    else:
        for p in ("u1", "u2"):
            if p in tr:
                line(ax, t, tr[p], color=PART_COLORS[p], lw=0.8, label=PART_LABELS[p])


def peak_window(run: TrackingRun, half_width_frac: float = 0.06) -> tuple[float, float]:
    """A window (s) around the last full peak of the reference, for a zoom."""
    tr = run.traces
    t, xd = tr["t"], tr["x_d"]
    per = run.period_s
    last = t >= max(t[0], t[-1] - 1.5 * per)
    i = int(np.flatnonzero(last)[0] + np.argmax(xd[last]))
    hw = half_width_frac * per
    return max(t[0], t[i] - hw), min(t[-1], t[i] + hw)


def _zoom(ax, runs, key, lo, hi, with_reference):
    """Draw ``key`` of each run on [lo, hi] s; y-limits fit all but far outliers, which are named.

    Returns the y-range of the data in the window (for the box on the main axes).
    """
    drawn, devs = [], {}
    for r in runs:
        tr = r.traces
        sel = (tr["t"] >= lo) & (tr["t"] <= hi)
        ax.plot(tr["t"][sel], tr[key][sel], color=color(r.controller), lw=1.3)
        drawn.append(tr[key][sel])
        dev = tr[key][sel] - (tr["x_d"][sel] if key == "x" else 0.0)
        devs[r.name] = (r, dev, float(np.max(np.abs(dev))) if dev.size else 0.0)
    ref = None
    if with_reference:
        tr = runs[0].traces
        sel = (tr["t"] >= lo) & (tr["t"] <= hi)
        ref = tr["x_d"][sel]
        ax.plot(tr["t"][sel], ref, color=COLORS["reference"], lw=1.8, ls=":")
    # A controller 4x further off than the next hides the others' differences: leave it off scale.
    keep = sorted(devs.values(), key=lambda v: v[2])
    off = []
    while len(keep) > 2 and keep[-1][2] > 4.0 * max(keep[-2][2], 1e-9):
        off.append(keep.pop())
    ys = [np.asarray(v[1]) + (ref if ref is not None else 0.0) for v in keep] + ([ref] if ref is not None else [])
    y = np.concatenate(ys) if ys else np.zeros(1)
    pad = 0.08 * (np.ptp(y) or 1e-3)
    ax.set_xlim(lo, hi)
    ax.set_ylim(y.min() - pad, y.max() + (4.0 if off else 1.0) * pad)
    if off:
        what = "x − x_d" if key == "x" else "e"
        ax.text(0.03, 0.97, "off scale: " + ", ".join(
            f"{display_name(r.controller)} (max |{what}| {m:.3g} µm)" for r, _, m in off),
            transform=ax.transAxes, va="top", fontsize=7.5, bbox=dict(fc="white", ec="#cccccc", alpha=0.9))
    full = np.concatenate(drawn + ([ref] if ref is not None else []))
    return float(full.min()), float(full.max())


def _mark(ax, lo, hi, ylo, yhi):
    ax.add_patch(Rectangle((lo, ylo), hi - lo, yhi - ylo, fill=False, ec="#555555", lw=0.9, zorder=5))


@styled
def comparison_figure(runs: Sequence[TrackingRun]) -> Figure:
    """The controllers' outputs and errors at one ω overlaid, with zooms at a peak (Fig 7-8, 13-15).

    Parameters
    ----------
    runs : sequence of TrackingRun
        Runs at the same ω, one per controller.

    Returns
    -------
    Figure
        Left: outputs with the reference (µm), errors (µm) against t (s);
        right: the same around the last peak of the reference, the window
        marked by a box on the left.
    """
    runs = list(runs)
    fig = new_figure(9.0, 6.4, top_in=0.95, bottom_in=0.7, left_in=0.75, hspace=0.42, wspace=0.32)
    gs = fig.add_gridspec(2, 2, width_ratios=[2.6, 1.0])
    ax_x, ax_e = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[1, 0])
    z_x, z_e = fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, 1])
    ax_e.sharex(ax_x)
    ref = runs[0].traces
    line(ax_x, ref["t"], ref["x_d"], color=COLORS["reference"], lw=1.8, ls=":", label="reference x_d", zorder=4)
    for r in runs:
        tr = r.traces
        mae = r.metric("mae_um")
        lab = display_name(r.controller) + (f" (MAE {mae:.4g} µm)" if mae is not None else "")
        line(ax_x, tr["t"], tr["x"], color=color(r.controller), lw=1.0, label=lab)
        envelope_band(ax_e, tr["t"], tr["e"], r.period_s, color(r.controller))
    ax_e.axhline(0.0, color="#888888", lw=0.6)
    ax_e.set_title("tracking error: min..max band per period", fontsize=9)
    lo, hi = peak_window(runs[0])
    _mark(ax_x, lo, hi, *_zoom(z_x, runs, "x", lo, hi, True))
    _mark(ax_e, lo, hi, *_zoom(z_e, runs, "e", lo, hi, False))
    ax_x.set_ylabel(X_LABEL)
    ax_e.set_ylabel(E_LABEL)
    ax_e.set_xlabel(T_LABEL)
    ax_x.set_xlim(ref["t"][0], ref["t"][-1])
    ax_x.legend(loc="lower left", bbox_to_anchor=(0.0, 1.01), ncols=2, fontsize=8, borderaxespad=0.0)
    fig.suptitle(f"the controllers at ω = {runs[0].omega_rad_s:g} rad/s: outputs (top) and tracking errors (bottom)")
    z_x.set_title("zoom at a peak (boxed)")
    z_e.set_title("errors at the same peak")
    z_x.set_ylabel(X_LABEL)
    z_e.set_ylabel(E_LABEL)
    z_e.set_xlabel(T_LABEL)
    for z in (z_x, z_e):
        z.tick_params(axis="x", labelrotation=30)
    tidy_ticks(fig)
    return fig


@styled
def loops_figure(open_loop: OpenLoop | None, closed: TrackingRun) -> Figure:
    """Open-loop against closed-loop hysteresis loops at one ω (Fig 16-18).

    Parameters
    ----------
    open_loop : OpenLoop or None
        Input (V) against output (µm) of the stage driven open loop.
    closed : TrackingRun
        The closed-loop run: reference x_d against output x (µm).

    Returns
    -------
    Figure
        Left: open loop (if given); right: closed loop with the ideal line.
    """
    n = 2 if open_loop is not None else 1
    fig = new_figure(4.0 * n + 0.5, 4.4, top_in=0.6, wspace=0.35)
    axes = np.atleast_1d(fig.subplots(1, n))
    if open_loop is not None:
        ax = axes[0]
        ax.plot(open_loop.u_v, open_loop.y_um, color=omega_color(open_loop.omega_rad_s), lw=1.2,
                label=f"{open_loop.omega_rad_s:g} rad/s, open loop")
        place_legend(ax)
        ax.set_xlabel("input u (V)")
        ax.set_ylabel("output x (µm)")
        ax.set_title(f"open loop, {open_loop.omega_rad_s:g} rad/s\n({open_loop.source})")
    ax = axes[-1]
    tr = closed.traces
    ax.plot(tr["x_d"], tr["x"], color=color(closed.controller), lw=1.0)
    lim = [float(min(tr["x_d"].min(), tr["x"].min())), float(max(tr["x_d"].max(), tr["x"].max()))]
    ax.plot(lim, lim, color="#888888", lw=0.8, ls="--", label="x = x_d")
    dev = float(np.max(np.abs(tr["x"] - tr["x_d"])))
    ax.plot([], [], ls="none", label=f"max |x − x_d| = {dev:.3g} µm")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("reference x_d (µm)")
    ax.set_ylabel("output x (µm)")
    place_legend(ax)
    ax.set_title(f"closed loop, {display_name(closed.controller)}, {closed.omega_rad_s:g} rad/s")
    return fig


def _grouped(rows, key="mae_um"):
    by: dict[str, list[tuple[float, float]]] = {}
    for r in rows:
        v = r.get(key)
        if isinstance(v, (int, float)) and np.isfinite(v) and v > 0:
            by.setdefault(str(r["controller"]), []).append((float(r["omega_rad_s"]), float(v)))
    return {c: sorted(p) for c, p in by.items()}


@styled
def mae_figure(rows: Sequence[dict], grid_keys: set | None = None, with_paper: bool = True) -> Figure:
    """MAE against ω per controller on log axes, with the paper's values.

    Parameters
    ----------
    rows : sequence of dict
        MAE rows (``controller``, ``omega_rad_s`` in rad/s, ``mae_um`` in µm, ``key``).
    grid_keys : set of str, optional
        Keys of the representative runs drawn as lines; other rows (a sweep's
        variants) are drawn as small points.  None: all rows are lines.
    with_paper : bool
        Add Table 2 (dashed, open markers) and Section 5 (dotted, crosses).

    Returns
    -------
    Figure
    """
    fig = new_figure(9.5, 4.5, right_in=3.1)  # the legend goes right of the axes: it covers no point
    ax = fig.subplots()
    main = [r for r in rows if grid_keys is None or r.get("key") in grid_keys]
    rest = [r for r in rows if grid_keys is not None and r.get("key") not in grid_keys]
    omegas = set()
    for c, pts in _grouped(main).items():
        w, m = zip(*pts, strict=True)
        omegas |= set(w)
        ax.plot(w, m, marker="o", ms=6, lw=1.6, color=color(c), label=f"{display_name(c)} (this run)")
    for c, pts in _grouped(rest).items():
        w, m = zip(*pts, strict=True)
        ax.plot(w, m, ls="none", marker=".", ms=4, alpha=0.5, color=color(c))
    if with_paper:
        for c in sorted({str(r["controller"]) for r in rows}):
            exp = [(w, paper_mae_um("experimental", c, w)) for w in sorted(omegas)]
            sim = [(w, paper_mae_um("simulated", c, w)) for w in sorted(omegas)]
            for pts, ls, mk, what in ((exp, "--", "s", "paper, experiment"), (sim, ":", "x", "paper, simulation")):
                pts = [(w, v) for w, v in pts if v is not None]
                if pts:
                    w, m = zip(*pts, strict=True)
                    ax.plot(w, m, ls=ls, marker=mk, mfc="none", ms=6, lw=1.0, color=color(c),
                            label=f"{display_name(c)} ({what})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    if omegas:
        ax.set_xticks(sorted(omegas), [f"{w:g}" for w in sorted(omegas)])
        ax.minorticks_off()
        ax.set_yscale("log")
    ax.set_xlabel("reference angular velocity ω (rad/s)")
    ax.set_ylabel("MAE over the run (µm)")
    ax.set_title("mean absolute error against ω")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=7.5)
    return fig


#: Per-cycle timing datasets of a hardware session (s), in the names ``track`` and others use.
TIMING_DATASETS = ("lateness", "lateness_s", "compute", "compute_s")


@styled
def timing_figure(run: TrackingRun) -> Figure:
    """Histograms of a hardware session's sample lateness and compute time (µs).

    Parameters
    ----------
    run : TrackingRun
        Uses the lateness and, where present, the compute time (s): ``lateness`` and
        ``compute`` as ``track`` writes them (or ``lateness_s``/``compute_s``).

    Returns
    -------
    Figure
    """
    tr = run.traces
    keys = [k for k in TIMING_DATASETS if k in tr]
    fig = new_figure(4.0 * len(keys) + 0.5, 3.6, wspace=0.35)
    axes = np.atleast_1d(fig.subplots(1, len(keys)))
    dt_us = 1e6 * float(run.attrs.get("dt_s", 1e-4))
    for ax, k in zip(axes, keys, strict=True):
        v = 1e6 * np.asarray(tr[k], dtype=float)
        v = v[np.isfinite(v)]
        ax.hist(v, bins=60, color="#1f77b4", log=True)
        ax.axvline(dt_us, color="#d62728", lw=1.0, ls="--", label=f"ΔT = {dt_us:g} µs")
        what = "lateness" if k.startswith("lateness") else "compute time"
        ax.set_xlabel(f"{what} per sample (µs)")
        ax.set_ylabel("samples")
        ax.set_title(f"{what}: max {v.max() if v.size else float('nan'):.1f} µs")
        place_legend(ax)
    return fig
