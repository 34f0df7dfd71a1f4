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

from dataclasses import replace

import numpy as np

from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers.composite import make_controller
from piezoctl.jit import python_kernel
from piezoctl.models.plant import zoh_discretize


def _probe(gains: GainSet, model: ModelParams, dt_s: float, plant: ModelParams | None):
    """One-sample map of the real kernel around the plant, as a function of (state, drift).

    Returns a function ``step(v, d) -> v_next`` acting on v = [x, x', c...]
    (sensor V, V/s, then the controller's linear states, e.g. x_{k-1} and z
    for the paper's laws) with the reference at zero, the learning memory's
    delayed term held at zero and a constant plant input d (sensor V/s^2)
    added to ``b·u``; and the state size n.  The map is linear in (v, d), so
    probing it with unit vectors gives the closed loop.
    """
    plant = plant or model
    zoh = zoh_discretize(plant.a1, plant.a2, dt_s)
    # The memory is held at zero, so its Q-filter has no effect here; drop it, or its reach
    # could exceed the probe's arbitrary 1-s period and be refused.
    if gains.q_filter_hz:
        gains = replace(gains, q_filter_hz=0.0)
    ctrl = make_controller(gains, model, dt_s, period_s=1.0, u_limits_v=(-np.inf, np.inf))
    idx = list(ctrl.probe_indices)
    n = 2 + len(idx)
    # The kernel's own arithmetic, interpreted: a dozen probes need no numba start (~0.5 s).
    kernel = python_kernel(ctrl.kernel)

    def step(v: np.ndarray, d: float) -> np.ndarray:
        ctrl.reset()
        ctrl.set_steady()
        ctrl.state[idx] = v[2:]
        u = kernel(ctrl.params, ctrl.state, ctrl.memory * 0.0, ctrl.table,
                        v[0], 0.0, 0.0, 0.0, 0.0, ctrl.parts)
        xv = zoh.phi @ v[:2] + zoh.gamma * (plant.b * u + d)
        return np.concatenate([xv, ctrl.state[idx]])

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
        m[:, j] = step(v, 0.0)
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
    g = step(np.zeros(n), float(drift))
    return float(np.linalg.solve(np.eye(n) - m, g)[0])
