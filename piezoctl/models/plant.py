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
    from scipy.linalg import expm  # here, not at import: a simulation needs only the closed form

    n = a.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n] = a * tau
    big[:n, n] = b * tau
    e = expm(big)
    return e[:n, :n].copy(), e[:n, n].copy()


def zoh_discretize(a1: float, a2: float, dt_s: float) -> SampledPlant:
    """Exact ZOH discretisation of the model (the matrix exponential in closed form).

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
    t = float(dt_s)
    if a2 * t * t < 1e-3:
        # Γ's closed form below cancels (1 - Φ11 - a1 Φ01 ≈ a2 t²/2): the general method.
        phi, gamma = zoh_block(state_matrix(a1, a2), np.array([0.0, 1.0]), t)
        return SampledPlant(phi=phi, gamma=gamma, dt_s=t)
    # exp(A t) of a 2x2 matrix in closed form (Cayley-Hamilton): with σ = tr(A)/2 = -a1/2 and
    # q = sqrt(σ² - det A) (imaginary when underdamped), exp(A t) = e^{σt} [cosh(qt) I + sinh(qt)/q (A - σI)],
    # and Γ = A⁻¹ (Φ - I) [0, 1]ᵀ.  Written out so that a simulation does not import scipy.linalg
    # (~0.2 s of start-up); agrees with scipy.linalg.expm to ~1e-12 (tests/test_stage.py).
    sigma = -0.5 * a1
    qt = np.sqrt(complex(sigma * sigma - a2)) * t
    if abs(qt) < 1e-4:  # near critical damping: the series, exact to rounding here
        c, s_over_q = 1.0 + qt * qt / 2.0, t * (1.0 + qt * qt / 6.0)
    else:
        c, s_over_q = np.cosh(qt), np.sinh(qt) / qt * t
    a = state_matrix(a1, a2)
    phi = (np.exp(sigma * t) * (c * np.eye(2) + s_over_q * (a - sigma * np.eye(2)))).real
    gamma = np.array([(1.0 - phi[1, 1] - a1 * phi[0, 1]) / a2, phi[0, 1]])
    return SampledPlant(phi=phi, gamma=gamma, dt_s=t)


def natural_frequency(model: ModelParams) -> tuple[float, float]:
    """Natural frequency ω_n (rad/s) and damping ratio ζ of the model."""
    wn = float(np.sqrt(model.a2))
    return wn, model.a1 / (2.0 * wn)
