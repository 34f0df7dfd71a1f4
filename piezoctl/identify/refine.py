"""Time-domain output-error refinement of a frequency-domain fit.

The frequency-domain fit (:mod:`piezoctl.identify.fit`) works on Welch
averages, and a windowed segment of a chirp response is not the response to
the windowed chirp: where the impulse response is long (a lightly damped
peak) the windows bias H1 near the peak, and the fitted damping then depends
on the segment length far beyond its standard error.  The recorded input
itself has no such bias, so the model is refined on it: with the
frequency-domain model as the start, ``scipy.optimize.least_squares``
minimises the output error of the exact ZOH equivalent (with its fractional
delay) over every recorded sample,

    ŷ_k = G_zoh[u − ū]_k + c0 + c1 (t_k − t̄),      min Σ (y_k − ŷ_k)²,

c0 + c1 t taking the operating point and a slow drift.  The model starts in
the equilibrium of its first input sample.  Standard errors are
``σ² (JᵀJ)⁻¹`` with σ² the residual variance; they are exact for white
output noise and, because the residual still holds what the model does not
explain (hysteresis, drift left over, coloured noise), they grow with it.

If the refinement fails to lower the output error, or ends unstable, the
frequency-domain fit is kept.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.optimize import least_squares

from piezoctl.identify.fit import FitResult
from piezoctl.identify.frf import Recording
from piezoctl.identify.model import TransferModel, denormalise, normalise


def _simulate(model: TransferModel, rec: Recording, u0: float) -> np.ndarray:
    return model.simulate(rec.u - u0, rec.dt_s, x0_input=float(rec.u[0]) - u0)


def output_error(model: TransferModel, rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """The model's output on the recorded input with the best c0 + c1 t, and the residual y − ŷ."""
    u0 = float(np.mean(rec.u))
    y_dev = _simulate(model, rec, u0)
    t = rec.t - rec.t.mean()
    basis = np.column_stack([np.ones_like(t), t])
    coef, *_ = np.linalg.lstsq(basis, rec.y - y_dev, rcond=None)
    y_hat = y_dev + basis @ coef
    return y_hat, rec.y - y_hat


def refine_time_domain(rec: Recording, start: FitResult, fit_delay: bool = False,
                       max_nfev: int = 60) -> tuple[FitResult, bool]:
    """Refine ``start``'s model by output-error least squares on the recorded samples.

    Parameters
    ----------
    rec : Recording
        The record the frequency response came from.
    start : FitResult
        The frequency-domain fit.
    fit_delay : bool
        Refine the delay too (else it stays as fitted or fixed).
    max_nfev : int
        Most residual evaluations (each simulates the whole record).

    Returns
    -------
    FitResult
        The refined model with time-domain standard errors (or ``start``).
    bool
        Whether the refinement was kept.
    """
    model = start.model
    n, m = model.order, model.zeros
    w0 = float(np.sqrt(model.den[-1])) if n >= 2 else float(abs(model.den[-1]))
    w0 = w0 if w0 > 0 else 1.0
    nn, dn = normalise(model.num, model.den, w0)
    dt = rec.dt_s
    u0 = float(np.mean(rec.u))
    t = rec.t - rec.t.mean()
    t_scale = float(np.max(np.abs(t))) or 1.0

    def unpack(x: np.ndarray) -> tuple[TransferModel, float, float]:
        dn_x = np.concatenate([[1.0], x[:n]])
        num, den = denormalise(x[n:n + m + 1], dn_x, w0)
        tau = float(x[n + m + 1]) * dt if fit_delay else model.delay_s
        return TransferModel(num, den, max(tau, 0.0)), float(x[-2]), float(x[-1])

    def residuals(x: np.ndarray) -> np.ndarray:
        mdl, c0, c1 = unpack(x)
        if not mdl.is_stable():
            return np.full(rec.y.size, 1e3)
        return rec.y - (_simulate(mdl, rec, u0) + c0 + c1 * t / t_scale)

    _, r0 = output_error(model, rec)
    c_start = np.linalg.lstsq(np.column_stack([np.ones_like(t), t / t_scale]),
                              rec.y - _simulate(model, rec, u0), rcond=None)[0]
    x0 = np.concatenate([dn[1:], nn] + ([[model.delay_s / dt]] if fit_delay else []) + [c_start])
    lo = np.full(x0.size, -np.inf)
    if fit_delay:
        lo[n + m + 1] = 0.0
    try:
        res = least_squares(residuals, x0, bounds=(lo, np.inf), method="trf", x_scale="jac",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    except (ValueError, np.linalg.LinAlgError):
        return start, False
    refined, _, _ = unpack(res.x)
    if not refined.is_stable() or not np.all(np.isfinite(res.fun)) or 2 * res.cost > float(r0 @ r0):
        return start, False
    dof = max(res.fun.size - x0.size, 1)
    sigma2 = 2.0 * res.cost / dof
    cov = sigma2 * np.linalg.pinv(res.jac.T @ res.jac)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    num_se, den_se = denormalise(se[n:n + m + 1], np.concatenate([[0.0], se[:n]]), w0)
    used = start.used
    freq = start.fit_hz
    return replace(start, model=refined, num_se=np.abs(num_se), den_se=np.abs(den_se),
                   delay_se_s=float(se[n + m + 1] * dt) if fit_delay else start.delay_se_s,
                   used=used, fit_hz=freq, nfev=start.nfev + int(res.nfev)), True
