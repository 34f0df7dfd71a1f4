"""`piezoctl report`: the figures carry the traces' data with units, and the page holds what it should."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import PAPER, ROOT
from test_report_helpers import (
    model_response,
    tracking_results,
    write_compare_folder,
    write_identify_folder,
    write_track_folder,
)
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.paper import EXPERIMENTAL_MAE_UM
from piezoctl.report import figures_model as fm
from piezoctl.report import figures_tracking as ft
from piezoctl.report.loaders import grid_runs, load_run_folder
from piezoctl.report.openloop import calibration_open_loop, simulate_open_loop

runner = CliRunner()
UNIT = re.compile(r"\((µm|V|s|rad/s|Hz|dB.*|°|µs|–)\)")


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def lines_xy(ax):
    return [line.get_xydata() for line in ax.get_lines()]


def has_line(ax, x, y):
    """One of the axes' lines carries exactly (x, y)."""
    want = np.column_stack([x, y])
    return any(xy.shape == want.shape and np.array_equal(xy, want) for xy in lines_xy(ax))


def assert_units(fig):
    for ax in fig.axes:
        for label in (ax.get_xlabel(), ax.get_ylabel()):
            if label:
                assert UNIT.search(label), f"axis label without unit: {label!r}"


@pytest.fixture(scope="module")
def compare_dir(tmp_path_factory, paper_cfg, paper_cal):
    res = tracking_results(paper_cfg, paper_cal.hysteresis, ("emk", "observer", "proposed"), (10.0, 30.0), 1.0)
    return write_compare_folder(tmp_path_factory.mktemp("cmp") / "run", paper_cfg, paper_cal, res, extra_variants=3)


@pytest.fixture(scope="module")
def compare_report(compare_dir):
    r = invoke("report", compare_dir)
    assert r.exit_code == 0, r.output
    return compare_dir, (compare_dir / "report.html").read_text()


@pytest.fixture(scope="module")
def rf(compare_dir):
    return load_run_folder(compare_dir)


def test_grid_takes_one_run_per_controller_and_omega(rf):
    assert len(rf.runs) == 9
    names = [r.name for r in grid_runs(rf.runs)]
    assert names == ["emk_w10", "observer_w10", "proposed_w10", "emk_w30", "observer_w30", "proposed_w30"]


def is_subset_of_samples(ax, t, y):
    """One of the axes' lines is a time-ordered subset of the samples (t, y) holding their min and max."""
    for xy in lines_xy(ax):
        if xy.shape[0] < 2:
            continue
        idx = np.searchsorted(t, xy[:, 0])
        if (idx < t.size).all() and np.array_equal(t[idx], xy[:, 0]) and np.array_equal(y[idx], xy[:, 1]) \
                and np.all(np.diff(idx) > 0) and xy[:, 1].max() == y.max() and xy[:, 1].min() == y.min():
            return True
    return False


def test_tracking_figure_plots_the_traces(rf):
    run = next(r for r in rf.runs if r.name == "proposed_w30")
    tr = run.traces
    fig = ft.tracking_figure(run)
    ax_x, z_x, ax_e, z_e, ax_u, ax_12, ax_3 = fig.axes
    t = tr["t"]
    for ax, key in ((ax_x, "x_d"), (ax_x, "x"), (ax_u, "u"), (ax_12, "u1"), (ax_12, "u2"), (ax_3, "u3")):
        assert is_subset_of_samples(ax, t, tr[key]), key  # the whole run, every peak kept
    # the zooms: exactly the samples of the last period
    lo, hi = z_x.get_xlim()
    sel = (t >= lo) & (t <= hi)
    assert hi == pytest.approx(t[-1]) and hi - lo == pytest.approx(run.period_s, rel=1e-3)
    for ax, key in ((z_x, "x"), (z_x, "x_d"), (z_e, "e")):
        assert has_line(ax, t[sel], tr[key][sel]), key
    assert "(µm)" in ax_x.get_ylabel() and "(µm)" in ax_e.get_ylabel() and "(V)" in ax_u.get_ylabel()
    assert ax_3.get_xlabel() == "time t (s)"
    assert_units(fig)
    # EMK has no learning part u3: no u3 axis, and only the parts it has are drawn.
    emk = next(r for r in rf.runs if r.controller == "emk")
    assert "u3" not in emk.traces
    fig = ft.tracking_figure(emk)
    labels = [ln.get_label() for ax in fig.axes for ln in ax.get_lines()]
    assert len(fig.axes) == 6 and not any("u₃" in x for x in labels)


