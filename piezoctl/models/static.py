"""The calibrated static hysteresis of eq (5)-(7) as a phase table.

Eq (5) gives ``h1(t_k) = Y_out(t_k) - |A_out/A_in| U_in(t_k)`` over one period
of the 1 rad/s calibration loop, and eq (6) extends it periodically to any ω:
``H(t, ω) = h1(ω t mod 2π)``.  We store h1 on a uniform phase grid and look it
up with linear interpolation, so that non-integer ω and periods that are no
whole number of samples work.  Eq (7) then gives the hysteresis term of the
model, ``h = b |A_in|/|A_out| H``; the controllers' feedforward is
``u2 = -|A_in|/|A_out| H`` (eq 20).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezoctl.jit import njit

TWO_PI = 2.0 * np.pi


@njit(cache=True, inline="always")
def phase_lookup(table, phase):
    """Periodic linear interpolation of ``table`` (uniform over [0, 2π)) at ``phase`` (rad)."""
    m = table.size
    pos = phase * (m / (2.0 * np.pi))
    i = np.floor(pos)
    f = pos - i
    i0 = int(i)
    if i0 < 0 or i0 >= m:  # a phase outside [0, 2π) (or rounded up to 2π): wrap, as Python's % does
        i0 %= m
    i1 = i0 + 1
    if i1 == m:
        i1 = 0
    return (1.0 - f) * table[i0] + f * table[i1]


@njit(cache=True, aot="void(f8[::1], f8[::1], f8[::1])")
def _lookup_many(table, phase, out):
    for k in range(phase.size):
        out[k] = phase_lookup(table, phase[k])


@dataclass(frozen=True)
class StaticHysteresis:
    """Calibrated static hysteresis h1 over one period of the phase.

    Attributes
    ----------
    h1_v : ndarray, shape (M,)
        h1 at phases ``2π j / M``, sensor V.
    a_in_v : float
        Amplitude |A_in| of the calibration input, V.
    a_out_v : float
        Amplitude |A_out| of the calibration output, sensor V.
    meta : dict
        Provenance (omega, trip, config hash, ...), stored in hysteresis.h5.
    """

    h1_v: np.ndarray
    a_in_v: float
    a_out_v: float
    meta: dict = field(default_factory=dict)

    @property
    def kappa(self) -> float:
        """|A_in| / |A_out|, amplifier V per sensor V."""
        return self.a_in_v / self.a_out_v

    @property
    def phase_rad(self) -> np.ndarray:
        """The phase grid of ``h1_v``, rad."""
        return np.arange(self.h1_v.size) * (TWO_PI / self.h1_v.size)

    def H(self, phase_rad) -> np.ndarray:
        """H(x, t, ω) of eq (6) at the given reference phases ``ω t`` (rad), sensor V."""
        ph = np.ascontiguousarray(np.atleast_1d(phase_rad), dtype=float)
        out = np.empty_like(ph)
        _lookup_many(np.ascontiguousarray(self.h1_v, dtype=float), ph, out)
        return out

    @classmethod
    def none(cls) -> StaticHysteresis:
        """No feedforward: H ≡ 0."""
        return cls(h1_v=np.zeros(1), a_in_v=0.0, a_out_v=1.0, meta={"kind": "none"})
