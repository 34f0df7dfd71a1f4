"""The PID baseline: the IMC rule, hand-computed steps, notch, anti-windup, closed loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import signal

from piezoctl.config import gain_set
from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers import make_controller
from piezoctl.controllers.analysis import spectral_radius
from piezoctl.controllers.pid import imc_gains, notch_coefficients
from piezoctl.sim.tracking import run_tracking

MODEL = ModelParams(a1=1650.0, a2=5.19e5, b=5.53e5)
DT = 1e-4


def test_imc_rule_cancels_the_model():
    # C(s) G(s) = (kd s² + kp s + ki)/s · b/(s² + a1 s + a2) must equal 1/(τc s).
    tau = 1e-3
    kp, ki, kd = imc_gains(MODEL, tau)
    for s in (1j * 10.0, 1j * 700.0, 3.0 + 200j):
        loop = (kd * s * s + kp * s + ki) / s * MODEL.b / (s * s + MODEL.a1 * s + MODEL.a2)
        assert loop == pytest.approx(1.0 / (tau * s), rel=1e-12)


def test_pid_step_by_hand():
    g = GainSet("pid", 0.0, 0.0, kp=2.0, ki=300.0, kd=0.01, tau_c_s=1e-3, d_filter_ratio=10.0)
    c = make_controller(g, MODEL, DT, period_s=0.1)
    ff = MODEL.a2 / MODEL.b
    tf = 1e-3 / 10.0
    u0 = c.step(0.10, 0.30, 0.0, 0.0, 0.0)  # e0 = 0.2, no derivative at k = 0
    assert u0 == pytest.approx(2.0 * 0.2 + 0.0 + 0.0 + ff * 0.30, rel=1e-12)
    u1 = c.step(0.15, 0.31, 0.0, 0.0, 0.0)  # e1 = 0.16, I = ΔT·ki·e0, D = kd Δe/(Tf + ΔT)
    d1 = 0.01 * (0.16 - 0.2) / (tf + DT)
    assert u1 == pytest.approx(2.0 * 0.16 + DT * 300.0 * 0.2 + d1 + ff * 0.31, rel=1e-12)
    assert c.parts[0] + c.parts[1] == pytest.approx(u1)


def test_notch_is_zero_at_its_frequency():
    b0, b1, b2, a1, a2 = notch_coefficients(115.0, 1.0, DT)
    w, h = signal.freqz([b0, b1, b2], [1.0, a1, a2], worN=[0.0, 115.0, 2000.0], fs=1.0 / DT)
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-12)
    assert abs(h[1]) < 1e-9
    assert abs(h[2]) > 0.9


def test_anti_windup_holds_the_integrator():
    g = GainSet("pid", 0.0, 0.0, tau_c_s=1e-3)
    held = make_controller(g, MODEL, DT, period_s=0.1, u_limits_v=(-2.0, 12.0))
    free = make_controller(g, MODEL, DT, period_s=0.1, u_limits_v=(-np.inf, np.inf))
    for c in (held, free):
        for _ in range(2000):  # a reference far above what the amplifier can reach
            c.step(0.0, 50.0, 0.0, 0.0, 0.0)
    assert held.state[1] == 0.0  # never wound up while u was beyond 12 V with e > 0
    assert free.state[1] == pytest.approx(2000 * DT * held.ki * 50.0, rel=1e-12)
    for _ in range(200):  # a reachable reference: u back inside, integration resumes
        held.step(0.0, 0.01, 0.0, 0.0, 0.0)
    assert held.state[1] > 0.0


def test_default_pid_is_stable_and_tracks(paper_cfg, paper_cal):
    g = gain_set(paper_cfg, "pid")  # not in paper.yaml: the IMC rule's defaults
    assert g.controller == "pid" and g.tau_c_s == 1e-3
    assert spectral_radius(g, paper_cfg.model, DT) < 1.0
    assert spectral_radius(g, paper_cfg.model, DT, plant=paper_cfg.stage.model) < 1.0
    r = run_tracking(paper_cfg, "pid", 30.0, paper_cal.hysteresis, duration_s=2.0)
    assert r.metrics.mae_um < 0.5 and set(r.traces) >= {"u1", "u2"}
    lo, hi = paper_cfg.stage.amplifier_input_v
    assert lo < r.metrics.u_min_v and r.metrics.u_max_v < hi


def test_faster_target_tracks_better(paper_cfg, paper_cal):
    fast = dataclasses.replace(gain_set(paper_cfg, "pid"), tau_c_s=5e-4)
    cfg = dataclasses.replace(paper_cfg, gains={**paper_cfg.gains, "pid": fast})
    slow = run_tracking(paper_cfg, "pid", 30.0, paper_cal.hysteresis, duration_s=1.0).metrics.mae_um
    quick = run_tracking(cfg, "pid", 30.0, paper_cal.hysteresis, duration_s=1.0).metrics.mae_um
    assert quick < slow
