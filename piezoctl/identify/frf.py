"""Frequency-response estimate H1 with its coherence, from an input/output record.

H1 is the ratio of averaged cross- and auto-spectra (Welch: Hann window,
50 % overlap, each segment's mean removed),

    H1(f) = S_uy(f) / S_uu(f),     γ²(f) = |S_uy|² / (S_uu S_yy),

which is unbiased by output noise; γ² says which part of the output power is
explained linearly by the input (1: all of it).  The record's mean and, with
``detrend='linear'`` per segment, a slow drift do not enter H1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from piezoctl.identify.model import IdentifyError

#: Fewest Welch averages for which a coherence means anything.
MIN_AVERAGES = 4


@dataclass(frozen=True)
class Recording:
    """One input/output record, evenly sampled.

    Attributes
    ----------
    u : ndarray, shape (K,)
        Amplifier input as applied, V.
    y : ndarray, shape (K,)
        Sensor reading, sensor V (1 V = 10 µm on the P-517.3CD).
    dt_s : float
        Sampling period, s.
    source : str
        Where it came from (a file, or a device's identity).
    """

    u: np.ndarray
    y: np.ndarray
    dt_s: float
    source: str = ""

    @property
    def t(self) -> np.ndarray:
        """Sample times from 0, s."""
        return np.arange(self.u.size) * self.dt_s

    @property
    def duration_s(self) -> float:
        """Record length, s."""
        return self.u.size * self.dt_s


@dataclass(frozen=True)
class FrequencyResponse:
    """A measured frequency response restricted to the analysis band.

    Attributes
    ----------
    freq_hz : ndarray, shape (F,)
        Frequencies, Hz.
    h : ndarray, shape (F,), complex
        H1, sensor V per V.
    coherence : ndarray, shape (F,)
        γ², dimensionless, in [0, 1].
    averages : int
        Number of Welch segments averaged.
    segment : int
        Samples per segment.
    band_hz : tuple of float
        The analysis band (lo, hi), Hz.
    dt_s : float
        Sampling period of the record, s.
    """

    freq_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    averages: int
    segment: int
    band_hz: tuple[float, float]
    dt_s: float

    @property
    def worst_coherence(self) -> float:
        """Smallest γ² in the band."""
        return float(np.min(self.coherence))


def check_recording(rec: Recording) -> None:
    """Refuse records that cannot give an estimate, naming what is wrong and what is needed."""
    u, y = np.asarray(rec.u), np.asarray(rec.y)
    where = f"{rec.source}: " if rec.source else ""
    if u.ndim != 1 or y.ndim != 1 or u.shape != y.shape:
        raise IdentifyError(f"{where}u has shape {u.shape} and y {y.shape}; needed: two 1-D series of equal length")
    if not (np.isfinite(rec.dt_s) and rec.dt_s > 0):
        raise IdentifyError(f"{where}sampling period {rec.dt_s} s; needed: evenly spaced samples, dt > 0")
    for name, arr in (("u", u), ("y", y)):
        bad = ~np.isfinite(arr)
        if bad.any():
            k = int(np.argmax(bad))
            raise IdentifyError(f"{where}{name} has {int(bad.sum())} non-finite samples (first at t = "
                                f"{k * rec.dt_s:.6g} s, value {arr[k]}); needed: finite u and y "
                                "(cut the record or interpolate the gaps)")
    if np.ptp(u) == 0:
        raise IdentifyError(f"{where}u is constant; needed: an excitation such as a swept sine")


def segment_length(band_lo_hz: float, dt_s: float, segment_s: float = 0.0) -> int:
    """Welch segment length, samples.

    ``segment_s > 0`` is used as given; 0 picks the power of two covering
    three periods of the band's lowest frequency (resolution ≤ f_lo/3).
    """
    if segment_s > 0:
        return max(16, int(round(segment_s / dt_s)))
    need = 3.0 / (band_lo_hz * dt_s)
    return int(2 ** np.ceil(np.log2(max(need, 16))))


def estimate_frf(rec: Recording, band_hz: tuple[float, float], segment_s: float = 0.0,
                 detrend: str = "linear") -> FrequencyResponse:
    """H1 and γ² of a record in a frequency band.

    Parameters
    ----------
    rec : Recording
    band_hz : (float, float)
        Band to keep, Hz; its upper end must lie below Nyquist.
    segment_s : float
        Welch segment length, s; 0: automatic (:func:`segment_length`).
    detrend : {'linear', 'constant'}
        Per-segment trend removal.

    Returns
    -------
    FrequencyResponse

    Raises
    ------
    IdentifyError
        Non-finite or constant data, a band outside (0, Nyquist), or a
        record too short for ``MIN_AVERAGES`` segments.
    """
    check_recording(rec)
    lo, hi = float(band_hz[0]), float(band_hz[1])
    nyq = 0.5 / rec.dt_s
    if not (0 < lo < hi):
        raise IdentifyError(f"band {lo:g}..{hi:g} Hz; needed: 0 < lo < hi")
    if hi >= nyq:
        raise IdentifyError(f"band upper end {hi:g} Hz at or above Nyquist {nyq:g} Hz "
                            f"(dt = {rec.dt_s:g} s); needed: band below {nyq:g} Hz")
    nper = segment_length(lo, rec.dt_s, segment_s)
    k = rec.u.size
    averages = 2 * (k // nper) - 1 if k >= nper else 0
    if averages < MIN_AVERAGES:
        need_s = (MIN_AVERAGES + 1) / 2 * nper * rec.dt_s
        raise IdentifyError(
            f"{rec.source + ': ' if rec.source else ''}record of {rec.duration_s:.3g} s "
            f"({k} samples) gives {max(averages, 0)} spectral averages at {nper * rec.dt_s:.3g}-s "
            f"segments (resolution {1 / (nper * rec.dt_s):.3g} Hz for a band from {lo:g} Hz); needed: "
            f">= {MIN_AVERAGES} averages, i.e. a record of >= {need_s:.3g} s, or a higher band "
            "lower end / a shorter segment_s")
    fs = 1.0 / rec.dt_s
    u = np.asarray(rec.u, dtype=float)
    y = np.asarray(rec.y, dtype=float)
    kw = dict(fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend=detrend)
    f, suu = signal.welch(u, **kw)
    _, syy = signal.welch(y, **kw)
    _, suy = signal.csd(u, y, **kw)  # conj(U)·Y: H1 = S_uy / S_uu
    keep = (f >= lo) & (f <= hi)
    if keep.sum() < 8:
        raise IdentifyError(f"band {lo:g}..{hi:g} Hz holds {int(keep.sum())} frequency points at "
                            f"resolution {f[1]:.3g} Hz; needed: >= 8 (widen the band or lengthen segment_s)")
    with np.errstate(divide="ignore", invalid="ignore"):
        h = suy[keep] / suu[keep]
        coh = np.abs(suy[keep]) ** 2 / (suu[keep] * syy[keep])
    coh = np.nan_to_num(coh, nan=0.0, posinf=0.0)
    h = np.where(np.isfinite(h), h, 0.0)
    return FrequencyResponse(freq_hz=f[keep], h=h, coherence=np.clip(coh, 0.0, 1.0),
                             averages=averages, segment=nper, band_hz=(lo, hi), dt_s=rec.dt_s)
