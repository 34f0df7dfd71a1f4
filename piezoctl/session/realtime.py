"""Real-time set-up of the loop process and its pacing.

:func:`acquire_realtime` asks, each where permitted, for

* CPU affinity (one CPU for the loop; the supervisor keeps the others),
* ``SCHED_FIFO`` at the configured priority,
* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (no page faults in the loop),
* a collected, frozen and disabled garbage collector,

and reports which were granted.  :class:`Pacer` waits for tick k of a fixed
schedule ``t0 + k ΔT`` on the monotonic clock: it sleeps while the tick is
far (so that a SCHED_FIFO loop leaves the CPU to the kernel's RT throttling
budget) and busy-waits the last stretch.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2
#: Busy-wait this long before a tick; sleep before that, ns.
SPIN_NS = 60_000


@dataclass
class RealtimeReport:
    """What the loop process got.

    Attributes
    ----------
    granted : list of str
        E.g. ``SCHED_FIFO 80``, ``CPU 1``, ``mlockall``, ``gc frozen+disabled``.
    refused : list of str
        What was asked for and refused, with the reason.
    """

    granted: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def line(self) -> str:
        """One line for the user."""
        text = "real-time: granted " + (", ".join(self.granted) or "nothing")
        if self.refused:
            text += "; refused " + ", ".join(self.refused)
        return text


def loop_cpu(requested: int) -> int | None:
    """The CPU the loop runs on: ``requested``, or the last allowed one for −1."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if requested < 0:
        return allowed[-1]
    return requested if requested in allowed else None


def acquire_realtime(enabled: bool, priority: int = 80, cpu: int = -1) -> RealtimeReport:
    """Ask for affinity, SCHED_FIFO, mlockall and a frozen GC for the calling process.

    Parameters
    ----------
    enabled : bool
        False: ask for nothing but the GC (the report says so).
    priority : int
        SCHED_FIFO priority, 1..99.
    cpu : int
        CPU to pin to; −1: the last allowed.
    """
    rep = RealtimeReport()
    if enabled:
        target = loop_cpu(cpu)
        try:
            if target is None:
                raise OSError(f"CPU {cpu} not allowed")
            os.sched_setaffinity(0, {target})
            rep.granted.append(f"CPU {target}")
        except (AttributeError, OSError) as exc:
            rep.refused.append(f"CPU affinity ({exc})")
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            rep.granted.append(f"SCHED_FIFO {priority}")
        except (AttributeError, OSError) as exc:
            rep.refused.append(f"SCHED_FIFO ({getattr(exc, 'strerror', None) or exc})")
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                raise OSError(os.strerror(ctypes.get_errno()))
            rep.granted.append("mlockall")
        except (AttributeError, OSError) as exc:
            rep.refused.append(f"mlockall ({exc})")
    else:
        rep.refused.append("SCHED_FIFO, affinity, mlockall (device.realtime: false)")
    gc.collect()
    gc.freeze()
    gc.disable()
    rep.granted.append("gc frozen+disabled")
    return rep


def release_gc() -> None:
    """Re-enable the garbage collector after the loop."""
    gc.unfreeze()
    gc.enable()


class Pacer:
    """Wait for the ticks ``t0 + k ΔT`` of a fixed schedule (monotonic clock, ns).

    Parameters
    ----------
    dt_s : float
        Tick period, s.
    enabled : bool
        False: :meth:`wait` returns at once (unpaced, or paced by the device).
    """

    def __init__(self, dt_s: float, enabled: bool = True):
        self.dt_ns = int(round(dt_s * 1e9))
        self.enabled = enabled
        self.t0_ns = time.perf_counter_ns()

    def start(self, t0_ns: int | None = None) -> int:
        """Set tick 0 to now (or ``t0_ns``); return it."""
        self.t0_ns = time.perf_counter_ns() if t0_ns is None else t0_ns
        return self.t0_ns

    def wait(self, k: int) -> int:
        """Return once tick ``k`` is due; the time it returns, ns."""
        now = time.perf_counter_ns()
        if not self.enabled:
            return now
        due = self.t0_ns + k * self.dt_ns
        if due - now > SPIN_NS + 20_000:
            time.sleep((due - now - SPIN_NS) * 1e-9)
            now = time.perf_counter_ns()
        while now < due:
            now = time.perf_counter_ns()
        return now
