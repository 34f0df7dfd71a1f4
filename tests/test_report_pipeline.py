"""How the report draws: who draws which figure, what is read, and the PNG it writes.

The figures' content is tested in test_report.py and test_report_figures.py;
here the pipeline around them: the figures that run the simulator (open
loops, eq 6) are drawn in the planning process and the open loops simulated
once there, a run's traces are read one dataset at a time, and the PNG holds
the pixels Agg drew (palette for opaque figures, exact RGBA otherwise).
"""

from __future__ import annotations

import io

import h5py
import numpy as np
import pytest
from PIL import Image
from test_report_helpers import tracking_results, write_compare_folder

from piezoctl.errors import DataError, PiezoctlError
from piezoctl.report import build, openloop
from piezoctl.report import figures_tracking as ft
from piezoctl.report.loaders import grid_runs, load_run_folder
from piezoctl.report.style import new_figure


@pytest.fixture(scope="module")
def folder(tmp_path_factory, paper_cfg, paper_cal):
    res = tracking_results(paper_cfg, paper_cal.hysteresis, ("emk", "observer", "proposed"), (10.0, 30.0), 1.0)
    return write_compare_folder(tmp_path_factory.mktemp("pipe") / "run", paper_cfg, paper_cal, res)


class RecordingPool:
    """An executor that runs its tasks at once, here, and remembers which figures it was given."""

    def __init__(self, log: dict) -> None:
        self.log = log

    def map_unordered(self, fn, tasks):
        results = []
        for task in tasks:
            self.log["pool"].append(build._PLAN[task[0]].name)
            self.log["in_pool"] = True
            try:
                results.append(fn(*task))
            finally:
                self.log["in_pool"] = False
        return iter(results)

    def close(self) -> None:
        self.log["closed"] = True


def test_simulator_figures_drawn_here_the_rest_on_the_pool(folder, monkeypatch):
    log: dict = {"pool": [], "in_pool": False, "sims": [], "closed": False}
    real = openloop.simulate_open_loop

    def counted(cfg, w, attrs=None):
        log["sims"].append((w, log["in_pool"]))
        return real(cfg, w, attrs)

    monkeypatch.setattr(openloop, "simulate_open_loop", counted)
    seen = []
    build.write_report(folder, make_pool=lambda: RecordingPool(log), progress=lambda d, n: seen.append((d, n)))
    here = {"hysteresis-loops", "static-hysteresis", "loops-w10", "loops-w30"}
    drawn = {p.name[:-4] for p in (folder / "figures").glob("*.png")}
    assert here < drawn and not here & set(log["pool"])  # the simulator's figures: drawn in this process
    assert set(log["pool"]) == drawn - here and len(log["pool"]) == len(set(log["pool"]))  # the rest, once each
    assert log["closed"]
    # every open loop simulated once, none of them on the pool: the run's ω and the slow calibration-input loop
    assert sorted(w for w, _ in log["sims"]) == [0.5, 10.0, 30.0] and not any(p for _, p in log["sims"])
    assert seen[0] == (0, len(drawn)) and seen[-1] == (len(drawn), len(drawn)) and len(seen) == len(drawn) + 1
    page = (folder / "report.html").read_text()
    assert openloop.VIRTUAL_STAGE_NOTE in page