def test_comparison_figure_overlays_and_zooms_at_a_peak(rf):
    runs = [r for r in grid_runs(rf.runs) if r.omega_rad_s == 30.0]
    fig = ft.comparison_figure(runs)
    ax_x, ax_e, z_x, z_e = fig.axes
    for r in runs:
        assert is_subset_of_samples(ax_x, r.traces["t"], r.traces["x"])
    # the errors over the run: one min..max band per period and controller
    assert len(ax_e.collections) == len(runs)
    lo, hi = z_x.get_xlim()
    tr = runs[0].traces
    sel = (tr["t"] >= lo) & (tr["t"] <= hi)
    assert 0 < hi - lo < runs[0].period_s
    assert tr["x_d"][sel].max() == pytest.approx(tr["x_d"].max(), abs=0.05)  # a peak of the reference
    assert tr["t"][sel][0] > 1.0 - 1.5 * runs[0].period_s  # ... in the last periods, not the transient
    assert z_e.get_xlim() == (lo, hi)
    for r in runs:
        s = (r.traces["t"] >= lo) & (r.traces["t"] <= hi)
        assert has_line(z_e, r.traces["t"][s], r.traces["e"][s])
    # EMK is far off at the peak: named as off scale, the others resolved.
    texts = [t.get_text() for t in z_x.texts]
    assert any("EMK" in t and "off scale" in t for t in texts)
    assert_units(fig)


def test_loops_figure_open_and_closed(rf, paper_cfg, paper_cal):
    run = next(r for r in rf.runs if r.name == "proposed_w10")
    ol = simulate_open_loop(paper_cfg, 10.0, rf.hysteresis.attrs)
    fig = ft.loops_figure(ol, run)
    ax_o, ax_c = fig.axes
    assert has_line(ax_o, ol.u_v, ol.y_um)
    assert has_line(ax_c, run.traces["x_d"], run.traces["x"])
    assert ax_o.get_xlabel() == "input u (V)" and "(µm)" in ax_o.get_ylabel()
    assert_units(fig)


def test_open_loop_on_the_virtual_stage_matches_the_calibration(paper_cfg, paper_cal, rf):
    """At the calibration's ω the simulated loop is the calibrated loop; at 50 rad/s it is wider (Fig 2)."""
    from piezoctl.experiment.calibrate import loop_width

    slow = simulate_open_loop(paper_cfg, 1.0, rf.hysteresis.attrs)
    cal = calibration_open_loop(rf.hysteresis)
    assert slow.y_um.min() == pytest.approx(cal.y_um.min(), abs=0.3)
    assert slow.y_um.max() == pytest.approx(cal.y_um.max(), abs=0.3)
    assert slow.u_v.min() == pytest.approx(paper_cal.u_lo_v, abs=1e-3)
    fast = simulate_open_loop(paper_cfg, 50.0, rf.hysteresis.attrs)
    assert loop_width(fast.u_v, fast.y_um) > loop_width(slow.u_v, slow.y_um) + 0.005


def test_mae_figure_lines_and_paper_values(rf):
    grid = {r.name for r in grid_runs(rf.runs)}
    fig = ft.mae_figure(rf.mae_rows, grid)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    for c in ("emk", "observer", "proposed"):
        ours = sorted((r["omega_rad_s"], r["mae_um"]) for r in rf.mae_rows if r["controller"] == c and r["key"] in grid)
        assert has_line(ax, *zip(*ours, strict=True))
        paper = sorted((w, v) for w, v in EXPERIMENTAL_MAE_UM[c].items() if w in (10.0, 30.0))
        assert has_line(ax, *zip(*paper, strict=True))
    assert_units(fig)


