"""Each control law's step against hand-computed values, and the literal-kp instability."""

from __future__ import annotations

import numpy as np
import pytest

from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers import make_controller
from piezoctl.controllers.analysis import spectral_radius
from piezoctl.models.static import StaticHysteresis

MODEL = ModelParams(a1=1650.0, a2=5.19e5, b=5.53e5)
DT = 1e-4
# A flat h1 of 0.2 V with |A_in|/|A_out| = 4/4.5, so H = 0.2 V at every phase.
FF = StaticHysteresis(h1_v=np.full(8, 0.2), a_in_v=4.0, a_out_v=4.5)
KAPPA = 4.0 / 4.5
EMK = GainSet("emk", lam=90.0, alpha=4130.0)
OBS = GainSet("observer", lam=90.0, alpha=4130.0, k1=530.0)

# Two samples: (x, x_d, dx_d, ddx_d) in V, V/s, V/s^2.
S0 = (0.10, 0.0, 2.0, 30.0)
S1 = (0.12, 0.0002, 2.0, 30.0)
R0 = 0.0 - 2.0 + 4130.0 * (0.10 - 0.0)  # δx_0 = 0 → r_0 = 411
DX1 = (0.12 - 0.10) / DT  # backward difference: 200 V/s
R1 = DX1 - 2.0 + 4130.0 * (0.12 - 0.0002)  # 692.774


def emk_by_hand(x, dx, dxd, ddxd, r):
    """Eq (61) with δδx_d read as δ²x_d."""
    return (1650.0 * dx + 5.19e5 * x - 4130.0 * dx + 4130.0 * dxd + ddxd - 90.0 * r) / 5.53e5 - KAPPA * 0.2


def test_emk_step_by_hand():
    c = make_controller(EMK, MODEL, DT, period_s=0.5, feedforward=FF)
    u0 = c.step(*S0, 0.0)
    assert pytest.approx(411.0) == R0
    assert u0 == pytest.approx((5.19e5 * 0.1 + 4130.0 * 2.0 + 30.0 - 90.0 * 411.0) / 5.53e5 - KAPPA * 0.2, rel=1e-12)
    u1 = c.step(*S1, 1.0)
    assert u1 == pytest.approx(emk_by_hand(0.12, DX1, 2.0, 30.0, R1), rel=1e-12)
    assert c.parts[0] + c.parts[1] == pytest.approx(u1)  # u = u1 + u2
    assert c.parts[1] == pytest.approx(-KAPPA * 0.2)


def test_observer_step_by_hand():
    c = make_controller(OBS, MODEL, DT, period_s=0.5, feedforward=FF)
    u0 = c.step(*S0, 0.0)
    d0 = 0.0 + 530.0 * R0  # d̂ = z + k1 r, z_0 = 0
    assert c.parts[3] == pytest.approx(d0)
    assert u0 == pytest.approx(emk_by_hand(0.10, 0.0, 2.0, 30.0, R0) - d0 / 5.53e5, rel=1e-12)
    # Eq 23: δz = k1 [a1 δx + a2 x - α δx + α δx_d + δ²x_d - b κ H - b u - d̂]; with u from
    # eq 62 the bracket is λ r, so z_1 = ΔT k1 λ r_0.
    z1 = DT * 530.0 * 90.0 * R0
    u1 = c.step(*S1, 1.0)
    d1 = z1 + 530.0 * R1
    assert c.parts[3] == pytest.approx(d1, rel=1e-12)
    assert u1 == pytest.approx(emk_by_hand(0.12, DX1, 2.0, 30.0, R1) - d1 / 5.53e5, rel=1e-12)


def test_nesting_observer_with_k1_zero_is_emk():
    a = make_controller(EMK, MODEL, DT, 0.5, FF)
    b = make_controller(GainSet("observer", 90.0, 4130.0, k1=0.0), MODEL, DT, 0.5, FF)
    rng = np.random.default_rng(0)
    for _ in range(50):
        args = (*rng.normal(size=4), rng.uniform(0, 6))
        assert a.step(*args) == b.step(*args)


def test_proposed_learning_memory_by_hand():
    # Period T = 2.5 samples: the memory must delay by 2.5 samples, interpolating.
    g = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0, rho=1e9)
    c = make_controller(g, MODEL, DT, period_s=2.5 * DT, feedforward=FF)
    kp = 6000.0 * DT  # continuous-time learning gain (default)
    xs = [0.10, 0.12, 0.11, 0.13, 0.125, 0.14]
    f_hat, r = [], []
    for x in xs:
        c.step(x, 0.0, 0.0, 0.0, 0.0)
        r.append(c.parts[5])
        f_hat.append(c.parts[4])
    # First period (t_k <= T): f̂ = -kp (t_k / T) r.
    for k in range(3):
        assert f_hat[k] == pytest.approx(-kp * (k / 2.5) * r[k], rel=1e-12)
    # Then f̂_k = f̂(t_k - T) - kp r_k with f̂(t_k - T) halfway between two stored samples.
    assert f_hat[3] == pytest.approx(0.5 * (f_hat[0] + f_hat[1]) - kp * r[3], rel=1e-12)
    assert f_hat[4] == pytest.approx(0.5 * (f_hat[1] + f_hat[2]) - kp * r[4], rel=1e-12)
    assert f_hat[5] == pytest.approx(0.5 * (f_hat[2] + f_hat[3]) - kp * r[5], rel=1e-12)
    assert c.parts[2] == pytest.approx(19.0 * f_hat[5] / 5.53e5)  # u3 = kq f̂ / b (eq 21)


