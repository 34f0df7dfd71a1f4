"""Rate-independent input hysteresis: a Prandtl-Ishlinskii sum of play operators.

The virtual stage passes its amplifier input ``u`` through

    Γ[u](t) = w0 · u(t) + Σ_i w_i · F_{r_i}[u](t),

where the play (backlash) operator of threshold ``r`` is

    F_r[u]_k = max(u_k - r, min(u_k + r, F_r[u]_{k-1})).

A play operator remembers its last turning point exactly, so sensor noise
cannot dither its memory away (a Bouc-Wen model with n = 1 forgets it).

:func:`design_play_hysteresis` sizes the weights so that a periodic input of
half-span ``A`` gives a loop of a chosen width relative to its output range,
with large-signal gain |Aout/Ain| = 1 — the stage's linear part then gives the
overall large-signal gain b/a2 that eq (7) relies on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezoctl.errors import ConfigError
from piezoctl.jit import njit


@dataclass(frozen=True)
class PlayHysteresis:
    """Weights and thresholds of a Prandtl-Ishlinskii operator.

    Attributes
    ----------
    w0 : float
        Weight of the linear (zero-threshold) term, dimensionless.
    weights : ndarray, shape (n,)
        Play-operator weights, dimensionless.
    thresholds_v : ndarray, shape (n,)
        Play thresholds r_i, amplifier-input V.
    """

    w0: float
    weights: np.ndarray
    thresholds_v: np.ndarray

    @property
    def n(self) -> int:
        """Number of play operators."""
        return int(self.weights.size)

    def apply(self, u_v: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Pass a whole input sequence through the operator.

        Parameters
        ----------
        u_v : array_like, shape (K,)
            Input, V.
        state : ndarray, shape (n,), optional
            Initial play outputs (V); zeros (demagnetised at u = 0) by default.
            Updated in place.

        Returns
        -------
        ndarray, shape (K,)
            Γ[u], V.
        """
        u = np.ascontiguousarray(u_v, dtype=float)
        y = np.zeros(self.n) if state is None else state
        out = np.empty_like(u)
        _apply_sequence(self.w0, self.weights, self.thresholds_v, y, u, out)
        return out


@njit(cache=True, inline="always")
def play_step(w0, weights, thresholds, state, u):
    """One sample of Γ[u]; updates the play outputs ``state`` in place."""
    g = w0 * u
    for i in range(weights.size):
        # F_r = max(u - r, min(u + r, y)) as two selects (vmaxsd/vminsd, no branch to mispredict when
        # sensor noise dithers u at a turning point); for r >= 0 the same value as "if u - r > y: y = u - r
        # elif u + r < y: y = u + r", NaN included (a comparison with NaN is false: y is kept).
        r = thresholds[i]
        y = state[i]
        lo = u - r
        y = lo if lo > y else y
        hi = u + r
        y = hi if hi < y else y
        state[i] = y
        g += weights[i] * y
    return g


@njit(cache=True)
def _apply_sequence(w0, weights, thresholds, state, u, out):
    for k in range(u.size):
        out[k] = play_step(w0, weights, thresholds, state, u[k])


def loop_width_fraction(w0: float, weights: np.ndarray, thresholds: np.ndarray, half_span: float) -> float:
    """Analytic loop width / output range of Γ for a periodic input of half-span A.

    Each play operator's steady loop is a parallelogram, widest at the centre of
    the input span: 2·min(r, A - r) for r < A.  Its output spans 2·(A - r).
    """
    a = float(half_span)
    active = thresholds < a
    width = np.sum(weights[active] * 2.0 * np.minimum(thresholds[active], a - thresholds[active]))
    span = 2.0 * w0 * a + np.sum(weights[active] * 2.0 * (a - thresholds[active]))
    return float(width / span)


def design_play_hysteresis(
    half_span_v: float,
    loop_width_frac: float,
    operators: int,
    max_threshold_frac: float,
) -> PlayHysteresis:
    """Design a PI operator with a given loop width and unit large-signal gain.

    Thresholds are spread evenly, ``r_i = i/n · max_threshold_frac · A``, all
    play weights are equal, and the linear weight makes up the rest.  For a
    periodic input of half-span ``A`` the output then spans exactly ``2A``
    (|Aout/Ain| = 1) and the widest vertical gap between the branches is
    ``loop_width_frac`` of that span.

    Parameters
    ----------
    half_span_v : float
        Half of the input's peak-to-peak span A, V.
    loop_width_frac : float
        Loop width / output range, in [0, 0.5).
    operators : int
        Number of play operators n ≥ 1.
    max_threshold_frac : float
        Largest threshold as a fraction of A, in (0, 1).

    Returns
    -------
    PlayHysteresis
    """
    a = float(half_span_v)
    if not a > 0:
        raise ConfigError(f"hysteresis design half-span = {a} V must be > 0 V")
    r = np.arange(1, operators + 1) / operators * max_threshold_frac * a
    if loop_width_frac == 0.0:
        return PlayHysteresis(w0=1.0, weights=np.zeros(operators), thresholds_v=r)
    s1 = np.sum(2.0 * np.minimum(r, a - r))
    s2 = np.sum(2.0 * (a - r))
    q = float(loop_width_frac)
    if s1 <= q * s2:
        best = s1 / s2
        raise ConfigError(
            f"stage.hysteresis.loop_width_frac = {q} is not reachable with "
            f"max_threshold_frac = {max_threshold_frac}; allowed: loop_width_frac < {best:.3f}"
        )
    c = 2.0 * a * q / (s1 - q * s2)  # play weight relative to w0 = 1
    g = 2.0 * a / (2.0 * a + c * s2)  # normalise the output span to 2A
    return PlayHysteresis(w0=g, weights=np.full(operators, g * c), thresholds_v=r)
