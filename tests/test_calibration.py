"""Static-hysteresis calibration (eq 5-7) on the virtual stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d

from piezoctl.experiment.calibrate import calibration_key, load_or_calibrate
from piezoctl.io.hysteresis_file import load_hysteresis, save_hysteresis
from piezoctl.models.static import StaticHysteresis
from piezoctl.units import UM_PER_V


def test_loop_spans_the_trip_with_the_designed_width(paper_cfg, paper_cal):
    tol_v = paper_cfg.calibration.tolerance_um / UM_PER_V
    assert paper_cal.y_loop_v.min() == pytest.approx(0.0, abs=tol_v)
    assert paper_cal.y_loop_v.max() == pytest.approx(9.0, abs=tol_v)
    # About 13 % of the range wide (the design value; dynamics at 1 rad/s add a little).
    assert paper_cal.loop_width_frac == pytest.approx(0.13, abs=0.01)


def test_large_signal_gain_is_b_over_a2(paper_cfg, paper_cal):
    h = paper_cal.hysteresis
    assert h.a_out_v / h.a_in_v == pytest.approx(paper_cfg.model.b / paper_cfg.model.a2, rel=5e-3)


def test_h1_is_eq5(paper_cal):
    h = paper_cal.hysteresis
    expected = paper_cal.y_loop_v - (h.a_out_v / h.a_in_v) * paper_cal.u_loop_v
    np.testing.assert_allclose(h.h1_v, expected, atol=1e-12)


def test_model8_reproduces_the_stage_loop(paper_cal):
    assert paper_cal.model_error_um < 0.2


@pytest.mark.parametrize("omega", [10.0, 30.0, 47.3])
def test_periodic_extension_for_any_omega(paper_cal, omega):
    # Eq (6): H(t, ω) = h1(ω t mod 2π), also for a non-integer ω whose period is
    # no whole number of samples.
    h = paper_cal.hysteresis
    t = np.arange(0, 2.0, 1e-4)
    H = h.H(omega * t)
    truth = np.interp(np.mod(omega * t, 2 * np.pi), h.phase_rad, h.h1_v, period=2 * np.pi)
    np.testing.assert_allclose(H, truth, atol=1e-12)
    period = 2 * np.pi / omega
    np.testing.assert_allclose(h.H(omega * (t + period)), H, atol=1e-9)


def test_hysteresis_file_round_trip(tmp_path, paper_cal):
    p = tmp_path / "hysteresis.h5"
    save_hysteresis(p, paper_cal.hysteresis, paper_cal.u_loop_v, paper_cal.y_loop_v)
    back = load_hysteresis(p)
    np.testing.assert_array_equal(back.h1_v, paper_cal.hysteresis.h1_v)
    assert back.kappa == paper_cal.hysteresis.kappa
    assert back.meta["key"] == paper_cal.hysteresis.meta["key"]


def test_cache_is_keyed_by_config(tmp_path, paper_cfg):
    small = dataclasses.replace(paper_cfg, calibration=dataclasses.replace(paper_cfg.calibration, periods=2))
    t1, origin1 = load_or_calibrate(small, cache_dir=tmp_path)
    t2, origin2 = load_or_calibrate(small, cache_dir=tmp_path)
    assert origin1.startswith("calibrated:") and origin2.startswith("cache:")
    np.testing.assert_array_equal(t1.h1_v, t2.h1_v)
    other = dataclasses.replace(small, stage=dataclasses.replace(small.stage, noise_v=0.0))
    assert calibration_key(other) != calibration_key(small)


def test_no_feedforward_is_zero():
    h = StaticHysteresis.none()
    assert h.kappa == 0.0
    np.testing.assert_array_equal(h.H(np.linspace(0, 7, 5)), 0.0)


# -- every steady period is averaged (issue 14 item 7) ------------------------------------------

def test_default_averages_every_steady_period(paper_cfg, paper_cal):
    assert paper_cfg.calibration.periods == 5
    assert paper_cal.periods_averaged == paper_cfg.calibration.periods - 1 == 4
    assert paper_cal.hysteresis.meta["periods_averaged"] == 4


def test_averaging_more_periods_reduces_the_noise_in_h1(paper_cfg):
    # Noise-free truth: the same calibration without sensor noise.  The noise left in the
    # averaged loop falls like 1/sqrt(periods averaged): 1 period against 4 halves it.
    def cal(periods, noise_v):
        stage = dataclasses.replace(paper_cfg.stage, noise_v=noise_v)
        c = dataclasses.replace(paper_cfg, stage=stage,
                                calibration=dataclasses.replace(paper_cfg.calibration, periods=periods))
        from piezoctl.experiment.calibrate import calibrate

        return calibrate(c)

    noisy = 20e-3  # 20 mV, so that the noise dominates the iteration's 0.05 µm tolerance
    truth = cal(5, 0.0)
    err = {}
    for periods in (2, 5):
        r = cal(periods, noisy)
        assert r.periods_averaged == periods - 1
        # On the common phase grid; the slow part of the difference is the iteration's
        # slightly different input span, the fast part is the noise left after averaging.
        diff = r.y_loop_v - truth.y_loop_v
        err[periods] = np.std(diff - uniform_filter1d(diff, 2001, mode="wrap"))
    assert err[5] == pytest.approx(err[2] / 2, rel=0.15)


# -- calibration.feedforward: calibrated | off | FILE (issue 14 item 5) --------------------------

def test_feedforward_off_gives_no_table(tmp_path, paper_cfg):
    off = dataclasses.replace(paper_cfg, calibration=dataclasses.replace(paper_cfg.calibration, feedforward="off"))
    assert load_or_calibrate(off, cache_dir=tmp_path) == (None, "off")
    assert not list(tmp_path.iterdir())  # nothing calibrated
    # The calibration itself does not depend on who uses it: same cache key.
    assert calibration_key(off) == calibration_key(paper_cfg)


def test_feedforward_file_is_read_and_cli_wins(tmp_path, paper_cfg, paper_cal):
    p = tmp_path / "h.h5"
    save_hysteresis(p, paper_cal.hysteresis, paper_cal.u_loop_v, paper_cal.y_loop_v)
    cfg = dataclasses.replace(paper_cfg, calibration=dataclasses.replace(paper_cfg.calibration,
                                                                         feedforward=str(p)))
    table, origin = load_or_calibrate(cfg, cache_dir=tmp_path / "cache")
    assert origin == str(p)
    np.testing.assert_array_equal(table.h1_v, paper_cal.hysteresis.h1_v)
    # --hysteresis on the command line overrides the config's choice, also `off`.
    off = dataclasses.replace(cfg, calibration=dataclasses.replace(cfg.calibration, feedforward="off"))
    assert load_or_calibrate(off, p)[1] == str(p)


def test_feedforward_field_in_yaml(tmp_path):
    from piezoctl.config import dump_config, load_config, load_config_text
    from piezoctl.errors import ConfigError

    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "hysteresis.h5").write_bytes(b"x")
    for text, expected in (("calibration: {feedforward: off}\n", "off"),
                           ("calibration: {feedforward: 'off'}\n", "off"),
                           ("calibration: {feedforward: calibrated}\n", "calibrated"),
                           ("calibration: {feedforward: cal/hysteresis.h5}\n",
                            str((tmp_path / "cal" / "hysteresis.h5").resolve()))):
        f = tmp_path / "c.yaml"
        f.write_text(text)
        cfg = load_config(f)
        assert cfg.calibration.feedforward == expected
        assert load_config_text(dump_config(cfg)).calibration.feedforward == expected
    f.write_text("calibration:\n  feedforward: nope.h5\n")
    with pytest.raises(ConfigError) as exc:
        load_config(f)
    assert str(exc.value).count("\n") == 0
    assert "calibration.feedforward = 'nope.h5' refers to a missing file" in str(exc.value)
    assert "allowed: an existing file (relative to the config) or calibrated, off" in str(exc.value)
    f.write_text("calibration:\n  feedforward: 3\n")
    with pytest.raises(ConfigError, match=r"c.yaml:2: calibration.feedforward = 3 expected calibrated, off or a "
                                          r"file path, got a number"):
        load_config(f)


def test_simulate_with_feedforward_off_runs_without_u2(tmp_path):
    import h5py
    from typer.testing import CliRunner

    from piezoctl.cli import app

    f = tmp_path / "off.yaml"
    f.write_text("calibration: {feedforward: off}\n")
    r = CliRunner().invoke(app, ["simulate", str(f), "-c", "observer", "-w", "10", "-d", "0.2",
                                 "--out", str(tmp_path / "run"), "--no-report"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "run" / "traces.h5") as h:
        g = h["runs/observer_w10"]
        assert g.attrs["feedforward"] == "off"
        assert np.all(g["u2"][()] == 0.0)
    assert not (tmp_path / "run" / "hysteresis.h5").exists()
