"""The fused loop against an independent, plain-Python computation of the same signal chain.

The compiled loop (:func:`piezoctl.sim.loop.closed_loop`) is written for speed: time-only work in
passes of its own, ring-buffer indices without divisions, play operators as selects, scratch
kept in the outputs.  This module writes the chain the way the equations read (stage module
docstring, eq 17-23 and 34-35 of the composite law, the PID of controllers.pid), sample by
sample, with Python floats, ``%`` and ``math``, and checks that both give the same numbers to
1e-12 relative (they agree bit for bit on this machine: the same IEEE operations in the same
order) for every controller kind, with sensor noise, converter quantisation, the drift, the
hysteresis feedforward, the learning memory past its first period and the optional Q-filter.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from piezoctl.config.schema import GainSet
from piezoctl.controllers import make_controller
from piezoctl.controllers.law import PARTS
from piezoctl.models.stage import VirtualStage, build_stage_physics
from piezoctl.reference import PeriodicReference
from piezoctl.sim.tracking import run_closed_loop, run_summary, run_tracking

OMEGA = 50.0  # period 1256.6 samples: 2500 samples run the learning law's both cases
N = 2500


def _quantize(v, lsb, lo, hi):
    v = min(max(v, lo), hi)
    if lsb > 0.0:
        v = min(lo + math.floor((v - lo) / lsb + 0.5) * lsb, hi)
    return v


def _lookup(table, phase):
    m = len(table)
    pos = phase * (m / (2.0 * math.pi))
    i = math.floor(pos)
    f = pos - i
    i0 = int(i) % m
    return (1.0 - f) * table[i0] + f * table[(i0 + 1) % m]


def _delayed(mem, pos):
    i0 = math.floor(pos)
    frac = pos - i0
    return (1.0 - frac) * mem[i0 % len(mem)] + frac * mem[(i0 + 1) % len(mem)]


def _composite(g, ctrl, dt, nper, taps, table, kappa):
    """The composite law (eq 17-23, 34-35) as a closure over its state; returns step(x, xd, dxd, ddxd, ph)."""
    a1, a2, b = ctrl.model.a1, ctrl.model.a2, ctrl.model.b
    k1 = g.k1 if g.controller != "emk" else 0.0
    learning = g.controller == "proposed"
    kq = g.kq if learning else 0.0
    kp = g.kp * dt if learning else 0.0
    mem = [0.0] * ctrl.memory.size
    st = {"k": 0, "xprev": 0.0, "z": 0.0}
    qm = len(taps) // 2

    def step(x, xd, dxd, ddxd, ph):
        k = st["k"]
        dx = 0.0 if k == 0 else (x - st["xprev"]) / dt
        r = dx - dxd + g.alpha * (x - xd)
        d_hat = st["z"] + k1 * r
        base = a1 * dx + a2 * x - g.alpha * dx + g.alpha * dxd + ddxd
        h_ff = b * kappa * _lookup(table, ph)
        f_hat = 0.0
        if learning:
            if k <= nper:
                f_hat = -kp * (k / nper) * r
            else:
                if qm == 0:
                    f_del = _delayed(mem, k - nper)
                else:
                    f_del = 0.0
                    for j in range(-qm, qm + 1):
                        f_del += taps[qm + j] * _delayed(mem, k - nper + j)
                f_hat = min(max(f_del, -g.rho), g.rho) - kp * r  # eq 35's Sat_ρ, then eq 34
            mem[k % len(mem)] = f_hat
        u1 = (base - d_hat - g.lam * r) / b
        u2 = -h_ff / b
        u3 = kq * f_hat / b
        u = u1 + u2 + u3
        st["z"] += dt * k1 * (base - h_ff - b * u - d_hat)
        st["xprev"], st["k"] = x, k + 1
        return u, (u1, u2, u3, d_hat, f_hat, r)

    return step


def _pid(ctrl, dt):
    """The PID baseline (controllers.pid docstring) as a closure; same interface as _composite."""
    p = ctrl.params
    kp, ki, kd = ctrl.kp, ctrl.ki, ctrl.kd
    tf, ff = ctrl.gains.tau_c_s / ctrl.gains.d_filter_ratio, ctrl.model.a2 / ctrl.model.b
    notch = bool(ctrl.gains.notch_hz)
    b0, b1, b2, na1, na2 = p[8:13]
    umin, umax = p[6], p[7]
    st = {"k": 0, "eprev": 0.0, "i": 0.0, "d": 0.0, "x1": 0.0, "x2": 0.0, "y1": 0.0, "y2": 0.0}

    def step(x, xd, dxd, ddxd, ph):
        e = xd - x
        de = 0.0 if st["k"] == 0 else e - st["eprev"]
        st["d"] = (tf * st["d"] + kd * de) / (tf + dt)
        fb = kp * e + st["i"] + st["d"]
        if notch:
            y = b0 * fb + b1 * st["x1"] + b2 * st["x2"] - na1 * st["y1"] - na2 * st["y2"]
            st["x2"], st["x1"], st["y2"], st["y1"] = st["x1"], fb, st["y1"], y
            fb = y
        u = fb + ff * xd
        if not ((u >= umax and e > 0.0) or (u <= umin and e < 0.0)):
            st["i"] += dt * ki * e
        st["eprev"], st["k"] = e, st["k"] + 1
        return u, (fb, ff * xd, 0.0, 0.0, 0.0, e)

    return step


def reference_loop(cfg, gains, table, seed):
    """Plain-Python closed loop: (x, u, ua, parts (6, N), x_true), sensor V and V."""
    dt = cfg.dt_s
    phys = build_stage_physics(cfg.stage, dt)
    ref = PeriodicReference.from_config(cfg.reference, OMEGA)
    rs = ref.sample(N, dt)
    ctrl = make_controller(gains, cfg.model, dt, ref.period_s, table, cfg.stage.amplifier_input_v)
    if gains.controller == "pid":
        step = _pid(ctrl, dt)
    else:
        taps = list(ctrl.params[13:])
        step = _composite(gains, ctrl, dt, ref.period_s / dt, taps, list(ctrl.table), ctrl.feedforward.kappa)
    noise = np.random.default_rng(seed).standard_normal(N) * phys.noise_v if phys.noise_v else np.zeros(N)
    zoh = phys.kernel_params()[:6]  # Φ (row-major) and Γ of the exact ZOH step, from the plant module
    h = phys.hysteresis
    play = [0.0] * h.n
    x, v = 0.0, 0.0
    out = np.zeros((10, N))
    for k in range(N):
        y = _quantize(x + noise[k], phys.adc.lsb_v, phys.adc.lo_v, phys.adc.hi_v)
        u, parts = step(y, rs.x_d[k], rs.dx_d[k], rs.ddx_d[k], rs.phase_rad[k])
        ua = _quantize(u, phys.dac.lsb_v, phys.dac.lo_v, phys.dac.hi_v)
        ua = min(max(ua, phys.amplifier_input_v[0]), phys.amplifier_input_v[1])
        gam = h.w0 * ua
        for i in range(h.n):  # F_r[u]_k = max(u_k - r, min(u_k + r, F_r[u]_{k-1}))
            play[i] = max(ua - h.thresholds_v[i], min(ua + h.thresholds_v[i], play[i]))
            gam += h.weights[i] * play[i]
        w = phys.b * gam + phys.drift_offset + phys.drift_amplitude * math.sin(phys.drift_omega_rad_s * (k * dt))
        out[:, k] = (y, u, ua, *parts, x)
        x, v = zoh[0] * x + zoh[1] * v + zoh[4] * w, zoh[2] * x + zoh[3] * v + zoh[5] * w
    return out[0], out[1], out[2], out[3:9], out[9], rs, ctrl, phys


def _gain_sets(cfg):
    prop = cfg.gains["proposed"]
    return {
        "proposed": prop,
        "proposed_q_filter": dataclasses.replace(prop, q_filter_hz=300.0),
        "observer": cfg.gains["observer"],
        "emk": cfg.gains["emk"],
        "pid": GainSet("pid", lam=0.0, alpha=0.0),
        "pid_notch": GainSet("pid", lam=0.0, alpha=0.0, notch_hz=800.0),
    }


@pytest.mark.parametrize("name", ["proposed", "proposed_q_filter", "observer", "emk", "pid", "pid_notch"])
@pytest.mark.parametrize("feedforward", [True, False])
def test_fused_loop_matches_the_plain_python_chain(paper_cfg, paper_cal, name, feedforward):
    gains = _gain_sets(paper_cfg)[name]
    table = paper_cal.hysteresis if feedforward else None
    seed = 3
    want = reference_loop(paper_cfg, gains, table, seed)
    x_ref, u_ref, ua_ref, parts_ref, xt_ref, rs, ctrl, phys = want
    xt = np.zeros(N)
    x, u, ua, parts, done = run_closed_loop(VirtualStage(phys, seed=seed), ctrl, rs, xt)
    assert done == N
    for got, ref in ((x, x_ref), (u, u_ref), (ua, ua_ref), (xt, xt_ref), *zip(parts, parts_ref, strict=True)):
        scale = max(1e-300, float(np.max(np.abs(ref))))
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * scale)
    assert np.ptp(ua) > 1.0  # the run moves the stage
    if name.startswith("proposed"):  # and the learning memory is read past its first period
        assert np.all(parts[PARTS.index("u3")][int(ctrl.period_samples) + 2:] != 0.0)


def test_summary_run_gives_run_trackings_metrics_bit_for_bit(paper_cfg, paper_cal):
    # run_summary computes in place into reused arrays; the numbers must be run_tracking's.
    for name in ("proposed", "emk"):
        for w in (10.0, 50.0):
            full = run_tracking(paper_cfg, name, w, paper_cal.hysteresis, duration_s=0.5)
            brief = run_summary(paper_cfg, name, w, paper_cal.hysteresis, duration_s=0.5, rails_v=(0.5, 6.0))
            assert brief.metrics == full.metrics
            u = full.traces["u"]
            assert brief.rail_frac == np.count_nonzero((u <= 0.5) | (u >= 6.0)) / u.size
            assert 0.0 < brief.rail_frac < 1.0  # the rails chosen cut through u: the count is exercised


def test_reused_noise_is_the_generators_stream_and_leaves_it_where_a_draw_would(paper_cfg):
    phys = build_stage_physics(paper_cfg.stage, paper_cfg.dt_s)
    fresh = np.random.default_rng(11)
    want_first, want_next = fresh.standard_normal(5000) * phys.noise_v, fresh.standard_normal(7) * phys.noise_v
    for _ in range(2):  # the second stage gets the kept draw
        stage = VirtualStage(phys, seed=11)
        first = stage.noise(5000)
        np.testing.assert_array_equal(first, want_first)
        np.testing.assert_array_equal(stage.noise(7), want_next)
        first[:] = 0.0  # a caller's copy: writing to it must not reach the next stage
    stage.reset()
    np.testing.assert_array_equal(stage.noise(5000), want_first)


def test_reused_reference_is_not_exposed_to_writes(paper_cfg, paper_cal):
    a = run_tracking(paper_cfg, "emk", 30.0, paper_cal.hysteresis, duration_s=0.2)
    a.traces["t"][:] = -1.0
    b = run_tracking(paper_cfg, "emk", 30.0, paper_cal.hysteresis, duration_s=0.2)
    np.testing.assert_array_equal(b.traces["t"], np.arange(b.traces["t"].size) * paper_cfg.dt_s)
    assert a.metrics == b.metrics