def test_static_hysteresis_figure_is_eq6(rf):
    h = rf.hysteresis
    fig = fm.static_hysteresis_figure(h, [1.0, 10.0, 30.0])
    assert len(fig.axes) == 3
    (xy,) = lines_xy(fig.axes[1])
    t, hv = xy[:, 0], xy[:, 1]
    # eq (6) by hand: h1 on its uniform grid, periodic, at phase 10 t.
    want = 10.0 * np.interp(np.mod(10.0 * t, 2 * np.pi), h.phase_rad, h.h1_v, period=2 * np.pi)
    np.testing.assert_allclose(hv, want, atol=1e-9)
    assert t[-1] == pytest.approx(2 * np.pi)
    assert_units(fig)


def test_calibration_loops_figure(rf, paper_cfg):
    cal = calibration_open_loop(rf.hysteresis)
    loops = [simulate_open_loop(paper_cfg, w, rf.hysteresis.attrs) for w in (0.5, 30.0)]
    fig = fm.calibration_loops_figure(cal, loops)
    slow, every = fig.axes
    assert has_line(slow, cal.u_v, cal.y_um) and has_line(slow, loops[0].u_v, loops[0].y_um)
    assert not has_line(slow, loops[1].u_v, loops[1].y_um) and has_line(every, loops[1].u_v, loops[1].y_um)
    np.testing.assert_allclose(cal.y_um[:-1], 10.0 * __import__("h5py").File(
        rf.path / "hysteresis.h5", "r")["y_loop"][()])  # sensor V -> µm
    assert_units(fig)


def test_bode_figure(tmp_path, paper_cfg):
    d = write_identify_folder(tmp_path / "id", paper_cfg)
    frf = load_run_folder(d).frf
    fig = fm.bode_figure(frf)
    mag, ph, coh = fig.axes
    assert has_line(mag, frf.freq_hz, 20 * np.log10(np.abs(frf.measured)))
    assert has_line(mag, frf.freq_hz, 20 * np.log10(np.abs(frf.fitted)))
    assert has_line(ph, frf.freq_hz, np.degrees(np.unwrap(np.angle(frf.measured))))
    assert has_line(coh, frf.freq_hz, frf.coherence)
    assert mag.get_xscale() == "log" and coh.get_xlabel() == "frequency f (Hz)"
    # the fitted phase drawn is that of the model: a second-order lag, near 0° at 1 Hz, past -90° at 1 kHz
    fit_phase = np.degrees(np.unwrap(np.angle(model_response(frf.freq_hz, 1600.0, 5.2e5, 5.5e5, 2e-5))))
    assert has_line(ph, frf.freq_hz, fit_phase) or np.allclose(lines_xy(ph)[1][:, 1], fit_phase, atol=1e-9)
    assert -5.0 < fit_phase[0] < 0.0 and fit_phase[-1] < -90.0
    assert_units(fig)


def test_compare_report_page(compare_report, rf):
    d, page = compare_report
    names = sorted(p.stem for p in (d / "figures").iterdir())
    tracking = [f"tracking-{c}-w{w}" for c in ("emk", "observer", "proposed") for w in (10, 30)]
    assert names == sorted(["hysteresis-loops", "static-hysteresis", "compare-w10", "compare-w30", "loops-w10",
                            "loops-w30", "mae-vs-omega"] + tracking)
    imgs = re.findall(r"<img src='([^']*)'", page)
    assert len(imgs) == len(names) and all(s.startswith("data:image/png;base64,") for s in imgs)
    assert "http://" not in page and "https://" not in page  # nothing to fetch
    table = re.search(r"<table id=mae-table.*?</table>", page, re.S).group(0)
    rows = re.findall(r"<tr[^>]*><td", table)
    assert len(rows) == len(json.loads((d / "mae.json").read_text())["rows"]) == 10
    prop30 = re.search(r"<td class=l>proposed_w30</td>.*?</tr>", table).group(0)
    assert "0.2885" in prop30 and "0.0054" in prop30  # Table 2 and Section 5 beside ours
    assert f"{rf.runs[5].metric('mae_um'):.4g}" in table
    assert "diverged" in table and "class=bad" in table
    for needle in ("piezoctl version", "0.1.0", "created (UTC)", "sim (piezoctl virtual stage)", "gains:"):
        assert needle in page
    assert "9 runs in traces.h5" in page


