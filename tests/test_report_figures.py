"""Figures a reader can read, checked on the figures' data: envelopes, legends, colours, parallel drawing.

Each property is checked against an independent computation: brute-force
slices and periods for the envelopes, the lines' own data in display
coordinates for "the legend covers no data", the paper's table for the
points that must stay visible.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_report_helpers import tracking_results, write_compare_folder

from piezoctl.paper import paper_mae_um
from piezoctl.report import build
from piezoctl.report import figures_tracking as ft
from piezoctl.report.decimate import minmax_envelope, period_envelope
from piezoctl.report.loaders import grid_runs, load_run_folder
from piezoctl.report.style import COLORS, OMEGA_PALETTE, new_figure, omega_color, place_legend


@pytest.fixture(scope="module")
def folder(tmp_path_factory, paper_cfg, paper_cal):
    res = tracking_results(paper_cfg, paper_cal.hysteresis, ("emk", "observer", "proposed"), (10.0, 30.0, 50.0), 1.0)
    return write_compare_folder(tmp_path_factory.mktemp("figs") / "run", paper_cfg, paper_cal, res)


@pytest.fixture(scope="module")
def figures(folder):
    """Every figure of the folder's report, by name, drawn as write_report draws them."""
    rf = load_run_folder(folder)
    plan, _ = build.plan_figures(rf)
    runs = {f"tracking-{r.controller}-w{r.omega_rad_s:g}": r for r in grid_runs(rf.runs)}
    # the tracking figures fresh: the report reuses one emptied layout per process (the pool test checks that)
    out = {p.name: ft.tracking_figure(runs[p.name]) if p.name in runs else p.make() for p in plan}
    for fig in out.values():
        fig.canvas.draw()  # final layout: legends and limits as saved
    return out


# -- decimation ---------------------------------------------------------------


