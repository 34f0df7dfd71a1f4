"""Real-time set-up of the loop process and its pacing.

:func:`acquire_realtime` asks, each where permitted, for

* CPU affinity (one CPU for the loop; the supervisor keeps the others),
* ``SCHED_FIFO`` at the configured priority,
* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (no page faults in the loop),
* a collected, frozen and disabled garbage collector,

and reports which were granted, and the kernel's RT throttling budget
(:func:`rt_throttle`).  The budget is respected, never changed: piezoctl does
not write ``sched_rt_runtime_us``.  Instead no SCHED_FIFO loop spins a whole
period: :class:`Pacer` (and a paced device's blocking read) waits on the
session's clock, sleeping while the tick is far and busy-waiting only the
last :data:`piezoctl.devices.clock.SPIN_NS`, so that at ΔT = 100 µs the loop
uses about half a CPU, well inside the 95 % the default budget allows (a loop
that hits the throttle is stopped for 50 ms once a second).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field
from pathlib import Path

from piezoctl.devices.clock import SPIN_NS, Clock, MonotonicClock

MCL_CURRENT, MCL_FUTURE = 1, 2
_RT_RUNTIME, _RT_PERIOD = Path("/proc/sys/kernel/sched_rt_runtime_us"), Path("/proc/sys/kernel/sched_rt_period_us")


def rt_throttle() -> tuple[int, int] | None:
    """The kernel's RT throttling budget ``(sched_rt_runtime_us, sched_rt_period_us)``; None if unknown.

    A runtime of −1 means no throttling.
    """
    try:
        return int(_RT_RUNTIME.read_text()), int(_RT_PERIOD.read_text())
    except (OSError, ValueError):
        return None


def throttle_line() -> str:
    """The RT throttle, for the user."""
    t = rt_throttle()
    if t is None:
        return "RT throttle unknown"
    if t[0] < 0:
        return "RT throttle off (sched_rt_runtime_us = -1)"
    return (f"RT throttle {t[0]}/{t[1]} µs respected (the loop busy-waits at most {SPIN_NS / 1e3:.0f} µs "
            "a tick and sleeps before that)")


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
    if enabled:
        rep.granted.append(throttle_line())
    return rep


class Pacer:
    """Wait for the ticks ``t0 + k ΔT`` of a fixed schedule on a clock (ns).

    Parameters
    ----------
    dt_s : float
        Tick period, s.
    clock : Clock, optional
        Default the monotonic clock.
    enabled : bool
        False: :meth:`wait` returns at once (a device that paces itself).
    """

    def __init__(self, dt_s: float, clock: Clock | None = None, enabled: bool = True):
        self.dt_ns = int(round(dt_s * 1e9))
        self.clock = clock if clock is not None else MonotonicClock()
        self.enabled = enabled
        self.t0_ns = self.clock.now_ns()

    def start(self, t0_ns: int | None = None) -> int:
        """Set tick 0 to now (or ``t0_ns``); return it."""
        self.t0_ns = self.clock.now_ns() if t0_ns is None else t0_ns
        return self.t0_ns

    def due(self, k: int) -> int:
        """When tick ``k`` is due, ns."""
        return self.t0_ns + k * self.dt_ns

    def wait(self, k: int) -> int:
        """Return once tick ``k`` is due; the time it returns, ns."""
        if not self.enabled:
            return self.clock.now_ns()
        return self.clock.sleep_until(self.t0_ns + k * self.dt_ns)
