"""Static-hysteresis calibration (eq 5-7) on the virtual stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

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
