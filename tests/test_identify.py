"""``identify`` on the virtual stage and from files, against the stage's configured truth."""

from __future__ import annotations

from dataclasses import replace

import h5py
import numpy as np
import pytest
import scipy.io
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.config import Config, default_gains, load_config
from piezoctl.config.schema import DriftConfig, IdentificationConfig, ModelParams
from piezoctl.devices.sim import make_sim
from piezoctl.experiment.identify import identify_device, record_sweep, sweep_input
from piezoctl.identify.datafile import load_recording
from piezoctl.identify.pipeline import identify_recording
from piezoctl.models.stage import build_stage_physics

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def linear_cfg(a1=650.0, a2=5.19e5, b=5.53e5, **ident) -> Config:
    """The virtual stage with hysteresis and drift off, noise and converters on."""
    cfg = Config(gains=default_gains())
    st = cfg.stage
    stage = replace(st, model=ModelParams(a1=a1, a2=a2, b=b),
                    hysteresis=replace(st.hysteresis, loop_width_frac=0.0),
                    drift=DriftConfig(offset=0.0, amplitude=0.0))
    return replace(cfg, stage=stage, identification=replace(cfg.identification, **ident))


def wn_zeta(wn, zeta, gain=1.0):
    return dict(a1=2 * zeta * wn, a2=wn**2, b=gain * wn**2)


@pytest.mark.parametrize("truth", [
    dict(a1=650.0, a2=5.19e5, b=5.53e5),                  # the paper's stage (eq 4 with a1 = 650)
    dict(a1=1.65e3, a2=5.19e5, b=5.53e5),                 # the paper's nominal eq 4
    wn_zeta(2 * np.pi * 300, 0.05, 0.9),                  # lightly damped
    wn_zeta(2 * np.pi * 40, 0.7, 1.2),                    # slow and well damped
])
def test_linear_stage_is_recovered_within_1_percent(truth):
    cfg = linear_cfg(**truth)
    ident = identify_device(cfg, make_sim(cfg))
    assert ident.a1 == pytest.approx(truth["a1"], rel=0.01)
    assert ident.a2 == pytest.approx(truth["a2"], rel=0.01)
    assert ident.b == pytest.approx(truth["b"], rel=0.01)
    assert ident.fit_percent > 90
    assert 0 < ident.a1_se < 0.01 * truth["a1"]


def test_default_stage_small_signal_truth():
    """The default stage presents w0·b: the sweep never moves a play operator."""
    cfg = Config(gains=default_gains())
    phys = build_stage_physics(cfg.stage, cfg.dt_s)
    hyst = phys.hysteresis
    s = cfg.identification
    # Independent check of the claim: the sweep is below every threshold.
    assert 2 * s.amplitude_v < 2 * hyst.thresholds_v.min()
    setup, sweep = sweep_input(s, cfg.dt_s)
    state = np.zeros(hyst.n)
    hyst.apply(setup, state)
    before = state.copy()
    gamma = hyst.apply(sweep, state)
    np.testing.assert_array_equal(state, before)
    np.testing.assert_allclose(gamma - hyst.w0 * sweep, gamma[0] - hyst.w0 * sweep[0], atol=1e-12)
    b_small = hyst.w0 * cfg.stage.model.b
    assert b_small == pytest.approx(4.19e5, rel=1e-3)
    # ... and identify recovers it, with the true a1 and a2, drift and noise on.
    ident = identify_device(cfg, make_sim(cfg))
    assert ident.b == pytest.approx(b_small, rel=0.02)
    assert ident.a1 == pytest.approx(cfg.stage.model.a1, rel=0.02)
    assert ident.a2 == pytest.approx(cfg.stage.model.a2, rel=0.02)
    assert ident.fit_percent > 90


@pytest.fixture(scope="module")
def recording():
    cfg = linear_cfg(duration_s=10.0, band_hz=(2.0, 2000.0))
    return record_sweep(cfg, make_sim(cfg)), cfg


