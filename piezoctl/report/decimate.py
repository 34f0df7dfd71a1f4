"""Long traces made drawable: a min/max envelope per pixel column, and envelopes per period.

A 5-s run holds 50 000 samples a trace; a figure column is ~1 000 pixels
wide.  Drawing every sample costs most of a report's time and shows nothing
more: :func:`minmax_envelope` keeps, for each of ``columns`` equal slices of
the trace, its smallest and its largest sample, in the order they occur, so
the drawn line passes through every peak and every trough exactly (the
picture is the same as the full trace's at that width).

:func:`period_envelope` summarises a trace period by period (its min, max
and mean |y| over each full period of the reference): the envelope a
full-run panel shows, so that learning over the periods reads as a narrowing
band instead of a solid block of oscillations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Slices per trace: above the widest axes' width in pixels at the report's dpi (see ``style.DPI``).
DISPLAY_COLUMNS = 1200


def minmax_envelope(t: np.ndarray, y: np.ndarray, columns: int = DISPLAY_COLUMNS) -> tuple[np.ndarray, np.ndarray]:
    """The samples a line needs to look like the whole trace at ``columns`` pixels.

    Parameters
    ----------
    t, y : ndarray, shape (K,)
        Times (any unit, increasing) and values.
    columns : int
        Number of equal slices; each contributes its min and its max sample.

    Returns
    -------
    t_out, y_out : ndarray, shape (M,)
        A subset of the samples, in time order, M <= 2 * columns + 2; the
        input itself when it is not longer than that.  Contains the first
        and last samples and, in every slice, the slice's extremes, so
        ``y_out.min() == y.min()`` and ``y_out.max() == y.max()``.
    """
    t, y = np.asarray(t), np.asarray(y)
    n = y.size
    if n <= 2 * columns + 2:
        return t, y
    k = -(-n // columns)  # samples per slice
    rows = -(-n // k)
    pad = rows * k - n
    yp = np.concatenate([y, np.full(pad, y[-1])]) if pad else y
    block = yp.reshape(rows, k)
    base = np.arange(rows) * k
    i_min, i_max = base + block.argmin(axis=1), base + block.argmax(axis=1)
    first, second = np.minimum(i_min, i_max), np.maximum(i_min, i_max)
    idx = np.concatenate([[0], np.column_stack([first, second]).ravel(), [n - 1]])
    idx = np.minimum(idx, n - 1)
    idx = idx[np.concatenate([[True], np.diff(idx) != 0])]
    return t[idx], y[idx]


@dataclass(frozen=True)
class PeriodEnvelope:
    """A trace summarised over each full period.

    Attributes
    ----------
    t_start, t_end : ndarray, shape (P,)
        Start and end of each period, in the unit of the input times.
    lo, hi : ndarray, shape (P,)
        Smallest and largest value over the period.
    mean_abs : ndarray, shape (P,)
        Mean of |y| over the period.
    """

    t_start: np.ndarray
    t_end: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mean_abs: np.ndarray

    def steps(self, which: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t, v)`` of ``lo``, ``hi`` or ``mean_abs`` as a step line across each period."""
        v = getattr(self, which)
        return np.column_stack([self.t_start, self.t_end]).ravel(), np.repeat(v, 2)


def period_envelope(t: np.ndarray, y: np.ndarray, period: float) -> PeriodEnvelope:
    """Min, max and mean |y| of ``y`` over each full period of length ``period`` from ``t[0]``.

    Parameters
    ----------
    t, y : ndarray, shape (K,)
        Uniformly sampled times and values.
    period : float
        Period, in the unit of ``t`` (> 0).

    Returns
    -------
    PeriodEnvelope
        One entry per complete period; an incomplete last period is left
        out (a run shorter than one period gives one entry over all of it).
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    dt = (t[-1] - t[0]) / max(1, t.size - 1)
    per_samples = max(1, int(round(period / dt))) if dt > 0 else y.size
    p = y.size // per_samples
    if p == 0:
        return PeriodEnvelope(t[:1], t[-1:], y.min(keepdims=True), y.max(keepdims=True),
                              np.abs(y).mean(keepdims=True))
    block = y[:p * per_samples].reshape(p, per_samples)
    starts = t[0] + np.arange(p) * per_samples * dt
    return PeriodEnvelope(starts, starts + per_samples * dt, block.min(axis=1), block.max(axis=1),
                          np.abs(block).mean(axis=1))