def test_learning_saturation_rho():
    g = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0, rho=0.5, learning_law="literal")
    c = make_controller(g, MODEL, DT, period_s=2.0 * DT)
    out = []
    for x in [0.1, 0.1, 0.1, 0.1]:
        c.step(x, 0.0, 0.0, 0.0, 0.0)
        out.append((c.parts[4], c.parts[5]))
    # k = 3 > N = 2: f̂_3 = Sat_0.5(f̂_1) - kp r_3, f̂_1 = -kp (1/2) r_1 is far below -0.5.
    assert out[1][0] < -0.5
    assert out[3][0] == pytest.approx(-0.5 - 6000.0 * out[3][1], rel=1e-12)


def test_reset_clears_state():
    g = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0)
    c = make_controller(g, MODEL, DT, period_s=0.01, feedforward=FF)
    first = [c.step(0.1 * k, 0.0, 0.0, 0.0, 0.0) for k in range(200)]
    c.reset()
    again = [c.step(0.1 * k, 0.0, 0.0, 0.0, 0.0) for k in range(200)]
    assert first == again


def test_literal_kp_is_unstable_at_10khz():
    # Table 1's kp taken literally puts kp·kq = 114 000 on r within one sample.
    lit = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0, learning_law="literal")
    cont = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0)
    assert spectral_radius(lit, MODEL, DT) == pytest.approx(5.0, abs=0.5)
    assert spectral_radius(cont, MODEL, DT) < 1.0
    for g in (EMK, OBS):
        assert spectral_radius(g, MODEL, DT) < 1.0


def test_literal_stability_bound_near_12000():
    def rho(kpkq):
        return spectral_radius(GainSet("proposed", 90.0, 4130.0, 530.0, kp=kpkq / 19.0, kq=19.0,
                                       learning_law="literal"), MODEL, DT)

    assert rho(10_000) < 1.0 < rho(16_000)
    lo, hi = 10_000.0, 16_000.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rho(mid) < 1.0 else (lo, mid)
    assert 11_000 < lo < 15_000  # the prototype measured ≈ 12 000


def test_q_filter_taps_are_zero_phase_with_unit_dc_gain():
    from piezoctl.controllers.composite import q_filter_taps

    q = q_filter_taps(500.0, DT)
    assert q.size == 2 * 20 + 1
    np.testing.assert_allclose(q, q[::-1], atol=1e-15)  # symmetric: zero phase
    assert q.sum() == pytest.approx(1.0, abs=1e-12)
    assert q_filter_taps(0.0, DT).size == 0


def test_q_filtered_memory_by_hand():
    from piezoctl.controllers.composite import q_filter_taps

    fc = 3000.0  # m = ceil(fs / fc) = 4 taps each side
    q = q_filter_taps(fc, DT)
    m = q.size // 2
    n_per = 20.5
    g = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0, rho=1e9, q_filter_hz=fc)
    c = make_controller(g, MODEL, DT, period_s=n_per * DT)
    kp = 6000.0 * DT
    rng = np.random.default_rng(2)
    f_hat, r = [], []
    for _ in range(80):
        c.step(0.1 + 0.01 * rng.normal(), 0.0, 0.0, 0.0, 0.0)
        f_hat.append(c.parts[4])
        r.append(c.parts[5])
    f_hat = np.array(f_hat)

    def at(pos):  # f̂ at a fractional sample index, 0 before the start
        return np.interp(pos, np.arange(f_hat.size), f_hat, left=0.0)

    for k in range(21, 80):
        filtered = sum(q[m + j] * at(k - n_per + j) for j in range(-m, m + 1))
        assert f_hat[k] == pytest.approx(filtered - kp * r[k], rel=1e-10, abs=1e-12)


def test_q_filter_longer_than_period_refused():
    from piezoctl.errors import ConfigError

    g = GainSet("proposed", 90.0, 4130.0, k1=530.0, kp=6000.0, kq=19.0, q_filter_hz=100.0)
    with pytest.raises(ConfigError, match="q_filter_hz"):
        make_controller(g, MODEL, DT, period_s=50 * DT)