def test_data_files_give_the_same_model(recording, tmp_path):
    rec, cfg = recording
    t = rec.t
    ref = identify_recording(rec, cfg.identification)
    scipy.io.savemat(tmp_path / "rec.mat", {"t": t[:, None], "u": rec.u[:, None], "y": rec.y[:, None]})
    np.savetxt(tmp_path / "rec.csv", np.column_stack([t, rec.u, rec.y * 10]), delimiter=",",
               header="time_s,u_v,y_um", comments="", fmt="%.17g")
    with h5py.File(tmp_path / "rec.h5", "w") as f:
        f["t"], f["u"], f["y"] = t, rec.u, rec.y
    # MATLAB v7.3: HDF5 with a 512-byte user block, vectors stored 1 x N.
    with h5py.File(tmp_path / "rec73.mat", "w", userblock_size=512) as f:
        f["Ts"], f["u"], f["y"] = np.array([[rec.dt_s]]), rec.u[None, :], rec.y[None, :]
    for name in ("rec.mat", "rec.csv", "rec.h5", "rec73.mat"):
        got = identify_recording(load_recording(tmp_path / name), cfg.identification)
        for a, b in ((got.a1, ref.a1), (got.a2, ref.a2), (got.b, ref.b)):
            # The time step read from a time column differs from 1e-4 in the last bits, which the
            # time-domain refinement's tolerance (1e-12 on the cost) carries into the 1e-9 range.
            assert a == pytest.approx(b, rel=1e-7), name
    r = invoke("identify", "--data", tmp_path / "rec.mat", "--band", 2, 2000, "--out", tmp_path / "run")
    assert r.exit_code == 0, r.output
    assert load_config(tmp_path / "run" / "config.yaml").identification.band_hz == (2.0, 2000.0)
    assert f"{ref.b:.6g}" in r.output


@pytest.mark.parametrize("content, needle", [
    ("t,u\n0,1\n1e-4,2\n", "no output y"),
    ("t,u,y\n0,1,2\n1e-4,2,3\n3e-4,1,1\n", "not evenly spaced"),
    ("t,u,y\n" + "".join(f"{k * 1e-4},{np.sin(k / 5)},{np.cos(k / 7)}\n" for k in range(400)), "averages"),
    ("t,u,y\n" + "".join(f"{k * 1e-4},{np.sin(k)},{'nan' if k == 9 else 0}\n" for k in range(400)), "non-finite"),
])
def test_bad_data_files_are_one_line_exit_2(tmp_path, content, needle):
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    r = invoke("identify", "--data", bad, "--out", tmp_path / "run")
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0]
    assert "needed" in lines[0] and "Traceback" not in r.output
    assert not (tmp_path / "run").exists()


def test_incoherent_recording_is_refused(recording, tmp_path):
    rec, _ = recording
    path = tmp_path / "noise.h5"
    with h5py.File(path, "w") as f:
        f["t"], f["u"] = rec.t, rec.u
        f["y"] = np.random.default_rng(1).normal(0, 1e-3, rec.u.size)
    r = invoke("identify", "--data", path, "--band", 2, 2000, "--out", tmp_path / "run")
    assert r.exit_code == 2 and "coherence" in r.output and "raise the excitation" in r.output


def test_identify_calibrate_simulate_end_to_end(tmp_path):
    """identify → model.yaml → a config referring to it → calibrate and simulate."""
    r = invoke("identify", "--duration", 10, "--band", 2, 2000, "--out", tmp_path / "id")
    assert r.exit_code == 0, r.output
    run = tmp_path / "id"
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml", "frf.h5", "model.yaml", "traces.h5"]
    model = load_config(run / "config.yaml")  # the resolved config reloads
    assert model.identification.duration_s == 10.0
    cfg = tmp_path / "identified.yaml"
    cfg.write_text("model: id/model.yaml\nreference: {duration_s: 0.5}\n")
    loaded = load_config(cfg)
    with h5py.File(run / "frf.h5", "r") as f:
        assert loaded.model.b == pytest.approx(f.attrs["b"], rel=1e-5)
        assert loaded.model.a1 == pytest.approx(f.attrs["a1"], rel=1e-5)
        for key in ("a1", "a2", "b", "a1_se", "a2_se", "b_se", "delay_s", "order", "fit_percent",
                    "worst_coherence", "band_lo_hz", "band_hi_hz", "device"):
            assert key in f.attrs, key
        units = {k: f[k].attrs["units"] for k in ("freq_hz", "h_re", "h_im", "coherence", "fit_re", "fit_im")}
        assert units["freq_hz"] == "Hz" and units["coherence"] == "1"
        h = f["h_re"][()] + 1j * f["h_im"][()]
        fit = f["fit_re"][()] + 1j * f["fit_im"][()]
        low = f["coherence"][()] > 0.99
        assert np.median(np.abs(fit[low] / h[low] - 1)) < 0.01
        assert f.attrs["band_lo_hz"] == 2.0 and f.attrs["order"] == 2
    with h5py.File(run / "traces.h5", "r") as f:
        assert f.attrs["kind"] == "identify"
        g = f["identify"]
        assert {k: g[k].attrs["units"] for k in g} == {"t": "s", "u": "V", "y": "V"}
        assert g["u"].compression == "gzip" and g["u"].shuffle and g["t"].shape == (100000,)
        assert np.ptp(g["u"][()]) == pytest.approx(0.2, abs=1e-3)
    r = invoke("calibrate", cfg, "--out", tmp_path / "cal")
    assert r.exit_code == 0, r.output
    r = invoke("simulate", cfg, "-c", "proposed", "-w", 10, "--hysteresis", tmp_path / "cal" / "hysteresis.h5",
               "--out", tmp_path / "sim")
    assert r.exit_code == 0, r.output
    assert "MAE" in r.output
    assert load_config(tmp_path / "sim" / "config.yaml").model.b == loaded.model.b


