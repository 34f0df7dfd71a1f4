"""The virtual stage against independent truth (scipy, analytic solutions)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from piezoctl.config.schema import ModelParams, StageConfig
from piezoctl.models.hysteresis import PlayHysteresis
from piezoctl.models.plant import natural_frequency, zoh_discretize
from piezoctl.models.stage import Converter, StagePhysics, VirtualStage, build_stage_physics

A1, A2, B, DT = 650.0, 5.19e5, 5.53e5, 1e-4


def linear_stage(**kw) -> VirtualStage:
    """The true plant without hysteresis, drift, noise or quantisation."""
    phys = StagePhysics(a1=A1, a2=A2, b=B, dt_s=DT,
                        hysteresis=PlayHysteresis(1.0, np.zeros(0), np.zeros(0)),
                        amplifier_input_v=(-100.0, 100.0),
                        dac=Converter(-100.0, 100.0, 0), adc=Converter(-100.0, 100.0, 0), **kw)
    return VirtualStage(phys)


def test_step_response_matches_scipy_at_samples():
    stage = linear_stage()
    y, _ = stage.run_open_loop(np.full(3000, 0.5))
    t = np.arange(3000) * DT
    _, ys = signal.step(([B], [1.0, A1, A2]), T=t)
    np.testing.assert_allclose(y, 0.5 * ys, atol=1e-12)
    assert y[-1] == pytest.approx(0.5 * B / A2, rel=1e-6)  # settled at the static gain


def test_piecewise_constant_input_matches_scipy_zoh():
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, 2000)
    stage = linear_stage()
    y, _ = stage.run_open_loop(u)
    sysd = signal.cont2discrete(signal.tf2ss([B], [1.0, A1, A2]), DT, method="zoh")
    _, yd, _ = signal.dlsim(sysd, u)
    np.testing.assert_allclose(y, yd[:, 0], atol=1e-10)


def test_exact_stepping_is_not_euler():
    # Euler on the same model would differ visibly at 10 kHz; ZOH reproduces exp(A dt).
    zoh = zoh_discretize(A1, A2, DT)
    wn, zeta = natural_frequency(ModelParams(A1, A2, B))
    lam = -zeta * wn + 1j * wn * np.sqrt(1 - zeta**2)
    assert np.sort(np.abs(np.linalg.eigvals(zoh.phi)))[0] == pytest.approx(abs(np.exp(lam * DT)), rel=1e-12)


def test_constant_drift_settles_at_d_over_a2():
    stage = linear_stage(drift_offset=1e5)
    y, _ = stage.run_open_loop(np.zeros(20000))
    assert y[-1] == pytest.approx(1e5 / A2, rel=1e-6)  # 0.193 V = 1.93 µm


def test_sinusoidal_drift_term_is_applied():
    # d(t) = d0 + d1 sin(wd t) enters x'' directly: G_d(s) = 1 / (s^2 + a1 s + a2), held per sample.
    stage = linear_stage(drift_offset=1e4, drift_amplitude=3e3, drift_omega_rad_s=50.0)
    y, _ = stage.run_open_loop(np.zeros(20000))
    t = np.arange(20000) * DT
    sysd = signal.cont2discrete(signal.tf2ss([1.0], [1.0, A1, A2]), DT, method="zoh")
    _, yd, _ = signal.dlsim(sysd, 1e4 + 3e3 * np.sin(50.0 * t))
    np.testing.assert_allclose(y, yd[:, 0], atol=1e-12)


def test_quantization_and_clamps():
    cfg = StageConfig()
    phys = build_stage_physics(cfg, DT, drift=False, noise=False)
    stage = VirtualStage(phys)
    lsb = 20.0 / (2**16 - 1)
    assert stage.write_v(20.0) == pytest.approx(10.0)  # DAC range ±10 V
    assert stage.write_v(-5.0) == pytest.approx(-2.0)  # E-505 input clamp -2 V
    applied = stage.write_v(1.23456)
    assert abs(applied - 1.23456) <= lsb / 2 + 1e-12
    assert ((applied + 10.0) / lsb) == pytest.approx(round((applied + 10.0) / lsb), abs=1e-6)
    y = stage.read_v()
    assert ((y + 10.0) / lsb) == pytest.approx(round((y + 10.0) / lsb), abs=1e-6)


def test_sensor_noise_rms_and_reproducibility():
    cfg = StageConfig()
    phys = build_stage_physics(cfg, DT, drift=False, noise=True)
    a = VirtualStage(phys, seed=3).run_open_loop(np.zeros(20000))[0]
    b = VirtualStage(phys, seed=3).run_open_loop(np.zeros(20000))[0]
    np.testing.assert_array_equal(a, b)
    assert np.std(a) == pytest.approx(1e-3, rel=0.05)


def test_sample_interface_equals_block_interface():
    phys = build_stage_physics(StageConfig(), DT)
    u = 3.0 + 2.0 * np.sin(np.arange(500) * 0.05)
    block = VirtualStage(phys, seed=5).run_open_loop(u)[0]
    s = VirtualStage(phys, seed=5)
    # read_v draws one noise sample per call, the block run draws them all at once:
    # the generator gives the same stream either way.
    step = []
    for uk in u:
        step.append(s.read_v())
        s.write_v(uk)
    np.testing.assert_array_equal(block, np.array(step))
