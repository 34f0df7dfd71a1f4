"""Closed-loop tracking on the virtual stage: the paper's ordering and the expected MAE."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from piezoctl.controllers import make_controller
from piezoctl.errors import ConfigError, LimitError
from piezoctl.models.stage import VirtualStage, build_stage_physics
from piezoctl.reference import PeriodicReference
from piezoctl.sim.tracking import run_closed_loop, run_tracking

OMEGAS = (10.0, 30.0, 50.0)
# MAE over the whole 5-s run with sensor noise, µm, on configs/paper.yaml (eq 60's mismatch:
# stage a1 = 1650, nominal a1 = 650), as measured when the mismatch was put the paper's
# way round (and calibration averaged 4 periods): EMK 3.126/3.319/3.695, observer
# 0.0484/0.1752/0.3721, proposed 0.0381/0.0731/0.1194.  The band leaves room for numerical noise across platforms,
# not for a change of model: the reversed reading gives EMK 4.47 and proposed 0.104 at 50 rad/s.
EXPECTED = {
    "emk": (3.126, 3.319, 3.695),
    "observer": (0.0484, 0.1752, 0.3721),
    "proposed": (0.0381, 0.0731, 0.1194),
}


@pytest.fixture(scope="module")
def table(paper_cfg, paper_cal):
    runs = {}
    for c in EXPECTED:
        for w in OMEGAS:
            runs[c, w] = run_tracking(paper_cfg, c, w, paper_cal.hysteresis)
    return runs


@pytest.mark.parametrize("controller", list(EXPECTED))
def test_mae_in_expected_range(table, controller):
    for w, expected in zip(OMEGAS, EXPECTED[controller], strict=True):
        mae = table[controller, w].metrics.mae_um
        assert mae == pytest.approx(expected, rel=0.05), (controller, w, mae)


def test_paper_ordering_at_every_omega(table):
    for w in OMEGAS:
        m = {c: table[c, w].metrics.mae_um for c in EXPECTED}
        assert m["proposed"] < m["observer"] < m["emk"], (w, m)


def test_observer_over_proposed_ratio_grows_with_omega(table):
    ratios = [table["observer", w].metrics.mae_um / table["proposed", w].metrics.mae_um for w in OMEGAS]
    assert ratios[0] < ratios[1] < ratios[2], ratios


def test_u_stays_inside_amplifier_range(table, paper_cfg):
    lo, hi = paper_cfg.stage.amplifier_input_v
    for r in table.values():
        assert lo < r.metrics.u_min_v and r.metrics.u_max_v < hi


def test_parts_sum_to_u(table):
    r = table["proposed", 30.0]
    np.testing.assert_allclose(r.traces["u1"] + r.traces["u2"] + r.traces["u3"], r.traces["u"], atol=1e-12)
    assert set(table["emk", 10.0].traces) >= {"t", "x_d", "x", "e", "u", "u1", "u2"}
    assert "d_hat" not in table["emk", 10.0].traces and "u3" not in table["observer", 10.0].traces


def test_observer_estimates_the_drift(paper_cfg):
    # With the plant equal to the nominal model, no hysteresis and no noise, the only
    # disturbance is the drift, and eq (26) says d̃ decays like exp(-k1 t): after 1 s
    # (530 time constants) d̂ equals d(t) = 1e5 + 3e3 sin(0.001 t), up to a periodic part:
    # the zero-order hold delays u by half a sample, which the observer sees as a
    # disturbance of amplitude a2 · (ω trip/2) · ΔT/2 ≈ 1.2e3 V/s² at 10 rad/s.
    stage = dataclasses.replace(
        paper_cfg.stage, model=paper_cfg.model, noise_v=0.0, adc_bits=0, dac_bits=0,
        hysteresis=dataclasses.replace(paper_cfg.stage.hysteresis, loop_width_frac=0.0))
    cfg = dataclasses.replace(paper_cfg, stage=stage)
    r = run_tracking(cfg, "observer", 10.0, None, duration_s=2.0)
    t, d_hat = r.traces["t"], r.traces["d_hat"]
    last = t >= t[-1] - 2 * np.pi / 10.0
    assert np.mean(d_hat[last]) == pytest.approx(np.mean(1e5 + 3e3 * np.sin(1e-3 * t[last])), rel=2e-3)
    ripple = 5.19e5 * (10.0 * 4.5) * 1e-4 / 2
    assert np.ptp(d_hat[last]) / 2 == pytest.approx(ripple, rel=0.1)


def test_learning_reduces_error_period_by_period(table):
    r = table["proposed", 50.0]
    e = np.abs(r.traces["e"])
    n = int(round(2 * np.pi / 50.0 / 1e-4))
    per_period = [e[i * n:(i + 1) * n].mean() for i in range(e.size // n)]
    assert per_period[-1] < per_period[1] / 5


def test_mae_is_mean_abs_error(table):
    r = table["observer", 30.0]
    assert r.metrics.mae_um == pytest.approx(np.mean(np.abs(r.traces["x"] - r.traces["x_d"])), rel=1e-12)


def test_true_position_is_recorded_and_differs_from_the_reading_by_the_noise(table, paper_cfg):
    r = table["proposed", 10.0]
    x, xt, xd = r.traces["x"], r.traces["x_true"], r.traces["x_d"]
    assert r.metrics.mae_true_um == pytest.approx(np.mean(np.abs(xt - xd)), rel=1e-12)
    # The reading is the true position plus 1 mV (10 nm) rms noise, quantised to 16 bits
    # over 20 V (0.305 mV, 3.05 nm, a code): the difference has the noise's rms.
    lsb_um = 20.0 / (2**16 - 1) * 10.0
    noise_um = paper_cfg.stage.noise_v * 10.0
    assert np.std(x - xt) == pytest.approx(np.sqrt(noise_um**2 + lsb_um**2 / 12), rel=0.02)
    assert abs(np.mean(x - xt)) < 1e-3
    # Noise inflates the MAE of the reading: at 10 rad/s the error is of the noise's size.
    assert r.metrics.mae_true_um < r.metrics.mae_um


def test_true_position_equals_reading_without_noise_or_quantisation(paper_cfg, paper_cal):
    stage = dataclasses.replace(paper_cfg.stage, noise_v=0.0, adc_bits=0)
    r = run_tracking(dataclasses.replace(paper_cfg, stage=stage), "observer", 30.0, paper_cal.hysteresis,
                     duration_s=0.5)
    np.testing.assert_array_equal(r.traces["x"], r.traces["x_true"])
    assert r.metrics.mae_true_um == r.metrics.mae_um


def test_literal_kp_runs_away(paper_cfg, paper_cal):
    lit = dataclasses.replace(paper_cfg.gains["proposed"], learning_law="literal")
    cfg = dataclasses.replace(paper_cfg, gains={**paper_cfg.gains, "proposed": lit})
    r = run_tracking(cfg, "proposed", 30.0, paper_cal.hysteresis, duration_s=2.0)
    ok = run_tracking(paper_cfg, "proposed", 30.0, paper_cal.hysteresis, duration_s=2.0)
    # The command swings far beyond the amplifier's input range: only the clamp holds the stage.
    assert r.metrics.u_max_v - r.metrics.u_min_v > 100.0
    assert r.metrics.mae_last_period_um > 3 * ok.metrics.mae_last_period_um


def test_step_objects_reproduce_the_fused_loop(paper_cfg, paper_cal):
    # The same controller and stage objects sample by sample (as a hardware session
    # drives them) give exactly the fused loop's numbers.
    ref = PeriodicReference.from_config(paper_cfg.reference, 30.0)
    rs = ref.sample(3000, paper_cfg.dt_s)
    phys = build_stage_physics(paper_cfg.stage, paper_cfg.dt_s)
    ctrl = make_controller(paper_cfg.gains["proposed"], paper_cfg.model, paper_cfg.dt_s, ref.period_s,
                           paper_cal.hysteresis)
    x_fused, u_fused, *_ = run_closed_loop(VirtualStage(phys, seed=4), ctrl, rs)
    ctrl.reset()
    stage = VirtualStage(phys, seed=4)
    x_step, u_step = [], []
    for k in range(rs.x_d.size):
        x = stage.read_v()
        u = ctrl.step(x, rs.x_d[k], rs.dx_d[k], rs.ddx_d[k], rs.phase_rad[k])
        stage.write_v(u)
        x_step.append(x)
        u_step.append(u)
    np.testing.assert_array_equal(x_fused, x_step)
    np.testing.assert_array_equal(u_fused, u_step)


def test_reference_outside_travel_refused(paper_cfg, paper_cal):
    ref = dataclasses.replace(paper_cfg.reference, offset_um=20.0)  # 20..110 µm, travel 0..100
    with pytest.raises(LimitError, match="outside stage travel"):
        run_tracking(dataclasses.replace(paper_cfg, reference=ref), "emk", 10.0, paper_cal.hysteresis)


def test_unknown_controller_refused(paper_cfg):
    cfg = dataclasses.replace(paper_cfg, gains={"emk": paper_cfg.gains["emk"]})
    with pytest.raises(ConfigError, match="no gain set"):
        run_tracking(cfg, "proposed", 10.0, None)


def test_section5_config_is_the_papers_simulation():
    # configs/paper-section5.yaml: eq 60's mismatch, no noise, converters, hysteresis or feedforward.
    from conftest import ROOT

    from piezoctl.config import load_config
    from piezoctl.experiment.calibrate import load_or_calibrate

    cfg = load_config(ROOT / "configs" / "paper-section5.yaml")
    assert (cfg.stage.model.a1, cfg.model.a1) == (1650.0, 650.0)
    assert cfg.stage.noise_v == 0 and cfg.stage.adc_bits == cfg.stage.dac_bits == 0
    assert cfg.stage.hysteresis.loop_width_frac == 0 and cfg.calibration.feedforward == "off"
    table, origin = load_or_calibrate(cfg)
    assert table is None and origin == "off"
    maes = {}
    for c in ("emk", "observer", "proposed"):
        for w in (10.0, 30.0):
            r = run_tracking(cfg, c, w, table)
            np.testing.assert_array_equal(r.traces["x"], r.traces["x_true"])  # an ideal sensor
            np.testing.assert_array_equal(r.traces["u2"], 0.0)  # no feedforward
            maes[c, w] = r.metrics.mae_um
    for w in (10.0, 30.0):
        assert maes["proposed", w] < maes["observer", w] < maes["emk", w]
    assert maes["observer", 10.0] / maes["proposed", 10.0] < maes["observer", 30.0] / maes["proposed", 30.0]
    # Without the a1 mismatch the error all but vanishes: the mismatch sets the level.
    exact = dataclasses.replace(cfg, model=cfg.stage.model)
    assert run_tracking(exact, "observer", 30.0, None).metrics.mae_um < 0.1 * maes["observer", 30.0]


def test_the_mismatch_configs_are_paper_yaml_with_a1_swapped():
    from conftest import PAPER, ROOT

    from piezoctl.config import load_config

    paper = load_config(PAPER)
    assert (paper.stage.model.a1, paper.model.a1) == (1650.0, 650.0)  # eq 60
    rev = load_config(ROOT / "configs" / "paper-reversed-mismatch.yaml")
    assert (rev.stage.model.a1, rev.model.a1) == (650.0, 1650.0)
    assert dataclasses.replace(rev.model, a1=650.0) == paper.model
    assert dataclasses.replace(rev.stage, model=paper.stage.model) == paper.stage
    assert rev.gains == paper.gains and rev.reference == paper.reference
    hw = load_config(ROOT / "configs" / "hardware.yaml")
    assert (hw.model.a1, hw.model.a2, hw.model.b) == (1650.0, 5.19e5, 5.53e5)  # the identified eq 4