def test_minmax_envelope_keeps_every_slice_extreme_in_order():
    rng = np.random.default_rng(3)
    t = np.arange(50_003) * 1e-4
    y = np.sin(2 * np.pi * 7 * t) + 0.1 * rng.standard_normal(t.size)
    y[12_345] = 5.0  # a single-sample spike must survive
    td, yd = minmax_envelope(t, y, columns=500)
    assert td.size <= 2 * 500 + 2 and np.all(np.diff(td) > 0)
    idx = np.searchsorted(t, td)
    assert np.array_equal(t[idx], td) and np.array_equal(y[idx], yd)  # a subset of the samples
    assert yd.max() == 5.0 and yd.min() == y.min()
    k = -(-t.size // 500)
    for start in range(0, t.size, k):  # brute force: each slice's min and max are among the kept samples
        sl = y[start:start + k]
        kept = yd[(td >= t[start]) & (td <= t[min(start + k, t.size) - 1])]
        assert sl.max() in kept and sl.min() in kept
    short_t, short_y = t[:100], y[:100]
    assert minmax_envelope(short_t, short_y, 500)[1] is short_y  # short traces are drawn as they are


def test_period_envelope_is_min_max_mean_abs_per_period():
    t = np.arange(10_000) * 1e-3
    y = np.sin(2 * np.pi * t) * np.exp(-t / 4)
    env = period_envelope(t, y, 1.0)
    assert env.lo.size == 10
    for p in range(10):
        sl = y[p * 1000:(p + 1) * 1000]
        assert env.lo[p] == sl.min() and env.hi[p] == sl.max()
        assert env.mean_abs[p] == pytest.approx(np.abs(sl).mean())
    ts, vs = env.steps("hi")
    assert ts.size == vs.size == 20 and ts[0] == 0.0 and ts[-1] == pytest.approx(10.0)


# -- the figures' content ---------------------------------------------------------


def test_u3_has_its_own_axis_scaled_to_it(folder, figures):
    run = next(r for r in grid_runs(load_run_folder(folder).runs) if r.name == "proposed_w30")
    u3 = run.traces["u3"]
    fig = figures["tracking-proposed-w30"]
    axes = [ax for ax in fig.axes if "u₃" in ax.get_ylabel()]
    assert len(axes) == 1
    ax = axes[0]
    (only,) = ax.get_lines()  # u3 alone on its axis
    np.testing.assert_array_equal(only.get_ydata(), ft.minmax_envelope(run.traces["t"], u3)[1])
    lo, hi = ax.get_ylim()
    span = np.ptp(u3)
    assert 0 < span < 0.05 * np.ptp(run.traces["u"])  # on u's axis it would be a flat line ...
    assert hi - lo < 2.0 * span  # ... on its own it fills the axis


def test_full_run_error_is_its_envelope_over_periods(folder, figures):
    run = next(r for r in grid_runs(load_run_folder(folder).runs) if r.name == "observer_w10")
    e, t = run.traces["e"], run.traces["t"]
    ax = figures["tracking-observer-w10"].axes[2]
    (band,) = ax.collections
    n = int(round(run.period_s / (t[1] - t[0])))
    p = e.size // n
    lo_true, hi_true = e[:p * n].reshape(p, n).min(axis=1), e[:p * n].reshape(p, n).max(axis=1)
    ys = band.get_paths()[0].vertices[:, 1]
    assert np.isclose(ys.max(), hi_true.max()) and np.isclose(ys.min(), lo_true.min())
    assert len(ax.get_lines()) < 10 and all(ln.get_xydata().shape[0] <= 2 * p + 2 for ln in ax.get_lines()
                                            if ln.get_label().startswith("mean"))


def _legend_covers(ax, leg) -> int:
    """Points of the axes' lines (densified) inside the legend's box, and of the box inside filled bands."""
    box = leg.get_window_extent()
    n = 0
    for ln in ax.get_lines():
        xy = ax.transData.transform(np.asarray(ln.get_xydata(), dtype=float))
        if ln.get_linestyle() not in ("None", "none") and len(xy) > 1:
            s = np.linspace(0, 1, 50)[:, None, None]
            xy = (xy[:-1] * (1 - s) + xy[1:] * s).reshape(-1, 2)
        n += int(np.count_nonzero((xy[:, 0] > box.x0) & (xy[:, 0] < box.x1) & (xy[:, 1] > box.y0)
                                  & (xy[:, 1] < box.y1)))
    gx, gy = np.meshgrid(np.linspace(box.x0, box.x1, 12), np.linspace(box.y0, box.y1, 8))
    inside_box = np.column_stack([gx.ravel(), gy.ravel()])
    for coll in ax.collections:  # filled bands: no point of the legend box inside them
        for path in coll.get_paths():
            n += int(np.count_nonzero(coll.get_transform().transform_path(path).contains_points(inside_box)))
    return n


def test_no_legend_covers_data(figures):
    checked = 0
    for name, fig in figures.items():
        for ax in fig.axes:
            leg = ax.get_legend()
            if leg is not None:
                assert _legend_covers(ax, leg) == 0, f"{name}: legend covers data"
                checked += 1
    assert checked >= 20


def test_paper_simulation_points_stay_visible_in_mae_vs_omega(figures):
    fig = figures["mae-vs-omega"]
    ax = fig.axes[0]
    leg = ax.get_legend()
    assert leg.get_window_extent().x0 >= ax.get_window_extent().x1  # beside the axes, not on them
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    points = 0
    for c in ("observer", "proposed"):
        for w in (10.0, 30.0, 50.0):
            v = paper_mae_um("simulated", c, w)
            if v is not None:
                assert x0 < w < x1 and y0 < v < y1
                points += 1
    assert points >= 4


def test_place_legend_takes_a_free_corner_or_goes_outside():
    fig = new_figure(6.0, 4.0)
    ax = fig.subplots()
    x = np.linspace(0, 1, 200)
    ax.plot(x, x ** 4, label="rises late")  # fills the lower left and the upper right
    leg = place_legend(ax)
    assert leg is not None and _legend_covers(ax, leg) == 0
    assert leg._loc in (2, 4)  # upper left or lower right (matplotlib's codes)
    fig2 = new_figure(6.0, 4.0)
    ax2 = fig2.subplots()
    rng = np.random.default_rng(0)
    ax2.plot(rng.random(4000), rng.random(4000), ls="none", marker=".", label="everywhere")
    ax2.set_ylim(0, 1)
    leg2 = place_legend(ax2, raise_top=False)
    assert leg2.get_window_extent().x0 >= ax2.get_window_extent().x1
    fig3 = new_figure(6.0, 4.0)  # a filled band over the whole width: the legend goes above it, not on it
    ax3 = fig3.subplots()
    ax3.fill_between(x, -1.0, 1.0, alpha=0.3, label="band")
    ax3.set_xlim(0, 1)
    ax3.set_ylim(-1.05, 1.05)
    leg3 = place_legend(ax3)
    assert _legend_covers(ax3, leg3) == 0 and ax3.get_ylim()[1] > 1.05


# -- colours ------------------------------------------------------------------------------


def test_one_colour_per_controller_and_per_omega_across_figures(figures):
    from piezoctl.report.style import display_name

    omega_seen: dict[float, set] = {}
    controller_seen: dict[str, set] = {}
    for fig in figures.values():
        for ax in fig.axes:
            for ln in ax.get_lines():
                label = ln.get_label()
                m = re.match(r"(?:ω = )?([0-9.]+) rad/s", label)
                if m:
                    omega_seen.setdefault(float(m.group(1)), set()).add(ln.get_color())
                for c in ("emk", "observer", "proposed"):
                    if label.startswith(display_name(c) + " ("):
                        controller_seen.setdefault(c, set()).add(ln.get_color())
    assert {10.0, 30.0, 50.0} <= set(omega_seen)
    for w, colours in omega_seen.items():
        assert colours == {omega_color(w)}, w
    assert len({omega_color(w) for w in omega_seen}) == len(omega_seen)  # distinct ω, distinct colours
    assert not {omega_color(w) for w in omega_seen} & {COLORS[c] for c in ("emk", "observer", "proposed")}
    for c, colours in controller_seen.items():
        assert colours == {COLORS[c]}, c
    assert set(controller_seen) == {"emk", "observer", "proposed"}
    assert len(OMEGA_PALETTE) == len(set(OMEGA_PALETTE))


# -- drawing on a pool -------------------------------------------------------------------


def test_figures_drawn_on_a_pool_equal_those_drawn_here(folder, tmp_path):
    import shutil

    from piezoctl.batch.executors import ProcessExecutor

    other = tmp_path / "copy"
    shutil.copytree(folder, other)
    seen = []
    build.write_report(folder, progress=lambda d, n: seen.append((d, n)))
    build.write_report(other, make_pool=lambda: ProcessExecutor(2, warm=False))
    names = sorted(p.name for p in (folder / "figures").glob("*.png"))
    assert names == sorted(p.name for p in (other / "figures").glob("*.png")) and len(names) == 18
    for n in names:
        assert (folder / "figures" / n).read_bytes() == (other / "figures" / n).read_bytes(), n
    assert seen[0] == (0, 18) and seen[-1] == (18, 18) and len(seen) == 19
