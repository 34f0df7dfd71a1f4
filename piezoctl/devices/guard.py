"""The output guard: the one gate every value written to the amplifier passes.

Rules, applied in this order to each requested value ``u`` (V):

1. a non-finite ``u`` is refused: the guard keeps its last value and raises
   :class:`OutputFault`; the caller holds the output and shuts down;
2. ``u`` is clamped to the envelope ``[lo, hi]``;
3. the step from the last value let out is limited to ``±max_step_v``
   (the slew limit times ΔT), so ``|Δu| <= max_step_v`` always, ramps included.

The envelope must lie inside both the amplifier's input range and the card's
AO range, and the safe value inside the envelope; :meth:`OutputGuard.from_config`
refuses anything else before any hardware is touched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from piezoctl.errors import LimitError, PiezoctlError


class OutputFault(PiezoctlError, ArithmeticError):
    """The controller asked for a value the guard refuses (NaN, ±inf)."""


@dataclass(frozen=True)
class GuardLimits:
    """What the guard enforces.

    Attributes
    ----------
    lo_v, hi_v : float
        Envelope, V.
    max_step_v : float
        Largest |Δu| between two consecutive outputs, V.
    safe_v : float
        Safe output, V (inside the envelope).
    ramp_step_v : float
        Step of the start-up and shutdown ramps, V (<= ``max_step_v``).
    """

    lo_v: float
    hi_v: float
    max_step_v: float
    safe_v: float
    ramp_step_v: float


def check_limits(envelope_v, safe_v: float, slew_v_per_s: float, ramp_v_per_s: float, dt_s: float,
                 amplifier_input_v, ao_range_v) -> GuardLimits:
    """Validate the output limits against each other and the chain's ranges.

    Parameters
    ----------
    envelope_v : (float, float)
        Guard envelope, V.
    safe_v : float
        Safe output, V.
    slew_v_per_s, ramp_v_per_s : float
        Slew limit and ramp rate, V/s.
    dt_s : float
        Sample period, s.
    amplifier_input_v, ao_range_v : (float, float)
        E-505 input range and the card's AO range, V.

    Returns
    -------
    GuardLimits

    Raises
    ------
    LimitError
        Limits out of order, an envelope outside a range, a safe value outside
        the envelope or a ramp faster than the slew limit; one line per problem.
    """
    lo, hi = (float(v) for v in envelope_v)
    problems = []
    for name, (a, b) in (("envelope_v", (lo, hi)), ("amplifier_input_v", amplifier_input_v),
                         ("ao_range_v", ao_range_v)):
        if not (math.isfinite(a) and math.isfinite(b) and a < b):
            problems.append(f"device.{name} = [{a:g}, {b:g}] V out of order; allowed: lo < hi, both finite")
    if not problems:
        for name, (a, b) in (("E-505 input range", amplifier_input_v), ("card AO range", ao_range_v)):
            if lo < a or hi > b:
                problems.append(f"device.envelope_v = [{lo:.2f}, {hi:.2f}] V outside the {name} "
                                f"{a:.1f} V <= u <= {b:.1f} V")
        if not lo <= safe_v <= hi:
            problems.append(f"device.safe_v = {safe_v:.2f} V outside the envelope {lo:.2f} V <= u <= {hi:.2f} V")
    if not (slew_v_per_s > 0 and math.isfinite(slew_v_per_s)):
        problems.append(f"device.slew_v_per_s = {slew_v_per_s:g} V/s must be > 0 V/s and finite")
    elif not 0 < ramp_v_per_s <= slew_v_per_s:
        problems.append(f"device.ramp_v_per_s = {ramp_v_per_s:g} V/s outside 0 V/s < ramp_v_per_s <= "
                        f"{slew_v_per_s:g} V/s (slew_v_per_s)")
    if problems:
        raise LimitError("; ".join(problems))
    return GuardLimits(lo, hi, slew_v_per_s * dt_s, float(safe_v), ramp_v_per_s * dt_s)


class OutputGuard:
    """Clamp, slew-limit and sanity-check every output.

    Parameters
    ----------
    limits : GuardLimits
    last_v : float, optional
        The value currently on the output, V; default the safe value.

    Attributes
    ----------
    last_v : float
        Last value let out, V.
    clamped : bool
        Whether the last request was cut by the envelope (u at a limit).
    """

    __slots__ = ("lo", "hi", "step", "safe", "ramp_step", "last_v", "clamped", "limits")

    def __init__(self, limits: GuardLimits, last_v: float | None = None):
        self.limits = limits
        self.lo, self.hi, self.step = limits.lo_v, limits.hi_v, limits.max_step_v
        self.safe, self.ramp_step = limits.safe_v, limits.ramp_step_v
        start = self.safe if last_v is None else float(last_v)
        self.last_v = min(max(start, self.lo), self.hi) if math.isfinite(start) else self.safe
        self.clamped = False

    def __call__(self, u: float) -> float:
        """The value to let out for the request ``u`` (V).

        Raises
        ------
        OutputFault
            ``u`` is not finite; ``last_v`` is unchanged (hold it).
        """
        if not math.isfinite(u):
            raise OutputFault(f"controller output u = {u} V is not finite; held {self.last_v:.3f} V")
        v = u
        self.clamped = False
        if v > self.hi:
            v, self.clamped = self.hi, True
        elif v < self.lo:
            v, self.clamped = self.lo, True
        last = self.last_v
        if v > last + self.step:
            v = last + self.step
        elif v < last - self.step:
            v = last - self.step
        self.last_v = v
        return v

    def ramp(self, target_v: float):
        """Yield the outputs of a ramp from ``last_v`` to ``target_v`` (clamped to the envelope).

        Each step is at most ``ramp_step_v`` and passes :meth:`__call__`; the
        last value yielded is the target.
        """
        target = min(max(float(target_v), self.lo), self.hi)
        while self.last_v != target:
            d = target - self.last_v
            nxt = target if abs(d) <= self.ramp_step else self.last_v + math.copysign(self.ramp_step, d)
            yield self(nxt)

    def ramp_samples(self, target_v: float) -> int:
        """Number of samples :meth:`ramp` takes to reach ``target_v``."""
        target = min(max(float(target_v), self.lo), self.hi)
        return int(math.ceil(abs(target - self.last_v) / self.ramp_step))