def test_planning_simulates_nothing(folder, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("simulated while planning")

    monkeypatch.setattr(openloop, "simulate_open_loop", refuse)
    plan, notes = build.plan_figures(load_run_folder(folder))
    assert {p.name for p in plan if p.local} == {"hysteresis-loops", "static-hysteresis", "loops-w10", "loops-w30"}
    assert openloop.VIRTUAL_STAGE_NOTE in notes


def test_open_loops_that_cannot_be_simulated_fall_back_and_say_so(folder, monkeypatch):
    def fails(*args, **kwargs):
        raise PiezoctlError("the virtual stage refuses this config")

    rf = load_run_folder(folder)
    notes = ["before"]
    loops = openloop.DeferredOpenLoops(openloop.config_from_text(rf.config_yaml)[0], [10.0, 30.0], rf.hysteresis,
                                       True, None, notes)
    assert loops.deferred and notes == ["before", openloop.VIRTUAL_STAGE_NOTE]
    monkeypatch.setattr(openloop, "simulate_open_loop", fails)
    got = loops.get()
    assert {lp.source for lp in got.values()} == {"calibration loop"} and set(got) == {10.0, 30.0}
    assert notes[0] == "before" and "could not be simulated (the virtual stage refuses this config)" in notes[1]
    assert loops.get() is got  # computed once


def test_traces_are_read_one_dataset_at_a_time(folder):
    runs = {r.name: r for r in grid_runs(load_run_folder(folder).runs)}
    tr = runs["observer_w10"].traces
    with h5py.File(folder / "traces.h5", "r") as f:
        stored = {k for k, v in f["runs"]["observer_w10"].items() if isinstance(v, h5py.Dataset)}
        x_d = f["runs"]["observer_w10"]["x_d"][()]
    assert set(tr) == stored | {"e"} and "u1" in tr and "nothing" not in tr
    assert tr._data == {}  # listing and membership read nothing
    np.testing.assert_array_equal(tr["x_d"], x_d)
    ft.comparison_figure([r for r in runs.values() if r.omega_rad_s == 10.0])
    for r in runs.values():
        if r.omega_rad_s == 10.0:
            assert set(r.traces._data) <= {"t", "x_d", "x", "e"}  # a comparison reads what it draws, no more
    with pytest.raises(KeyError):
        tr["nothing"]


def test_e_is_derived_where_the_file_has_none_and_missing_traces_are_one_line(tmp_path):
    from piezoctl.report.loaders import TrackingRun

    path = tmp_path / "traces.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("runs/a")
        g["t"], g["x_d"], g["x"] = np.arange(4.0), np.array([0.0, 1, 2, 3]), np.array([0.5, 1, 2.5, 3])
        f.create_group("runs/b")["t"] = np.arange(4.0)
    a = TrackingRun("a", "emk", 1.0, {}, path)
    np.testing.assert_array_equal(a.traces["e"], [0.5, 0.0, 0.5, 0.0])
    with pytest.raises(DataError, match="run 'b' has no x_d trace"):
        _ = TrackingRun("b", "emk", 1.0, {}, path).traces


def _agg_pixels(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba()).copy()


def test_png_of_an_opaque_figure_is_a_palette_of_the_drawn_pixels():
    fig = new_figure(5.0, 3.0)
    ax = fig.subplots()
    t = np.linspace(0, 1, 2000)
    for k, c in enumerate(("#d62728", "#1f77b4", "#2ca02c")):
        ax.plot(t, np.sin(2 * np.pi * (k + 1) * t), color=c, label=c)
    ax.legend()
    want = _agg_pixels(fig)[..., :3].astype(float)
    img = Image.open(io.BytesIO(build.png_bytes(fig)))
    assert img.mode == "P" and img.size == (want.shape[1], want.shape[0]) and len(img.getcolors(256)) <= 256
    assert img.info["dpi"] == pytest.approx((fig.dpi, fig.dpi), abs=0.05)  # PNG stores dots per metre
    got = np.asarray(img.convert("RGB")).astype(float)
    psnr = 10 * np.log10(255.0 ** 2 / np.mean((got - want) ** 2))
    assert psnr > 38.0  # the eye cannot tell; only anti-aliased shades move
    for c in ((214, 39, 40), (31, 119, 180), (44, 160, 44), (255, 255, 255)):  # the line colours and the paper
        assert np.any(np.all(np.abs(got - c) <= 2, axis=2)), c


def test_png_of_a_transparent_figure_keeps_every_pixel():
    fig = new_figure(3.0, 2.0)
    fig.patch.set_alpha(0.0)
    fig.subplots().plot([0, 1], [1, 0])
    want = _agg_pixels(fig)
    img = Image.open(io.BytesIO(build.png_bytes(fig)))
    assert img.mode == "RGBA"
    np.testing.assert_array_equal(np.asarray(img), want)