def test_report_of_real_calibrate_and_simulate_folders(tmp_path):
    cal = tmp_path / "cal"
    assert invoke("calibrate", PAPER, "--out", cal).exit_code == 0
    r = invoke("report", cal)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (cal / "figures").iterdir()) == ["hysteresis-loops.png", "static-hysteresis.png"]
    page = (cal / "report.html").read_text()
    assert "calibration |A_in|" in page and "kind</th><td class=l>calibrate" in page
    sim = tmp_path / "sim"
    r = invoke("simulate", PAPER, "-c", "observer", "-w", 30, "-d", 0.5, "--hysteresis", cal / "hysteresis.h5",
               "--out", sim)
    assert r.exit_code == 0, r.output
    r = invoke("report", sim, "--format", "svg")
    assert r.exit_code == 0, r.output
    figs = sorted(p.name for p in (sim / "figures").iterdir())
    assert figs == ["hysteresis-loops.svg", "loops-w30.svg", "mae-vs-omega.svg", "static-hysteresis.svg",
                    "tracking-observer-w30.svg"]
    page = (sim / "report.html").read_text()
    assert page.count("data:image/svg+xml;base64,") == 5 and "0.5228" in page
    # a second report replaces the first
    r = invoke("report", sim, "--format", "pdf")
    assert r.exit_code == 0, r.output
    assert sorted(p.suffix for p in (sim / "figures").iterdir()) == [".pdf"] * 5
    assert (sim / "figures" / "loops-w30.pdf").read_bytes()[:5] == b"%PDF-"
    assert (sim / "report.html").read_text().count("data:image/png;base64,") == 5
    assert not [p for p in sim.iterdir() if p.name.startswith(".")]


def test_track_folder_shows_status_and_timing(tmp_path, paper_cfg, paper_cal):
    (res,) = tracking_results(paper_cfg, paper_cal.hysteresis, ("proposed",), (50.0,), 0.3)
    d = write_track_folder(tmp_path / "trk", paper_cfg, res, "aborted: sensor over range at t = 0.31 s")
    assert invoke("report", d).exit_code == 0
    page = (d / "report.html").read_text()
    assert "<div class='status warn' id=status>session status: aborted: sensor over range" in page
    assert (d / "figures" / "timing-proposed-w50.png").exists()
    assert "mock (test)" in page
    fig = ft.timing_figure(load_run_folder(d).runs[0])
    assert [ax.get_xlabel() for ax in fig.axes] == ["lateness per sample (µs)", "compute time per sample (µs)"]
    # a config-driven open loop is not the hardware's: the calibration loop stands in, and says so
    assert "no open-loop loop available" in page or "calibration loop" in page


def test_identify_folder(tmp_path, paper_cfg):
    d = write_identify_folder(tmp_path / "id", paper_cfg)
    r = invoke("report", d)
    assert r.exit_code == 0, r.output
    assert sorted(p.stem for p in (d / "figures").iterdir()) == ["bode", "identify-traces"]
    page = (d / "report.html").read_text()
    assert "Identified model" in page and "fit_percent" in page and "mock (test)" in page and "a2: 5.2e5" in page


@pytest.mark.parametrize("setup, needle", [
    (lambda p: None, "run folder not found"),
    (lambda p: p.mkdir(), "not a run folder"),
    (lambda p: (p.mkdir(), (p / "traces.h5").write_text("not hdf5")), "cannot read HDF5"),
])
def test_bad_folders_are_one_line(tmp_path, setup, needle):
    d = tmp_path / "x"
    setup(d)
    r = invoke("report", d)
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert needle in r.output and len(r.output.strip().splitlines()) == 1


def test_bad_format_is_refused(compare_dir):
    r = invoke("report", "--help")
    assert r.exit_code == 0 and "--format" in r.output and "RUN_DIR" in r.output
    r = invoke("report", compare_dir, "--format", "jpg")
    assert r.exit_code == 2 and "jpg" in r.output


def test_no_display_no_pyplot(compare_report, tmp_path):
    """The report works headless and never imports pyplot (so no GUI backend, no global figures)."""
    d, _ = compare_report
    code = ("import sys; from piezoctl.report import write_report; write_report(sys.argv[1]); "
            "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'")
    env = {"PATH": "/usr/bin:/bin", "MPLBACKEND": "", "HOME": str(tmp_path),
           "PIEZOCTL_CACHE_DIR": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-c", code, str(d)], capture_output=True, text=True, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
