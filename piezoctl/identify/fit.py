"""Fit a continuous-time transfer function to a measured frequency response.

Three stages, as in MATLAB's ``tfest`` but against the exact sampled model:

1. **Levy** (1959): with a monic denominator D and numerator N, the equation
   error ``N(jω) − H(jω) D(jω)`` is linear in the coefficients; a weighted
   linear least-squares problem gives a start.  H is first rotated by
   ``exp(jω(ΔT/2 + τ))`` to undo the ZOH's half-sample lag and the delay.
2. **Sanathanan-Koerner** (1963) iterations: the same problem divided by
   ``|D_prev(jω)|``, which turns the equation error into the output error
   ``N/D − H`` at convergence, removing Levy's high-frequency bias.
3. **Nonlinear least squares** (``scipy.optimize.least_squares``, trust
   region) on the complex output error of the *exact ZOH equivalent* with
   fractional delay (:mod:`piezoctl.identify.model`),
   ``r_i = √w_i (Ĝ_zoh(f_i) − H_i) / |H_i|``, real and imaginary parts
   stacked.  The relative error keeps 1 Hz and 2 kHz equally important;
   ``w = γ²/(1 − γ²)`` is the inverse relative variance of H1 (Bendat &
   Piersol, eq 9.90), so the weights follow the coherence and the standard
   errors ``σ² (JᵀJ)⁻¹`` with ``σ² = ‖r‖²/(2F − p)`` are meaningful.

Coefficients are fitted in normalised frequency ``s' = s/ω0``
(:func:`~piezoctl.identify.model.normalise`) and transformed back with their
standard errors.  Standard errors assume independent frequency bins; Hann
windows with 50 % overlap correlate neighbours a little, so read them as
lower bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from piezoctl.identify.frf import FrequencyResponse
from piezoctl.identify.model import IdentifyError, TransferModel, denormalise

#: Coherence weights are capped here, γ² ≤ 1 − 1e-6, so noise-free data do not divide by zero.
MAX_COHERENCE = 1.0 - 1e-6


@dataclass(frozen=True)
class FitResult:
    """A fitted model with its uncertainty.

    Attributes
    ----------
    model : TransferModel
    num_se, den_se : ndarray
        Standard errors of ``model.num`` and ``model.den`` (``den_se[0] = 0``:
        the leading 1 is fixed), same units.
    delay_se_s : float
        Standard error of the delay, s (0 when the delay was fixed).
    fit_hz : ndarray
        Frequencies used in the fit, Hz.
    used : ndarray of bool, shape (F,)
        Which points of the frequency response were used.
    frf_fit_percent : float
        ``100 (1 − ‖Ĝ − H‖/‖H − mean H‖)`` over the used points, %.
    coverage : float
        Fraction of the band (log scale) with γ² ≥ ``min_coherence``.
    sk_iterations : int
        Sanathanan-Koerner iterations run.
    nfev : int
        Model evaluations of the nonlinear stage.
    """

    model: TransferModel
    num_se: np.ndarray
    den_se: np.ndarray
    delay_se_s: float
    fit_hz: np.ndarray
    used: np.ndarray
    frf_fit_percent: float
    coverage: float
    sk_iterations: int
    nfev: int


def gate_coherence(frf: FrequencyResponse, min_coherence: float) -> float:
    """The coherence a bin needs to be fitted: ``min_coherence`` or the noise limit of the averages."""
    return max(float(min_coherence), float(frf.coherence_limit))


def _gate_why(frf: FrequencyResponse, min_coherence: float) -> str:
    if frf.coherence_limit > min_coherence:
        return (f"the level noise passes with probability 1e-3 at {frf.averages_effective:.1f} effective "
                f"averages, above min_coherence {min_coherence:g}")
    return "min_coherence"


def coherence_weights(coherence: np.ndarray) -> np.ndarray:
    """``γ²/(1 − γ²)``, the inverse relative variance of H1 (per average), capped."""
    g = np.clip(coherence, 0.0, MAX_COHERENCE)
    return g / (1.0 - g)


def _linear_fit(s: np.ndarray, h: np.ndarray, w: np.ndarray, n: int, m: int,
                d_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """One Levy (``d_prev`` None) or SK step in normalised frequency ``s = jω/ω0``."""
    scale = np.sqrt(w) / np.abs(h)
    if d_prev is not None:
        scale = scale / np.abs(d_prev)
    cols = [-h * s ** (n - k) for k in range(1, n + 1)] + [s ** (m - j) for j in range(m + 1)]
    a = np.stack(cols, axis=1) * scale[:, None]
    rhs = h * s**n * scale
    a_ri = np.concatenate([a.real, a.imag])
    rhs_ri = np.concatenate([rhs.real, rhs.imag])
    norms = np.linalg.norm(a_ri, axis=0)
    norms[norms == 0] = 1.0
    x, *_ = np.linalg.lstsq(a_ri / norms, rhs_ri, rcond=None)
    x = x / norms
    return x[n:], np.concatenate([[1.0], x[:n]])


def linear_start(frf: FrequencyResponse, used: np.ndarray, n: int, m: int, w0: float,
                 delay_s: float, iterations: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Levy then Sanathanan-Koerner, in normalised coefficients; returns (num, den, iterations)."""
    omega = 2 * np.pi * frf.freq_hz[used]
    s = 1j * omega / w0
    h = frf.h[used] * np.exp(1j * omega * (0.5 * frf.dt_s + delay_s))
    w = coherence_weights(frf.coherence[used])
    nn, dn = _linear_fit(s, h, w, n, m, None)
    done = 0
    for done in range(1, iterations + 1):  # noqa: B007  (reported after the loop)
        nn_new, dn_new = _linear_fit(s, h, w, n, m, np.polyval(dn, s))
        step = np.max(np.abs(dn_new - dn) / np.maximum(np.abs(dn_new), 1e-12))
        nn, dn = nn_new, dn_new
        if step < 1e-10:
            break
    # Reflect unstable poles (a start only): keeps the NLS in the stable region.
    poles = np.roots(dn)
    if np.any(poles.real >= 0):
        poles = np.where(poles.real >= 0, -np.abs(poles.real) - 1e-3 + 1j * poles.imag, poles)
        dn = np.real(np.poly(poles))
    return nn, dn, done


