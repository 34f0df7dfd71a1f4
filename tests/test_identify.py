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
from piezoctl.config.schema import DriftConfig, ModelParams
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
            assert a == pytest.approx(b, rel=1e-9), name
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
