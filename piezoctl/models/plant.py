"""Continuous second-order piezo model and its exact sampled form.

The model of eq (3) without hysteresis and drift,

    x'' + a1 x' + a2 x = w(t),      w = b u + h + d,

has state ``s = [x, x']`` (sensor V, sensor V/s).  Between samples the input
``w`` is held (zero-order hold), so stepping with the matrix exponential is
exact, not an Euler approximation:

    s_{k+1} = Φ s_k + Γ w_k,   Φ = exp(A ΔT),   Γ = ∫_0^ΔT exp(A τ) dτ · [0, 1]^T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from piezoctl.config.schema import ModelParams


@dataclass(frozen=True)
class SampledPlant:
    """Zero-order-hold discretisation of ``x'' + a1 x' + a2 x = w``.

    Attributes
    ----------
    phi : ndarray, shape (2, 2)
        State transition Φ over one sample.
    gamma : ndarray, shape (2,)
        Input vector Γ for a held ``w`` (sensor V/s^2).
    dt_s : float
        Sampling period, s.
    """

    phi: np.ndarray
    gamma: np.ndarray
    dt_s: float


def state_matrix(a1: float, a2: float) -> np.ndarray:
    """Continuous state matrix ``A`` of ``x'' + a1 x' + a2 x = w``, shape (2, 2)."""
    return np.array([[0.0, 1.0], [-a2, -a1]])


def zoh_discretize(a1: float, a2: float, dt_s: float) -> SampledPlant:
    """Exact ZOH discretisation via the augmented matrix exponential.

    Parameters
    ----------
    a1 : float
        Damping, 1/s.
    a2 : float
        Stiffness, 1/s^2.
    dt_s : float
        Sampling period, s.

    Returns
    -------
    SampledPlant
    """
    m = np.zeros((3, 3))
    m[:2, :2] = state_matrix(a1, a2)
    m[1, 2] = 1.0
    e = expm(m * dt_s)
    return SampledPlant(phi=e[:2, :2].copy(), gamma=e[:2, 2].copy(), dt_s=float(dt_s))


def transfer_function(model: ModelParams) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of ``G(s) = b / (s^2 + a1 s + a2)`` (eq 4)."""
    return np.array([model.b]), np.array([1.0, model.a1, model.a2])


def natural_frequency(model: ModelParams) -> tuple[float, float]:
    """Natural frequency ω_n (rad/s) and damping ratio ζ of the model."""
    wn = float(np.sqrt(model.a2))
    return wn, model.a1 / (2.0 * wn)