def fit_model(frf: FrequencyResponse, order: int = 2, zeros: int = 0, delay_s: float = 0.0,
              fit_delay: bool = False, min_coherence: float = 0.5, min_coverage: float = 0.5,
              sk_iterations: int = 20) -> FitResult:
    """Fit ``G(s) = N(s)/D(s) · exp(-sτ)`` (n poles, m zeros) to a measured H1.

    Parameters
    ----------
    frf : FrequencyResponse
    order : int
        Number of poles n ≥ 1 (2: eq 4).
    zeros : int
        Number of zeros m, 0 ≤ m < n.
    delay_s : float
        Input delay, s: fixed, or the start when ``fit_delay``.
    fit_delay : bool
        Estimate the delay as well (≥ 0).
    min_coherence : float
        Points with γ² below it are left out.
    min_coverage : float
        Fraction of the band, on a log-frequency scale, that must reach
        ``min_coherence``; below it the fit is refused.
    sk_iterations : int
        Most Sanathanan-Koerner iterations.

    Returns
    -------
    FitResult

    Raises
    ------
    IdentifyError
        Too few coherent points, too little of the band coherent, or a fit
        that ends unstable.
    """
    n, m = int(order), int(zeros)
    if not (n >= 1 and 0 <= m < n):
        raise IdentifyError(f"order {n} with {m} zeros; needed: order >= 1 and 0 <= zeros < order")
    p = n + m + 1 + int(fit_delay)
    gate = gate_coherence(frf, min_coherence)
    supported = frf.supported if frf.supported is not None else np.ones(frf.freq_hz.size, bool)
    used = (frf.coherence >= gate) & (np.abs(frf.h) > 0) & supported
    if used.sum() < max(5 * p, 10):
        raise IdentifyError(
            f"only {int(used.sum())} of {frf.freq_hz.size} points in {frf.band_hz[0]:g}..{frf.band_hz[1]:g} Hz "
            f"have coherence >= {gate:.3g} ({_gate_why(frf, min_coherence)}; worst {frf.worst_coherence:.3f}) "
            f"and input power; needed: >= {max(5 * p, 10)} for this model: raise the excitation amplitude, "
            "lengthen the record, or narrow the band")
    inv_f = 1.0 / frf.freq_hz  # each bin's share of the log-frequency axis
    coverage = float(inv_f[used].sum() / inv_f.sum())
    if coverage < min_coverage:
        raise IdentifyError(
            f"coherence >= {gate:.3g} over only {100 * coverage:.0f} % of {frf.band_hz[0]:g}.."
            f"{frf.band_hz[1]:g} Hz (log scale; worst {frf.worst_coherence:.3g}, median "
            f"{np.median(frf.coherence):.3g}); needed: >= {100 * min_coverage:.0f} %: raise the excitation "
            "amplitude_v, lengthen duration_s, narrow band_hz to where the stage responds, or check the "
            "wiring (is y the response to u?)")
    omega = 2 * np.pi * frf.freq_hz[used]
    h = frf.h[used]
    sw = np.sqrt(coherence_weights(frf.coherence[used])) / np.abs(h)
    # Frequency scale from the data: the geometric centre of the band used.
    w0 = float(np.sqrt(omega[0] * omega[-1]))
    if fit_delay and delay_s == 0.0:
        delay_s = _delay_guess(frf, used, n, m, w0, sk_iterations)
    nn, dn, iters = linear_start(frf, used, n, m, w0, delay_s, sk_iterations)
    dt = frf.dt_s

    def unpack(x):
        dn_x = np.concatenate([[1.0], x[:n]])
        nn_x = x[n:n + m + 1]
        tau = x[-1] * dt if fit_delay else delay_s
        num, den = denormalise(nn_x, dn_x, w0)
        return TransferModel(num, den, float(tau))

    def residuals(x):
        e = (unpack(x).zoh_response(frf.freq_hz[used], dt) - h) * sw
        return np.concatenate([e.real, e.imag])

    x0 = np.concatenate([dn[1:], nn] + ([[delay_s / dt]] if fit_delay else []))
    lo = np.full(x0.size, -np.inf)
    if fit_delay:
        lo[-1] = 0.0
        x0[-1] = max(x0[-1], 0.0)
    res = least_squares(residuals, x0, bounds=(lo, np.inf), method="trf", x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200 * x0.size)
    model = unpack(res.x)
    if not model.is_stable():
        raise IdentifyError(f"the fitted order-{n} model is unstable (poles {np.round(model.poles(), 1)}); "
                            "needed: a lower --order, fewer --zeros, or data with higher coherence")
    dof = max(res.fun.size - x0.size, 1)
    sigma2 = 2.0 * res.cost / dof
    jtj = res.jac.T @ res.jac
    try:
        cov = sigma2 * np.linalg.pinv(jtj)
    except np.linalg.LinAlgError:  # pragma: no cover
        cov = np.full((x0.size, x0.size), np.nan)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    num_se, den_se = denormalise(se[n:n + m + 1], np.concatenate([[0.0], se[:n]]), w0)
    hz = model.zoh_response(frf.freq_hz[used], dt)
    frf_fit = 100.0 * (1.0 - np.linalg.norm(hz - h) / np.linalg.norm(h - h.mean()))
    return FitResult(model=model, num_se=np.abs(num_se), den_se=np.abs(den_se),
                     delay_se_s=float(se[-1] * dt) if fit_delay else 0.0,
                     fit_hz=frf.freq_hz[used], used=used, frf_fit_percent=float(frf_fit),
                     coverage=coverage, sk_iterations=iters, nfev=int(res.nfev))


def _delay_guess(frf: FrequencyResponse, used: np.ndarray, n: int, m: int, w0: float,
                 iterations: int) -> float:
    """Delay start: slope of the phase left after a delay-free linear fit, s (≥ 0)."""
    nn, dn, _ = linear_start(frf, used, n, m, w0, 0.0, iterations)
    omega = 2 * np.pi * frf.freq_hz[used]
    g = np.polyval(nn, 1j * omega / w0) / np.polyval(dn, 1j * omega / w0)
    phase = np.unwrap(np.angle(frf.h[used] / g)) + omega * 0.5 * frf.dt_s
    w = coherence_weights(frf.coherence[used])
    slope = np.sum(w * omega * phase) / np.sum(w * omega * omega)
    return float(max(-slope, 0.0))
