"""Time as a dependency: the clock a session, its devices and its watchdogs read.

Everything in a ``track`` session that depends on time — the pacer, the
mock's acquisition schedule and stage, the stall and read watchdogs, the
timestamps in the trace — reads it through one :class:`Clock`:

* :class:`MonotonicClock` is the host's ``CLOCK_MONOTONIC``
  (``time.perf_counter_ns``): hardware sessions and ``--device mock:realtime``;
* :class:`VirtualClock` advances only when asked: a wait jumps to its
  deadline at once, and a fault may inject a stall.  A session on it is
  bit-for-bit reproducible and does not depend on how fast or loaded the
  machine is (tests, ``--device mock``, ``sim``).

Times are integer nanoseconds from an arbitrary origin.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

#: Busy-wait this long before a deadline on the monotonic clock; sleep before that, ns.
#: Kept well below a 100 µs tick so that a SCHED_FIFO loop stays inside the kernel's
#: RT throttling budget (``sched_rt_runtime_us``) instead of spinning the whole period.
SPIN_NS = 30_000


@runtime_checkable
class Clock(Protocol):
    """A source of time in ns.

    Attributes
    ----------
    virtual : bool
        True when time advances only through :meth:`sleep_until` and :meth:`stall`.
    """

    virtual: bool

    def now_ns(self) -> int:
        """The time now, ns."""

    def sleep_until(self, t_ns: int) -> int:
        """Return once the time is ``t_ns`` or later; return the time then, ns."""

    def stall(self, seconds: float) -> None:
        """Lose ``seconds`` (a host stall: the caller does nothing meanwhile)."""


class MonotonicClock:
    """The host's monotonic clock; waits sleep, then spin the last :data:`SPIN_NS`.

    Parameters
    ----------
    spin_ns : int
        Busy-wait before a deadline, ns.
    """

    virtual = False

    def __init__(self, spin_ns: int = SPIN_NS):
        self.spin_ns = int(spin_ns)

    def now_ns(self) -> int:
        """``time.perf_counter_ns()`` (CLOCK_MONOTONIC on Linux)."""
        return time.perf_counter_ns()

    def sleep_until(self, t_ns: int) -> int:
        """Sleep while the deadline is far, then busy-wait to it."""
        now = time.perf_counter_ns()
        if t_ns - now > self.spin_ns + 20_000:
            time.sleep((t_ns - now - self.spin_ns) * 1e-9)
            now = time.perf_counter_ns()
        while now < t_ns:
            now = time.perf_counter_ns()
        return now

    def stall(self, seconds: float) -> None:
        """Busy-wait ``seconds`` (an injected host stall)."""
        end = time.perf_counter_ns() + int(seconds * 1e9)
        while time.perf_counter_ns() < end:
            pass

    def __repr__(self) -> str:
        return "monotonic clock"


class VirtualClock:
    """A clock that moves only when waited on or stalled: deterministic sessions.

    Parameters
    ----------
    t0_ns : int
        Starting time, ns.
    """

    virtual = True

    def __init__(self, t0_ns: int = 0):
        self.t_ns = int(t0_ns)

    def now_ns(self) -> int:
        """The virtual time, ns."""
        return self.t_ns

    def sleep_until(self, t_ns: int) -> int:
        """Jump to ``t_ns`` (never backwards); return the time."""
        if t_ns > self.t_ns:
            self.t_ns = int(t_ns)
        return self.t_ns

    def stall(self, seconds: float) -> None:
        """Advance by ``seconds``."""
        self.t_ns += int(round(seconds * 1e9))

    def __repr__(self) -> str:
        return "virtual clock"
