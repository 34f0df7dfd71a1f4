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
"""

from __future__ import annotations

import numpy as np

from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers.composite import CompositeController
from piezoctl.controllers.law import S_K, S_XPREV, S_Z, composite_step
from piezoctl.models.plant import zoh_discretize


def per_sample_matrix(gains: GainSet, model: ModelParams, dt_s: float,
                      plant: ModelParams | None = None) -> np.ndarray:
    """Closed-loop transition matrix over one sample, shape (4, 4).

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
    ndarray, shape (4, 4), or (3, 3) for EMK
        Acting on [x, x', x_{k-1}, z] with the reference at zero (EMK has no
        observer state z: it stays 0).
    """
    plant = plant or model
    zoh = zoh_discretize(plant.a1, plant.a2, dt_s)
    ctrl = CompositeController(gains, model, dt_s, period_s=1.0)
    big_k = float(np.floor(ctrl.period_samples) + 10)  # past the first period: full learning gain
    n = 3 if gains.controller == "emk" else 4
    m = np.zeros((n, n))
    for j in range(n):
        v = np.zeros(4)
        v[j] = 1.0
        ctrl.reset()
        ctrl.state[S_XPREV], ctrl.state[S_Z], ctrl.state[S_K] = v[2], v[3], big_k
        x = v[0]
        u = composite_step(ctrl.params, ctrl.state, ctrl.memory * 0.0, ctrl.table,
                           x, 0.0, 0.0, 0.0, 0.0, ctrl.parts)
        xv = zoh.phi @ v[:2] + zoh.gamma * plant.b * u
        m[:, j] = [xv[0], xv[1], ctrl.state[S_XPREV], ctrl.state[S_Z]][:n]
    return m


def spectral_radius(gains: GainSet, model: ModelParams, dt_s: float,
                    plant: ModelParams | None = None) -> float:
    """Largest |eigenvalue| of :func:`per_sample_matrix`; below 1 means stable."""
    return float(np.max(np.abs(np.linalg.eigvals(per_sample_matrix(gains, model, dt_s, plant)))))
