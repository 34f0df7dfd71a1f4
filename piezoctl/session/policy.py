"""What late cycles a session tolerates: the ``device:`` policy and its per-kind defaults.

A cycle is late when the loop picks its sample up after the sample was
taken; its output is **missed** when a newer sample was already waiting (only
the newest output is written) or when the tick was slept through.  Three
settings in ``device:`` bound that; ``null`` takes the device kind's default:

==========================  ======================  ==========================
setting                     hardware (``comedi``)   simulated (``mock``, ``sim``)
==========================  ======================  ==========================
``max_stall_ms``            one ΔT                  :data:`SIM_MAX_STALL_MS`
``max_consecutive_missed``  0                       :data:`SIM_MAX_CONSECUTIVE`
``max_missed_fraction``     0                       :data:`SIM_MAX_FRACTION`
==========================  ======================  ==========================

The hardware default is strict, in the spirit of Simulink Real-Time's
overload handling: the first output missed after the start-up grace
(``device.grace_s``) aborts the session.  The simulated default tolerates
this host's stalls so that ``mock:realtime`` can rehearse a session on a
machine without a real-time kernel (README, Hardware, gives what each
setting costs in MAE).  ``max_missed_fraction`` is a budget over the whole
session: at most ``floor(fraction × samples)`` missed outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Simulated devices' defaults: longest stall (ms), most consecutive missed outputs, largest missed fraction.
SIM_MAX_STALL_MS = 50.0
SIM_MAX_CONSECUTIVE = 500
SIM_MAX_FRACTION = 0.2


@dataclass(frozen=True)
class LatePolicy:
    """The resolved late-cycle policy of one session.

    Attributes
    ----------
    max_stall_ms : float
        Longest a sample may wait before the loop picks it up, ms (inf: any).
    max_consecutive_missed : int
        Most missed outputs in a row (-1: any).
    max_missed_fraction : float
        Largest share of missed outputs over the session, 0..1.
    grace_n : int
        Samples at the start whose lateness is counted but not held against the policy.
    origin : str
        ``config`` or the kind whose defaults filled it in.
    """

    max_stall_ms: float
    max_consecutive_missed: int
    max_missed_fraction: float
    grace_n: int = 0
    origin: str = "config"

    @classmethod
    def resolve(cls, device_cfg, simulated: bool, dt_s: float) -> LatePolicy:
        """Fill the ``null`` settings of ``device_cfg`` from the device kind's defaults."""
        d = device_cfg
        if simulated:
            defaults = (SIM_MAX_STALL_MS, SIM_MAX_CONSECUTIVE, SIM_MAX_FRACTION)
            kind = "simulated-device defaults"
        else:
            defaults = (dt_s * 1e3, 0, 0.0)
            kind = "hardware defaults (strict)"
        given = (d.max_stall_ms, d.max_consecutive_missed, d.max_missed_fraction)
        values = [g if g is not None else dflt for g, dflt in zip(given, defaults, strict=False)]
        origin = "config" if all(g is not None for g in given) else \
            (kind if all(g is None for g in given) else f"config, the rest {kind}")
        return cls(float(values[0]), int(values[1]), float(values[2]), int(round(d.grace_s / dt_s)), origin)

    def describe(self) -> str:
        """One line for the user."""
        return (f"late-cycle policy ({self.origin}): stall <= {self.max_stall_ms:g} ms, <= "
                f"{self.max_consecutive_missed} consecutive missed outputs, missed fraction <= "
                f"{self.max_missed_fraction:g}, grace {self.grace_n} samples")

    def tracker(self, n: int) -> LateTracker:
        """Counters for a loop of ``n`` samples."""
        return LateTracker(self, n)


class LateTracker:
    """Counts late and missed cycles and says when the policy is broken.

    Parameters
    ----------
    policy : LatePolicy
    n : int
        Samples the session plans.
    """

    def __init__(self, policy: LatePolicy, n: int):
        self.p = policy
        self.max_stall_ns = policy.max_stall_ms * 1e6 if math.isfinite(policy.max_stall_ms) else math.inf
        self.budget = int(math.floor(policy.max_missed_fraction * n + 1e-9))
        self.missed = self.consecutive = self.overruns = 0

    def sample(self, k: int, late_ns: int, written: bool, overrun: bool, tick: int) -> str | None:
        """Account for committed sample ``k`` (1-based count; tick ``tick``); the broken rule or None."""
        if overrun:
            self.overruns += 1
        if written:
            self.consecutive = 0
        else:
            self.missed += 1
            self.consecutive += 1
        if k <= self.p.grace_n:
            return None
        if late_ns > self.max_stall_ns:
            return (f"stall: sample {tick} was picked up {late_ns / 1e6:.3f} ms after it was taken, limit "
                    f"{self.p.max_stall_ms:g} ms (device.max_stall_ms)")
        return None if written else self._missed_rule(tick)

    def skipped(self, k: int, count: int, tick: int) -> str | None:
        """``count`` ticks after tick ``tick`` - 1 were slept through (no sample, no output)."""
        self.missed += count
        self.consecutive += count
        return None if k <= self.p.grace_n else self._missed_rule(tick)

    def _missed_rule(self, tick: int) -> str | None:
        p = self.p
        if 0 <= p.max_consecutive_missed < self.consecutive:
            return (f"{self.consecutive} consecutive outputs missed at sample {tick}, limit "
                    f"{p.max_consecutive_missed} (device.max_consecutive_missed)")
        if self.missed > self.budget:
            return (f"{self.missed} outputs missed by sample {tick}, more than {self.budget} "
                    f"(device.max_missed_fraction = {p.max_missed_fraction:g} of the session)")
        return None
