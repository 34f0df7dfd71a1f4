"""From a recording to an identified model: H1, the fit and the time-domain check.

:func:`identify_recording` runs :func:`~piezoctl.identify.frf.estimate_frf`
and :func:`~piezoctl.identify.fit.fit_model` with the settings of an
``identification:`` config section, refines the model on the recorded input
in the time domain (:func:`~piezoctl.identify.refine.refine_time_domain`,
which removes the Welch windows' bias at a lightly damped peak and gives the
standard errors), and adds MATLAB's time-domain fit percentage: the fitted
model, sampled exactly (ZOH, with its delay), is run on the recorded input
from the equilibrium of its first sample,

    ŷ = G_zoh[u − ū] + c0 + c1 (t − t̄),    fit = 100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖) %,

where ``c0 + c1 t`` (least squares) is the output at the operating point and
its slow drift: the small-signal model describes deviations from it, and the
operating point itself (a large-signal gain, hysteresis memory, a drift
offset) is not part of G.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from piezoctl.config.schema import IdentificationConfig
from piezoctl.identify.fit import FitResult, fit_model
from piezoctl.identify.frf import FrequencyResponse, Recording, estimate_frf
from piezoctl.identify.model import fit_percent
from piezoctl.identify.refine import output_error, refine_time_domain


@dataclass(frozen=True)
class Identification:
    """Everything ``identify`` found.

    Attributes
    ----------
    recording : Recording
    frf : FrequencyResponse
        Measured H1 and γ² over the band.
    fit : FitResult
        The model and its standard errors.
    y_hat : ndarray, shape (K,)
        Fitted model's output on the recorded input, sensor V.
    fit_percent : float
        Time-domain NRMSE fit, %.
    settings : IdentificationConfig
    refined : bool
        Whether the time-domain refinement was kept (its standard errors
        then are the time domain's).
    warnings : tuple of str
        One-line notes for the user (e.g. a band the input does not excite).
    """

    recording: Recording
    frf: FrequencyResponse
    fit: FitResult
    y_hat: np.ndarray
    fit_percent: float
    settings: IdentificationConfig
    refined: bool = False
    warnings: tuple[str, ...] = ()

    @property
    def is_eq4(self) -> bool:
        """Whether the model is eq 4's ``b/(s^2 + a1 s + a2)``."""
        return self.fit.model.order == 2 and self.fit.model.zeros == 0

    @property
    def a1(self) -> float:
        """a1, 1/s (order 2: the damping of eq 3; else the s^(n-1) coefficient)."""
        return float(self.fit.model.den[1])

    @property
    def a2(self) -> float:
        """a2, 1/s^2 (NaN for order 1)."""
        den = self.fit.model.den
        return float(den[2]) if den.size > 2 else float("nan")

    @property
    def b(self) -> float:
        """b of eq 4, sensor V/s^2 per V (NaN unless order 2 without zeros)."""
        return float(self.fit.model.num[0]) if self.is_eq4 else float("nan")

    @property
    def a1_se(self) -> float:
        """Standard error of a1, 1/s."""
        return float(self.fit.den_se[1])

    @property
    def a2_se(self) -> float:
        """Standard error of a2, 1/s^2."""
        se = self.fit.den_se
        return float(se[2]) if se.size > 2 else float("nan")

    @property
    def b_se(self) -> float:
        """Standard error of b, sensor V/s^2 per V."""
        return float(self.fit.num_se[0]) if self.is_eq4 else float("nan")

    @property
    def natural_frequency_rad_s(self) -> float:
        """ω_n of the lowest resonance (order 2: √a2), rad/s."""
        return self.fit.model.resonances()[0][0]

    @property
    def damping(self) -> float:
        """ζ of the lowest resonance (order 2: a1/(2√a2))."""
        return self.fit.model.resonances()[0][1]

    @property
    def static_gain(self) -> float:
        """G(0), sensor V per V (order 2: b/a2)."""
        return self.fit.model.static_gain

    @property
    def worst_coherence(self) -> float:
        """Smallest γ² in the band."""
        return self.frf.worst_coherence


def identify_recording(rec: Recording, settings: IdentificationConfig | None = None,
                       band_hz: tuple[float, float] | None = None) -> Identification:
    """Estimate H1, fit the model and check it in the time domain.

    Parameters
    ----------
    rec : Recording
    settings : IdentificationConfig, optional
        Order, zeros, delay, coherence limits, segment length; default the
        schema's defaults.
    band_hz : (float, float), optional
        Analysis band, Hz; default ``settings.band_hz``, cut to 0.45/ΔT.

    Returns
    -------
    Identification

    Raises
    ------
    IdentifyError
        Bad data, too short a record, too little coherence, an unstable fit.
    """
    s = settings or IdentificationConfig()
    lo, hi = band_hz or s.band_hz
    hi = min(hi, 0.45 / rec.dt_s)
    frf = estimate_frf(rec, (lo, hi), segment_s=s.segment_s)
    fit = fit_model(frf, order=s.order, zeros=s.zeros, delay_s=s.delay_s, fit_delay=s.fit_delay,
                    min_coherence=s.min_coherence, min_coverage=s.min_coverage)
    fit, refined = refine_time_domain(rec, fit, fit_delay=s.fit_delay)
    if refined:
        h = frf.h[fit.used]
        hz = fit.model.zoh_response(frf.freq_hz[fit.used], rec.dt_s)
        fit = replace(fit, frf_fit_percent=float(100.0 * (1.0 - np.linalg.norm(hz - h)
                                                               / np.linalg.norm(h - h.mean()))))
    y_hat, _ = output_error(fit.model, rec)
    warnings = tuple(w for w in (frf.band_warning(),) if w)
    return Identification(recording=rec, frf=frf, fit=fit, y_hat=y_hat,
                          fit_percent=fit_percent(rec.y, y_hat), settings=s, refined=refined,
                          warnings=warnings)
