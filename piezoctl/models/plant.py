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


def zoh_block(a: np.ndarray, b: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """``e^{Aτ}`` and ``∫_0^τ e^{Aσ} dσ · b`` from one augmented matrix exponential.

    The exact zero-order-hold step of ``s' = A s + b w`` over τ, for any order:
    the virtual stage's plant (:func:`zoh_discretize`) and the identified
    models of :mod:`piezoctl.identify.model` both step with it.

    Parameters
    ----------
    a : ndarray, shape (n, n)
        Continuous state matrix (units of 1/time, times τ's unit).
    b : ndarray, shape (n,)
        Input vector.
    tau : float
        Hold time, in the time unit of ``a``.

    Returns
    -------
    phi : ndarray, shape (n, n)
    gamma : ndarray, shape (n,)
    """
    n = a.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n] = a * tau
    big[:n, n] = b * tau
    e = expm(big)
    return e[:n, :n].copy(), e[:n, n].copy()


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
    phi, gamma = zoh_block(state_matrix(a1, a2), np.array([0.0, 1.0]), dt_s)
    return SampledPlant(phi=phi, gamma=gamma, dt_s=float(dt_s))


def natural_frequency(model: ModelParams) -> tuple[float, float]:
    """Natural frequency ω_n (rad/s) and damping ratio ζ of the model."""
    wn = float(np.sqrt(model.a2))
    return wn, model.a1 / (2.0 * wn)