def test_paper_model_file_matches_the_format(tmp_path):
    from conftest import ROOT

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"model: {ROOT / 'configs' / 'models' / 'paper-eq4.yaml'}\n")
    m = load_config(cfg).model
    assert (m.a1, m.a2, m.b) == (1.65e3, 5.19e5, 5.53e5)


def test_higher_order_model_file_is_refused_by_controllers(tmp_path):
    (tmp_path / "m.yaml").write_text("num: [1, 2]\nden: [1, 2, 3, 4]\norder: 3\nzeros: 1\n")
    (tmp_path / "c.yaml").write_text("model: m.yaml\n")
    r = invoke("simulate", tmp_path / "c.yaml", "-c", "emk", "-w", 10, "--out", tmp_path / "x")
    assert r.exit_code == 2 and "order-3" in r.output and "--order 2" in r.output
    assert len([ln for ln in r.output.splitlines() if ln.startswith("error:")]) == 1


def test_options_and_config_section(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("identification:\n  order: 2\n  zeros: 2\n  min_coherence: 1.5\n")
    r = invoke("identify", bad, "--out", tmp_path / "x")
    assert r.exit_code == 2 and "bad.yaml:3: identification.zeros" in r.output and "min_coherence" in r.output
    r = invoke("identify", "--delay", "soon", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "soon" in r.output
    r = invoke("identify", "--band", 1, 6000, "--out", tmp_path / "x")
    assert r.exit_code == 2 and "Nyquist" in r.output
    assert invoke("identify", "--help").exit_code == 0


# -- the whole record, honest gates and errors (issue 14 items 1-2) ------------------------------

from scipy import signal as _signal  # noqa: E402

from piezoctl.experiment.identify import chirp_phase  # noqa: E402
from piezoctl.identify.frf import Recording, coherence_limit, estimate_frf, segment_starts  # noqa: E402

DT = 1e-4


def synthetic(wn_hz, zeta, gain, duration_s=12.0, band=(2.0, 2000.0), chirp_top=None, noise_v=2e-3, seed=0):
    """A known second-order system (not the paper's) driven by a 0.1 V log chirp around 3 V, 2 mV noise."""
    wn = 2 * np.pi * wn_hz
    a1, a2 = 2 * zeta * wn, wn**2
    b = gain * a2
    t = np.arange(int(round(duration_s / DT))) * DT
    top = band[1] if chirp_top is None else chirp_top
    u = 3.0 + 0.1 * np.sin(chirp_phase(t, band[0], top, duration_s))
    sysd = _signal.cont2discrete(_signal.tf2ss([b], [1.0, a1, a2]), DT, method="zoh")
    y = _signal.dlsim(sysd, u - 3.0)[1][:, 0] + 1.5 + np.random.default_rng(seed).normal(0, noise_v, u.size)
    return t, u, y, (a1, a2, b)


def read_model(folder):
    import yaml

    return yaml.safe_load((folder / "model.yaml").read_text())


@pytest.mark.parametrize("fmt", ["csv", "mat"])
def test_data_file_of_a_known_system_is_recovered_within_0_1_percent(tmp_path, fmt):
    t, u, y, truth = synthetic(430.0, 0.35, 1.25)
    path = tmp_path / f"rec.{fmt}"
    if fmt == "csv":
        np.savetxt(path, np.column_stack([t, u, y]), delimiter=",", header="t_s,u,y", comments="", fmt="%.17g")
    else:
        scipy.io.savemat(path, {"dt": DT, "u": u[:, None], "y": y[:, None]})
    r = invoke("identify", "--data", path, "--band", 2, 2000, "--out", tmp_path / "run")
    assert r.exit_code == 0, r.output
    m = read_model(tmp_path / "run")
    for key, true in zip(("a1", "a2", "b"), truth, strict=True):
        assert m[key] == pytest.approx(true, rel=1e-3), key
        assert abs(m[key] - true) < 3 * m[f"{key}_se"] + 1e-12, key  # the SE is honest too
    assert m["frf_fit_percent"] > 95 and m["fit_percent"] > 90
    assert "covering all 120000 samples" in r.output and "warning" not in r.output


@pytest.mark.parametrize("segment_s", [0.0, 0.5, 0.25])
def test_lightly_damped_peak_a1_error_within_twice_its_se(segment_s):
    # ζ = 0.02 at 800 Hz: the Welch windows bias H1 at the peak by several SE and the bias moves
    # with the segment; the time-domain refinement removes it, whatever the segment.
    _, u, y, (a1, a2, b) = synthetic(800.0, 0.02, 0.8)
    s = IdentificationConfig(band_hz=(2.0, 2000.0), segment_s=segment_s)
    ident = identify_recording(Recording(u, y, DT, "zeta002"), s)
    assert ident.refined
    assert abs(ident.a1 - a1) < 2 * ident.a1_se
    assert abs(ident.a2 - a2) < 2 * ident.a2_se + 1e-9 * a2
    assert abs(ident.b - b) < 2 * ident.b_se
    assert ident.a1_se < 1e-3 * a1  # and the SE is small: the test has teeth


def test_segments_cover_the_whole_record_and_are_counted():
    for k, nper in ((120000, 32768), (100000, 32768), (65536, 32768), (200000, 4096)):
        starts = segment_starts(k, nper)
        assert starts[0] == 0 and starts[-1] + nper == k  # the last sample is analysed
        assert np.all(np.diff(starts) <= nper // 2)
    _, u, y, _ = synthetic(430.0, 0.35, 1.25)
    frf = estimate_frf(Recording(u, y, DT), (2.0, 2000.0))
    # 120000 samples in 16384-sample segments (3 periods of 2 Hz): ceil((120000 - 16384) / 8192) + 1 = 14.
    assert frf.segment == 16384 and frf.averages == segment_starts(u.size, frf.segment).size == 14
    assert 10 < frf.averages_effective < frf.averages
    # The top of the chirp, which ends the record, is measured: the old fixed-step Welch dropped
    # the last 5312 samples (1471..2000 Hz here).  Only the last ~600 samples (1934..2000 Hz),
    # where the last segment's Hann window is below 1 %, stay under the input-power floor in H1
    # (the time-domain refinement still uses them).
    assert frf.supported_hz[1] > 0.95 * 2000 and frf.band_warning() == ""


def test_coherence_gate_accounts_for_the_number_of_averages():
    # u and y independent: every coherence is noise.  P(γ² > x) = (1 - x)^(n-1).
    rng = np.random.default_rng(7)
    n_seg, nper = 7, 2048
    k = (n_seg + 1) * nper // 2
    rec = Recording(rng.normal(size=k), rng.normal(size=k), DT)
    frf = estimate_frf(rec, (10.0, 4000.0), segment_s=nper * DT)
    assert frf.averages == n_seg
    n = frf.averages_effective
    # A fixed gate of 0.5 passes a noticeable share of pure-noise bins at so few averages ...
    assert np.mean(frf.coherence > 0.5) > 0.01
    assert np.mean(frf.coherence > 0.5) == pytest.approx(0.5 ** (n - 1), rel=0.5)
    # ... the gate from the number of averages passes about 1e-3 of them.
    assert frf.coherence_limit == pytest.approx(1 - 1e-3 ** (1 / (n - 1))) == coherence_limit(n)
    assert np.mean(frf.coherence > frf.coherence_limit) < 5e-3


def test_band_beyond_the_excitation_is_warned_and_left_out(tmp_path):
    # The chirp stops at 1471 Hz, the band asks for 2000 Hz.
    t, u, y, truth = synthetic(430.0, 0.35, 1.25, chirp_top=1471.0)
    path = tmp_path / "short.csv"
    np.savetxt(path, np.column_stack([t, u, y]), delimiter=",", header="t,u,y", comments="", fmt="%.17g")
    r = invoke("identify", "--data", path, "--band", 2, 2000, "--out", tmp_path / "run")
    assert r.exit_code == 0, r.output
    warnings = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "excites only" in warnings[0] and "..14" in warnings[0]
    m = read_model(tmp_path / "run")
    assert m["frf_fit_percent"] > 95  # no unexcited garbage bins in the fit
    for key, true in zip(("a1", "a2", "b"), truth, strict=True):
        assert m[key] == pytest.approx(true, rel=1e-3), key


@pytest.mark.parametrize("name, make, needle", [
    ("empty.mat", lambda p: p.write_bytes(b""), "empty file (0 bytes)"),
    ("junk.mat", lambda p: p.write_bytes(bytes(range(100))), "cannot read MATLAB file"),
    ("dt0.h5", None, "dt = 0.0 s; needed: a sampling period > 0 s"),
])
def test_unreadable_data_files_are_one_line(tmp_path, name, make, needle):
    # issue 15 item 14: an empty .mat gave MatReadError, an HDF5 with dt = 0 ZeroDivisionError.
    path = tmp_path / name
    if make is None:
        with h5py.File(path, "w") as f:
            f["u"], f["y"], f["dt"] = np.sin(np.arange(5000.0)), np.cos(np.arange(5000.0)), 0.0
    else:
        make(path)
    r = invoke("identify", "--data", path, "--out", tmp_path / "run")
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.output
    assert "Traceback" not in r.output and not (tmp_path / "run").exists()


# -- identify → calibrate --model → simulate, as one route (issue 14 item 8) ----------------------

def test_calibrate_model_merges_the_large_signal_b(tmp_path):
    from piezoctl.io.hysteresis_file import load_hysteresis

    r = invoke("identify", "--duration", 10, "--band", 2, 2000, "--out", tmp_path / "id")
    assert r.exit_code == 0, r.output
    ident = load_config_text_model(tmp_path / "id" / "model.yaml")
    r = invoke("calibrate", "--model", tmp_path / "id" / "model.yaml", "--out", tmp_path / "cal")
    assert r.exit_code == 0, r.output
    assert "small-signal gain" in r.output and "b = " in r.output and "a2·|Aout/Ain|" in r.output
    cfg = tmp_path / "merged.yaml"
    cfg.write_text("model: cal/model.yaml\n")
    merged = load_config(cfg).model
    # a1 and a2 are identify's; b is a2 times the loop gain stored in the calibration's file.
    h = load_hysteresis(tmp_path / "cal" / "hysteresis.h5")
    assert (merged.a1, merged.a2) == pytest.approx((ident.a1, ident.a2), rel=1e-8)
    assert merged.b == pytest.approx(merged.a2 * h.a_out_v / h.a_in_v, rel=1e-8)
    # Independent truth: the stage's large-signal gain is b/a2 of its configured plant (the
    # hysteresis is designed with unit large-signal gain), and its small-signal one w0 times it.
    stage = Config().stage.model
    assert merged.b == pytest.approx(stage.b * merged.a2 / stage.a2, rel=2e-3)
    assert ident.b == pytest.approx(0.7577 * stage.b, rel=5e-3)
    text = (tmp_path / "cal" / "model.yaml").read_text()
    assert "(piezoctl identify)" in text and "from the calibration in" in text
    # The merged model tracks better than identify's own (small-signal) model.
    raw = tmp_path / "raw.yaml"
    raw.write_text("model: id/model.yaml\n")
    mae = {}
    for name in ("merged", "raw"):
        r = invoke("simulate", tmp_path / f"{name}.yaml", "-c", "proposed", "-w", 30, "-d", 2,
                   "--out", tmp_path / f"sim-{name}", "--no-report")
        assert r.exit_code == 0, r.output
        mae[name] = float(r.output.split("MAE = ")[1].split(" ")[0])
    assert mae["merged"] < 0.5 * mae["raw"]


def load_config_text_model(path):
    from piezoctl.experiment.merge_model import read_model_file

    return read_model_file(path)


def test_merged_route_reproduces_the_readmes_figures_on_the_reversed_stage(tmp_path):
    # README: on paper-reversed-mismatch.yaml (stage a1 = 650) identify → calibrate --model →
    # simulate gives 0.0367 / 0.0486 / 0.0590 µm at 10 / 30 / 50 rad/s (the route's figures
    # from before piezoctl followed eq 60: 0.037 / 0.049 / 0.059).
    from conftest import ROOT

    from piezoctl.experiment.merge_model import merge_model
    from piezoctl.sim.tracking import run_tracking

    rev = load_config(ROOT / "configs" / "paper-reversed-mismatch.yaml")
    r = invoke("identify", ROOT / "configs" / "paper-reversed-mismatch.yaml", "--out", tmp_path / "id")
    assert r.exit_code == 0, r.output
    merged = merge_model(rev, tmp_path / "id" / "model.yaml")
    cfg = replace(rev, model=merged.merged)
    for w, expected in ((10.0, 0.0367), (30.0, 0.0486), (50.0, 0.0590)):
        mae = run_tracking(cfg, "proposed", w, merged.calibration.hysteresis).metrics.mae_um
        assert mae == pytest.approx(expected, rel=0.05), w
