"""Linear analysis of a gain set at a sampling period.

The composite law is linear away from saturation, and so is the model without
hysteresis and drift.  :func:`per_sample_matrix` builds the closed loop's
state-transition matrix over one sample — plant state [x, x'] (exact ZOH of
the model) and controller state [x_{k-1}, z] — with the learning memory's
delayed term held (the loop a learning update closes within one sample, its
term ``-κ_p r_k``).  Its spectral radius must be below 1: Table 1's kp taken
literally (κ_p·kq = 114 000 acting on r) gives about 5 at ΔT = 1e-4 s.

The matrix is obtained by probing the real kernel with unit states, so it is
the loop the simulations and sessions actually run, not a re-derivation.
:func:`steady_drift_error_v` extends it by a constant drift on the plant
input and solves for the loop's steady error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers.composite import make_controller
from piezoctl.controllers.law import PARTS
from piezoctl.jit import python_kernel
from piezoctl.models.plant import zoh_discretize


def _probe(gains: GainSet, model: ModelParams, dt_s: float, plant: ModelParams | None):
    """One-sample map of the real kernel around the plant, as a function of (state, drift, memory).

    Returns a function ``step(v, d=0, w=0) -> (v_next, parts)`` acting on
    v = [x, x', c...] (sensor V, V/s, then the controller's linear states,
    e.g. x_{k-1} and z for the paper's laws) with the reference at zero, a
    constant plant input d (sensor V/s^2) added to ``b·u``, and every stored
    sample of the learning memory equal to w, so that its delayed term reads
    back w; ``parts`` are the controller's parts (:data:`PARTS` order), valid
    until the next call.  Also returns the state size n.  The map is linear
    in (v, d, w), so probing it with unit vectors gives the closed loop.

    The Q-filter is dropped: with the memory held constant it has no effect,
    and its reach could exceed the probe's arbitrary 1-s period and be refused.
    """
    plant = plant or model
    zoh = zoh_discretize(plant.a1, plant.a2, dt_s)
    if gains.q_filter_hz:
        gains = replace(gains, q_filter_hz=0.0)
    ctrl = make_controller(gains, model, dt_s, period_s=1.0, u_limits_v=(-np.inf, np.inf))
    idx = list(ctrl.probe_indices)
    n = 2 + len(idx)
    # The kernel's own arithmetic, interpreted: a few dozen probes need no numba start (~0.5 s).
    kernel = python_kernel(ctrl.kernel)

    def step(v: np.ndarray, d: float = 0.0, w: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        ctrl.reset()
        ctrl.set_steady()
        ctrl.state[idx] = v[2:]
        mem = np.full(ctrl.memory.size, float(w))
        u = kernel(ctrl.params, ctrl.state, mem, ctrl.table, v[0], 0.0, 0.0, 0.0, 0.0, ctrl.parts)
        xv = zoh.phi @ v[:2] + zoh.gamma * (plant.b * u + d)
        return np.concatenate([xv, ctrl.state[idx]]), ctrl.parts

    return step, n


def per_sample_matrix(gains: GainSet, model: ModelParams, dt_s: float,
                      plant: ModelParams | None = None) -> np.ndarray:
    """Closed-loop transition matrix over one sample, shape (n, n).

    Parameters
    ----------
    gains : GainSet
    model : ModelParams
        Nominal model the controller uses.
    dt_s : float
        Sampling period, s.
    plant : ModelParams, optional
        Plant the loop is closed around (default: the nominal model).

    Returns
    -------
    ndarray, shape (n, n)
        Acting on [x, x', controller states] with the reference at zero:
        [x, x', x_{k-1}, z] for observer and proposed, [x, x', x_{k-1}] for
        EMK (no observer state), [x, x', e_{k-1}, ∫, D(, notch)] for pid.
    """
    step, n = _probe(gains, model, dt_s, plant)
    m = np.zeros((n, n))
    for j in range(n):
        v = np.zeros(n)
        v[j] = 1.0
        m[:, j] = step(v)[0]
    return m


def spectral_radius(gains: GainSet, model: ModelParams, dt_s: float,
                    plant: ModelParams | None = None) -> float:
    """Largest |eigenvalue| of :func:`per_sample_matrix`; below 1 means stable."""
    return float(np.max(np.abs(np.linalg.eigvals(per_sample_matrix(gains, model, dt_s, plant)))))


def steady_drift_error_v(gains: GainSet, model: ModelParams, dt_s: float, drift: float,
                         plant: ModelParams | None = None) -> float:
    """Steady tracking error of the linear loop to a constant drift, sensor V.

    The drift enters the plant as ``w = b·u + d`` (ZOH), so the loop is
    ``v_{k+1} = M v_k + G d`` with M from :func:`per_sample_matrix` and G
    probed from the same kernel; with the reference at zero the steady state
    is ``v = (I - M)^{-1} G d`` and the error is its x.  EMK, which does not
    estimate d, settles at ``d / (λ α)`` (exactly, when model and plant share
    a2 and b); the observer-based laws integrate it away.

    Parameters
    ----------
    gains : GainSet
    model : ModelParams
        Nominal model the controller uses.
    dt_s : float
        Sampling period, s.
    drift : float
        Constant drift d on x'', sensor V/s^2.
    plant : ModelParams, optional
        Plant the loop is closed around (default: the nominal model).

    Returns
    -------
    float
        Steady error x - x_d, sensor V (x 10 for µm).  It is the fixed point
        of the loop; it is reached only if :func:`spectral_radius` < 1.
    """
    step, n = _probe(gains, model, dt_s, plant)
    m = per_sample_matrix(gains, model, dt_s, plant)
    g = step(np.zeros(n), d=float(drift))[0]
    return float(np.linalg.solve(np.eye(n) - m, g)[0])


# -- the learning memory, period to period (the lifted loop) ---------------------------------------

#: Growth factors within this of 1 count as neutral: the memory's DC, which the observer
#: absorbs, has a growth factor of exactly 1.
NEUTRAL_GROWTH = 1e-9


def learning_io(gains: GainSet, model: ModelParams, dt_s: float,
                plant: ModelParams | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The per-sample loop with the learning memory's delayed term as its input.

    With ``w_k`` the term the learning law reads back from one period ago
    (``Sat_ρ(Q[f̂](t_k − T))``, unsaturated), the loop is
    ``v_{k+1} = M v_k + B w_k`` and the learnt term written back is
    ``f̂_k = C v_k + D w_k`` (reference at zero, no hysteresis or drift).
    Probed from the real kernel, as :func:`per_sample_matrix`.

    Parameters
    ----------
    gains : GainSet
        A ``proposed`` gain set (its Q-filter is applied separately, see
        :func:`period_growth`).
    model : ModelParams
        Nominal model the controller uses.
    dt_s : float
        Sampling period, s.
    plant : ModelParams, optional
        Plant the loop is closed around (default: the nominal model).

    Returns
    -------
    m : ndarray, shape (n, n)
    b : ndarray, shape (n,)
    c : ndarray, shape (n,)
    d : float
        In the state units of :func:`per_sample_matrix`; f̂ and w in sensor V/s.
    """
    step, n = _probe(gains, model, dt_s, plant)
    i_fhat = PARTS.index("f_hat")
    m, c = np.zeros((n, n)), np.zeros(n)
    for j in range(n):
        v = np.zeros(n)
        v[j] = 1.0
        m[:, j], parts = step(v)
        c[j] = parts[i_fhat]
    b, parts = step(np.zeros(n), w=1.0)
    d = float(parts[i_fhat])
    return m, b, c, d


@dataclass(frozen=True)
class PeriodGrowth:
    """How the learning memory grows from one reference period to the next.

    Attributes
    ----------
    freq_hz : ndarray, shape (F,)
        Frequencies of the memory's components, Hz (0 to Nyquist).
    growth : ndarray, shape (F,)
        Growth factor per period of each component, dimensionless:
        ``|T(e^{jθ})| · |I(e^{jθ})| · |Q(e^{jθ})|`` with T the per-sample loop
        from the read-back to the learnt term, I the memory's linear
        interpolation over the fractional part of the period and Q the
        Q-filter.  Above 1 the component grows period by period.
    period_samples : float
        Reference period T/ΔT the memory delays by.
    q_filter_hz : float
        Q-filter cut-off applied (0: none), Hz.
    """

    freq_hz: np.ndarray
    growth: np.ndarray
    period_samples: float
    q_filter_hz: float

    @property
    def peak(self) -> float:
        """Largest growth factor per period over frequency."""
        return float(self.growth.max())

    @property
    def peak_hz(self) -> float:
        """Frequency of the largest growth factor, Hz."""
        return float(self.freq_hz[int(np.argmax(self.growth))])

    @property
    def divergent(self) -> bool:
        """Whether some component of the memory grows (peak above 1 + :data:`NEUTRAL_GROWTH`)."""
        return self.peak > 1.0 + NEUTRAL_GROWTH

    @property
    def periods_to_double(self) -> float:
        """Periods for the fastest-growing component to double (inf when none grows)."""
        return math.log(2.0) / math.log(self.peak) if self.divergent else math.inf


def period_growth(gains: GainSet, model: ModelParams, dt_s: float, period_s: float,
                  plant: ModelParams | None = None, q_filter_hz: float | None = None,
                  points: int = 4097) -> PeriodGrowth:
    """The lifted (period-to-period) analysis of the repetitive learning loop.

    Linearised away from saturation, the memory's component at frequency Ω
    returns one period later multiplied by ``T(z) · I(z) · Q(z) · z^{-n}`` at
    ``z = e^{jΩΔT}``: T from :func:`learning_io`, ``I(z) = (1-φ) + φ z^{-1}``
    the linear interpolation of the stored period ``N = n + φ`` samples, and
    Q the zero-phase Q-filter.  A gain set whose per-sample loop is stable
    (:func:`spectral_radius` < 1) can still let the memory grow slowly at
    frequencies where this exceeds 1, e.g. when T is a whole number of
    samples (I ≡ 1) and there is no Q-filter.

    Parameters
    ----------
    gains : GainSet
        A ``proposed`` gain set.
    model : ModelParams
        Nominal model.
    dt_s : float
        Sampling period, s.
    period_s : float
        Reference period T, s.
    plant : ModelParams, optional
        Plant (default: the nominal model).
    q_filter_hz : float, optional
        Q-filter cut-off to apply, Hz (default: the gain set's; 0: none).
    points : int
        Frequencies evaluated, evenly from 0 to Nyquist.

    Returns
    -------
    PeriodGrowth
    """
    from piezoctl.controllers.composite import q_filter_taps

    q_hz = gains.q_filter_hz if q_filter_hz is None else float(q_filter_hz)
    m, b, c, d = learning_io(gains, model, dt_s, plant)
    theta = np.linspace(0.0, np.pi, points)
    z = np.exp(1j * theta)
    lam, vec = np.linalg.eig(m)
    cv = c @ vec
    wb = np.linalg.solve(vec, b)
    t = (cv * wb / (z[:, None] - lam[None, :])).sum(axis=1) + d
    n_per = period_s / dt_s
    phi = n_per - math.floor(n_per)
    interp = np.abs((1.0 - phi) + phi * np.exp(-1j * theta))
    taps = q_filter_taps(q_hz, dt_s)
    if taps.size:
        j = np.arange(taps.size) - taps.size // 2
        q = np.abs(np.cos(np.outer(theta, j)) @ taps)
    else:
        q = np.ones_like(theta)
    growth = np.abs(t) * interp * q
    return PeriodGrowth(theta / (2.0 * np.pi * dt_s), growth, float(n_per), q_hz)


def literal_gain_bound(gains: GainSet, model: ModelParams, dt_s: float,
                       plant: ModelParams | None = None) -> float:
    """Largest κ_p·kq (the learning's gain on r within one sample) with a stable per-sample loop.

    κ_p is kp for ``learning_law: literal`` and kp·ΔT for ``continuous``;
    found by bisection on :func:`spectral_radius` with kq fixed.  Table 1
    taken literally has κ_p·kq = 6000 · 19 = 114 000.

    Returns
    -------
    float
        The bound (dimensionless, 1/s · s... as κ_p·kq), to 0.1 %.
    """
    lit = replace(gains, learning_law="literal", q_filter_hz=0.0, kq=gains.kq or 1.0)

    def stable(kpkq: float) -> bool:
        return spectral_radius(replace(lit, kp=kpkq / lit.kq), model, dt_s, plant) < 1.0

    lo, hi = 0.0, 1.0e3
    while stable(hi) and hi < 1e12:
        lo, hi = hi, hi * 2.0
    while hi - lo > 1e-3 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo
