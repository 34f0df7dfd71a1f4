"""Frequency-response estimate H1 with its coherence, from an input/output record.

H1 is the ratio of averaged cross- and auto-spectra (Welch: Hann window,
each segment's trend removed),

    H1(f) = S_uy(f) / S_uu(f),     γ²(f) = |S_uy|² / (S_uu S_yy),

which is unbiased by output noise; γ² says which part of the output power is
explained linearly by the input (1: all of it).  The record's mean and, with
``detrend='linear'`` per segment, a slow drift do not enter H1.

**The whole record.**  The segments are spread evenly from the first sample
to the last, overlapping by at least half a segment, so that no sample is
left out: a chirp puts the top of its band at the very end of the record,
which a Welch estimate with a fixed 50 % step drops.  ``averages`` is the
number of segments, ``averages_effective`` the number of independent
averages they are worth (overlapping Hann segments are correlated).

**Coherence and the number of averages.**  With n independent averages the
estimated γ² of a bin where the output is pure noise exceeds x with
probability (1 − x)^(n−1) (Carter, Knapp & Nuttall 1973): with 6 averages,
0.5 is passed by 3 % of noise bins.  :func:`coherence_limit` gives the level
that noise passes with probability :data:`NOISE_FALSE_PASS`; the fit gates
on the larger of it and ``min_coherence``.

**Supported band.**  Bins where the input carries (almost) no power cannot
be measured, whatever their coherence: they are marked unsupported
(``S_uu`` more than :data:`SUPPORT_DB` below its median over the band) and
left out; a band reaching beyond what the input excites is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from piezoctl.identify.model import IdentifyError

#: Fewest Welch averages for which a coherence means anything.
MIN_AVERAGES = 4
#: Probability with which a bin of pure noise may pass the coherence gate.
NOISE_FALSE_PASS = 1e-3
#: Input power this far (dB) below its median over the band marks a bin as not excited.
SUPPORT_DB = 40.0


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
    averages_effective : float
        Independent averages the overlapping segments are worth.
    supported : ndarray of bool, shape (F,)
        Bins the input excites (see the module docstring); None: all.
    coherence_limit : float
        The coherence pure noise passes with probability
        :data:`NOISE_FALSE_PASS` at ``averages_effective``.
    """

    freq_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    averages: int
    segment: int
    band_hz: tuple[float, float]
    dt_s: float
    averages_effective: float = float("nan")
    supported: np.ndarray | None = None
    coherence_limit: float = 0.0

    @property
    def supported_hz(self) -> tuple[float, float]:
        """Lowest and highest excited frequency in the band, Hz (NaN if none)."""
        sup = self.supported if self.supported is not None else np.ones(self.freq_hz.size, bool)
        if not sup.any():
            return float("nan"), float("nan")
        f = self.freq_hz[sup]
        return float(f[0]), float(f[-1])

    def band_warning(self) -> str:
        """A one-line note when the input does not excite the whole band, else ''."""
        lo, hi = self.supported_hz
        step = self.freq_hz[1] - self.freq_hz[0] if self.freq_hz.size > 1 else 0.0
        if not np.isfinite(lo):
            return ""
        lo_ok = lo <= max(1.25 * self.band_hz[0], self.band_hz[0] + 3 * step)
        hi_ok = hi >= min(0.9 * self.band_hz[1], self.band_hz[1] - 3 * step)
        if lo_ok and hi_ok:
            return ""
        return (f"the input excites only {lo:.4g}..{hi:.4g} Hz of the band {self.band_hz[0]:g}.."
                f"{self.band_hz[1]:g} Hz (input power within {SUPPORT_DB:g} dB of its median); the rest "
                "is left out of the fit: narrow band_hz (--band) to the excited range")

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
    averages = segment_starts(k, nper).size if k >= nper else 0
    if averages < MIN_AVERAGES:
        need_s = (MIN_AVERAGES + 1) / 2 * nper * rec.dt_s
        raise IdentifyError(
            f"{rec.source + ': ' if rec.source else ''}record of {rec.duration_s:.3g} s "
            f"({k} samples) gives {max(averages, 0)} spectral averages at {nper * rec.dt_s:.3g}-s "
            f"segments (resolution {1 / (nper * rec.dt_s):.3g} Hz for a band from {lo:g} Hz); needed: "
            f">= {MIN_AVERAGES} averages, i.e. a record of >= {need_s:.3g} s, or a higher band "
            "lower end / a shorter segment_s")
    u = np.asarray(rec.u, dtype=float)
    y = np.asarray(rec.y, dtype=float)
    f, suu, syy, suy, averages, n_eff = welch_whole(u, y, nper, rec.dt_s, detrend)
    keep = (f >= lo) & (f <= hi)
    if keep.sum() < 8:
        raise IdentifyError(f"band {lo:g}..{hi:g} Hz holds {int(keep.sum())} frequency points at "
                            f"resolution {f[1]:.3g} Hz; needed: >= 8 (widen the band or lengthen segment_s)")
    with np.errstate(divide="ignore", invalid="ignore"):
        h = suy[keep] / suu[keep]
        coh = np.abs(suy[keep]) ** 2 / (suu[keep] * syy[keep])
    coh = np.nan_to_num(coh, nan=0.0, posinf=0.0)
    h = np.where(np.isfinite(h), h, 0.0)
    p_in = suu[keep]
    supported = p_in > np.median(p_in) * 10.0 ** (-SUPPORT_DB / 10.0)
    return FrequencyResponse(freq_hz=f[keep], h=h, coherence=np.clip(coh, 0.0, 1.0),
                             averages=averages, segment=nper, band_hz=(lo, hi), dt_s=rec.dt_s,
                             averages_effective=n_eff, supported=supported,
                             coherence_limit=coherence_limit(n_eff))


def segment_starts(k: int, nper: int) -> np.ndarray:
    """First samples of Welch segments covering all ``k`` samples, step at most ``nper // 2``.

    The first segment starts at 0 and the last ends at the record's last sample.
    """
    if k <= nper:
        return np.zeros(1, dtype=int)
    count = int(np.ceil((k - nper) / (nper // 2))) + 1
    return np.round(np.linspace(0, k - nper, count)).astype(int)


def effective_averages(starts: np.ndarray, window: np.ndarray) -> float:
    """Independent averages that overlapping windowed segments are worth (Welch 1967, eq 11).

    ``n / (1 + 2 Σ_j (1 − j/n) ρ_j²)`` generalised to uneven steps: ρ between
    two segments is their windows' normalised overlap.
    """
    n = starts.size
    w2 = float(np.sum(window**2))
    total = float(n)
    for i in range(n):
        for j in range(i + 1, n):
            shift = int(starts[j] - starts[i])
            if shift >= window.size:
                break
            rho = float(np.sum(window[shift:] * window[:window.size - shift])) / w2
            total += 2.0 * rho**2
    return n * n / total


def coherence_limit(averages_effective: float, false_pass: float = NOISE_FALSE_PASS) -> float:
    """γ² that a bin of pure noise exceeds with probability ``false_pass``, at n averages.

    P(γ̂² > x) = (1 − x)^(n−1) for uncorrelated u and y, so x = 1 − p^(1/(n−1)).
    """
    n = float(averages_effective)
    if not n > 1.0:
        return 1.0
    return float(1.0 - false_pass ** (1.0 / (n - 1.0)))


def welch_whole(u: np.ndarray, y: np.ndarray, nper: int, dt_s: float, detrend: str = "linear"):
    """Welch auto- and cross-spectra over segments that cover the whole record.

    Returns
    -------
    f : ndarray, shape (nper//2 + 1,)
        Frequencies, Hz.
    suu, syy : ndarray
        One-sided auto-spectra (V²/Hz, sensor V²/Hz).
    suy : ndarray, complex
        One-sided cross-spectrum conj(U)·Y.
    averages : int
        Segments averaged.
    averages_effective : float
        What they are worth as independent averages.
    """
    starts = segment_starts(u.size, nper)
    window = signal.get_window("hann", nper)
    scale = 2.0 * dt_s / np.sum(window**2)
    idx = starts[:, None] + np.arange(nper)[None, :]
    su = signal.detrend(u[idx], axis=1, type=detrend) * window
    sy = signal.detrend(y[idx], axis=1, type=detrend) * window
    fu, fy = np.fft.rfft(su, axis=1), np.fft.rfft(sy, axis=1)
    suu = np.mean(np.abs(fu) ** 2, axis=0) * scale
    syy = np.mean(np.abs(fy) ** 2, axis=0) * scale
    suy = np.mean(np.conj(fu) * fy, axis=0) * scale
    f = np.fft.rfftfreq(nper, dt_s)
    return f, suu, syy, suy, int(starts.size), effective_averages(starts, window)
