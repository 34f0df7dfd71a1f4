"""The real-time loop of a ``track`` session, as run in the loop process.

One cycle: take the next sample (a paced device's FIFO delivers the samples
of its timed acquisition in order; otherwise wait for tick k on the
session's clock and read), step the controller, pass the output through the
guard, write it — unless a newer sample is already waiting — check the
watchdogs, and record the sample into the shared ring.

Late cycles are handled as on a hardware-timed card: when the loop wakes
late it processes every acquired sample in order with its true timestamp
(so the controller's difference quotients, observer and learning memory see
correctly spaced samples), writes only the newest output, and records per
sample whether its output reached the DAC (``written``) and how late it was
picked up (``lateness``).  :class:`LatePolicy` says how much of that a
session tolerates.  On a device the session paces itself (no timed
acquisition), a tick the loop slept through has no sample: it counts as a
missed output, and the loop resumes at the current tick.

The first fault ends the loop; whatever the reason (fault, a signal, a stop
request from the supervisor, the end), the output then ramps to the safe
voltage through the same guard.  Phases: ``ramp_in`` (safe voltage → the
reference's start, then a settle hold), ``loop``, ``ramp_out``.
"""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass, field

import numpy as np

from piezoctl.devices.base import DeviceError
from piezoctl.devices.guard import OutputFault, OutputGuard
from piezoctl.io.stream import H_N, H_WRITTEN, SharedRing
from piezoctl.session.control import (
    C_BEAT,
    C_LAST_U,
    C_MISSED,
    C_OVERRUNS,
    C_PHASE,
    C_SAMPLES,
    C_STOP,
    PHASE_DONE,
    PHASE_LOOP,
    PHASE_RAMP_IN,
    PHASE_RAMP_OUT,
    ControlBlock,
)
from piezoctl.session.policy import LatePolicy
from piezoctl.session.realtime import Pacer
from piezoctl.units import UM_PER_V

#: Ring columns, in order.  ``written``: 1 when the sample's output reached the DAC.
COLUMNS = ("t", "x_d", "x", "u", "u_out", "u_applied", "u1", "u2", "u3", "d_hat", "f_hat",
           "t_wall", "lateness", "compute", "written")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@dataclass
class LoopPlan:
    """Everything the loop needs, prepared before the loop process starts.

    Attributes
    ----------
    x_d, dx_d, ddx_d, phase : ndarray, shape (K,)
        Reference samples (sensor V, V/s, V/s², rad).
    u_start_v : float
        Output at the reference's start, V.
    settle_n, fe_n, sat_n, stuck_n : int
        Samples: settle hold, following-error, saturation and stuck windows.
    fe_limit_v, stuck_du_v : float
        Following-error limit (sensor V) and stuck threshold (V).
    timeout_ns : int
        Longest sensor read on a device the session paces itself, ns (a paced
        device times its reads out itself).
    policy : LatePolicy
        What late cycles the session tolerates.
    pace : bool
        Pace a device that does not pace itself (``sim`` runs unpaced on its virtual clock either way).
    """

    x_d: np.ndarray
    dx_d: np.ndarray
    ddx_d: np.ndarray
    phase: np.ndarray
    u_start_v: float
    settle_n: int
    fe_n: int
    fe_limit_v: float
    sat_n: int
    stuck_n: int
    stuck_du_v: float
    timeout_ns: int
    policy: LatePolicy
    pace: bool = True


@dataclass
class LoopOutcome:
    """How the loop ended.

    Attributes
    ----------
    status : str
        ``completed``, ``aborted: <reason>`` or ``interrupted``.
    samples : int
        Loop samples committed.
    overruns : int
        Cycles that ended after the next sample was due.
    missed : int
        Samples whose output was not written (a newer sample was waiting, or a tick slept through).
    stop_signal : str
        Name of the signal that stopped it, or ``""``.
    ramp_failed : str
        Why the shutdown ramp failed (the safe value was then written directly), or ``""``.
    unsafe : bool
        The output could not be driven to the safe value at all.
    fault : bool
        Whether the end latches a fault.
    notes : list of str
    """

    status: str = "completed"
    samples: int = 0
    overruns: int = 0
    missed: int = 0
    stop_signal: str = ""
    ramp_failed: str = ""
    unsafe: bool = False
    fault: bool = False
    notes: list = field(default_factory=list)

    def abort(self, reason: str) -> None:
        """End with ``aborted: reason`` and latch a fault."""
        self.status, self.fault = f"aborted: {reason}", True


class Stop:
    """Signal handler that records the first stop signal; the loop polls ``signum``."""

    def __init__(self):
        self.signum = 0

    def __call__(self, signum, frame):
        if not self.signum:
            self.signum = signum

    def install(self) -> None:
        """Handle SIGINT, SIGTERM and SIGHUP (Python would skip ``finally`` on the latter two)."""
        for s in STOP_SIGNALS:
            signal.signal(s, self)


class SessionLoop:
    """Ramp in, track, ramp out on ``dev``; every output through ``guard``.

    Parameters
    ----------
    dev : SessionDevice
    ctrl : controller step object
    guard : OutputGuard
    ring : SharedRing
        Receives the loop samples (:data:`COLUMNS`) and the ramp outputs.
    ctl : ControlBlock
    plan : LoopPlan
    dt_s : float
    stop : Stop
    """

    def __init__(self, dev, ctrl, guard: OutputGuard, ring: SharedRing, ctl: ControlBlock, plan: LoopPlan,
                 dt_s: float, stop: Stop):
        self.dev, self.ctrl, self.guard, self.ring, self.ctl = dev, ctrl, guard, ring, ctl
        self.plan, self.dt_s, self.stop = plan, dt_s, stop
        self.clock = dev.clock
        self.paced = dev.capabilities.paced
        self.dt_ns = int(round(dt_s * 1e9))
        self.x_lo, self.x_hi = dev.limits.x_min_v, dev.limits.x_max_v
        self.out = LoopOutcome()

    def run(self) -> LoopOutcome:
        """The whole session: ramp in, loop, ramp out (always)."""
        out = self.out
        if self._ramp_in() and not self._stopping():
            self._set_phase(PHASE_LOOP, "loop")
            self.ctrl.reset()
            self._track()
        if self.stop.signum and out.status == "completed":
            out.status, out.stop_signal = "interrupted", signal.Signals(self.stop.signum).name
        self._set_phase(PHASE_RAMP_OUT, "ramp_out")
        ramp_out(self.dev, self.guard, self.ring, self.ctl, Pacer(self.dt_s, self.clock), out)
        self.ctl.slots[C_PHASE] = PHASE_DONE
        return out

    # -- pieces -------------------------------------------------------------------------

    def _set_phase(self, code: int, name: str) -> None:
        self.ctl.slots[C_PHASE] = code
        self.dev.on_phase(name)

    def _stopping(self) -> bool:
        if self.ctl.slots[C_STOP] and self.out.status == "completed":
            self.out.abort("the trace writer failed; stopped so that nothing goes unrecorded")
        return bool(self.stop.signum) or self.out.status != "completed"

    def _read(self, where: str, pacer: Pacer, tick: int):
        """The next sample, checked: ``(x, None)`` or ``(None, why)``."""
        clock = self.clock
        pacer.wait(tick)
        t = clock.now_ns()
        try:
            x = self.dev.read_v()
        except DeviceError as exc:
            return None, f"sensor read failed {where} ({exc})"
        if not self.paced and clock.now_ns() - t > self.plan.timeout_ns:
            return None, (f"sensor read took {(clock.now_ns() - t) / 1e6:.3f} ms {where}, limit "
                          f"{self.plan.timeout_ns / 1e6:.3f} ms (device.read_timeout_s)")
        if not self.x_lo < x < self.x_hi:
            if x != x:
                return None, f"sensor reading is NaN {where}"
            return None, (f"sensor at the ADC rail {where}: x = {x * UM_PER_V:.2f} µm, rails "
                          f"{self.x_lo * UM_PER_V:.2f} µm and {self.x_hi * UM_PER_V:.2f} µm")
        return x, None

    def _put(self, v_req: float, where: str, ramp: int) -> None:
        """Guard and write one value; the guard keeps what was actually written."""
        guard = self.guard
        prev = guard.last_v
        v = guard(v_req)
        self._write(v, prev, where)
        self.ring.add_ramp((self.clock.now_ns() - self._t0) * 1e-9, v, ramp)

    def _write(self, v: float, prev: float, where: str) -> float:
        try:
            ua = self.dev.write_v(v)
        except DeviceError as exc:
            self.guard.last_v = prev  # the output still holds the previous value
            raise DeviceError(f"{exc} {where}") from None
        self.ctl.slots[C_LAST_U] = v
        self.ctl.slots[C_BEAT] += 1
        return ua

    def _ramp_in(self) -> bool:
        """Safe voltage → the reference's start, then the settle hold; False if it aborted."""
        out, guard, plan = self.out, self.guard, self.plan
        pacer = Pacer(self.dt_s, self.clock, enabled=plan.pace and not self.paced)  # a paced device waits itself
        ramp, hold, j = guard.ramp(plan.u_start_v), plan.settle_n, 0
        try:
            self._set_phase(PHASE_RAMP_IN, "ramp_in")  # a paced device (re)starts its acquisition here
            self._t0 = pacer.start()
            drained = 0
            while self.paced and self.dev.backlog() > 1:  # samples taken before the session began
                self.dev.read_v()
                drained += 1
            if drained:
                out.notes.append(f"{drained} samples acquired before the start-up ramp were discarded")
            self._put(guard.last_v, "at start", 1)
            while not self._stopping():
                j += 1
                x, why = self._read("during the start-up ramp", pacer, j)
                if why:
                    out.abort(why)
                    break
                if self.paced and self.dev.backlog():
                    continue  # a newer sample waits: only the newest cycle writes
                prev = guard.last_v
                v = next(ramp, None)
                if v is None:
                    if hold == 0:
                        break
                    hold, v = hold - 1, guard(plan.u_start_v)
                self._write(v, prev, "during the start-up ramp")
                self.ring.add_ramp((self.clock.now_ns() - self._t0) * 1e-9, v, 1)
        except (DeviceError, OutputFault) as exc:
            out.abort(str(exc))
        return out.status == "completed"

    def _track(self) -> None:
        """The loop proper; see the module docstring."""
        out, plan, dev, guard, ctl = self.out, self.plan, self.dev, self.guard, self.ctl
        hdr, data, cap, slots = self.ring.header, self.ring.data, self.ring.capacity, ctl.slots
        xd, dxd, ddxd, ph, n = plan.x_d, plan.dx_d, plan.ddx_d, plan.phase, plan.x_d.size
        step, parts, clock, dt_ns, dt_s = self.ctrl.step, self.ctrl.parts, self.clock, self.dt_ns, self.dt_s
        paced, backlog, sample_time = self.paced, dev.backlog, dev.sample_time_ns
        pacer = Pacer(dt_s, clock, enabled=plan.pace and not paced)  # a paced device waits itself
        watch = _Watchdogs(plan)
        late = plan.policy.tracker(n)
        ua, k, tick = math.nan, 0, 0
        t0 = pacer.start()
        try:
            while tick < n:
                x, why = self._read(f"at sample {tick}", pacer, tick)
                if why:
                    out.abort(why)
                    break
                t_pick = clock.now_ns()
                if paced:
                    t_s = sample_time()
                    if k == 0:
                        t0 = t_s
                else:
                    t_s = pacer.due(tick) if pacer.enabled else t_pick
                u = step(x, xd[tick], dxd[tick], ddxd[tick], ph[tick])
                prev = guard.last_v
                try:
                    v = guard(u)
                except OutputFault as exc:
                    out.abort(f"{exc} at sample {tick}")
                    break
                written = not (paced and backlog())
                if written:
                    try:
                        ua = self._write(v, prev, f"at sample {tick}")
                    except DeviceError as exc:
                        out.abort(f"AO write failed ({exc})")
                        break
                else:
                    guard.last_v, v = prev, prev  # the DAC keeps the last value written
                te = clock.now_ns()
                row = data[k % cap]
                row[0], row[1], row[2], row[3], row[4], row[5] = tick * dt_s, xd[tick], x, u, v, ua
                row[6:11] = parts[:5]
                row[11], row[12], row[13], row[14] = (t_pick - t0) * 1e-9, (t_pick - t_s) * 1e-9, \
                    (te - t_pick) * 1e-9, 1.0 if written else 0.0
                k += 1
                hdr[H_N] = slots[C_SAMPLES] = k
                slots[C_BEAT] += 1
                why = watch.check(x, xd[tick], v, guard.clamped, tick) or \
                    late.sample(k, t_pick - t_s, written, te - t_s > dt_ns, tick)
                if why:
                    out.abort(why)
                    break
                slots[C_MISSED], slots[C_OVERRUNS] = late.missed, late.overruns
                tick += 1
                if pacer.enabled and clock.now_ns() >= pacer.due(tick + 1):
                    skipped = (clock.now_ns() - pacer.due(tick)) // dt_ns  # ticks slept through
                    why = late.skipped(k, int(skipped), tick)
                    tick += int(skipped)
                    if why:
                        out.abort(why)
                        break
                if k - hdr[H_WRITTEN] >= cap - 1:
                    out.abort(f"trace writer fell behind by {k - int(hdr[H_WRITTEN])} samples")
                    break
                if self.stop.signum or (slots[C_STOP] and self._stopping()):
                    break
        except DeviceError as exc:  # pragma: no cover - read/write errors are caught above
            out.abort(str(exc))
        out.samples, out.overruns, out.missed = k, late.overruns, late.missed
        slots[C_MISSED], slots[C_OVERRUNS] = late.missed, late.overruns


class _Watchdogs:
    """Following error, saturation and stuck sensor, sample by sample."""

    def __init__(self, plan: LoopPlan):
        self.plan = plan
        self.fe = self.sat = self.stuck = 0
        self.x_prev, self.u_ref, self.stuck_dev = math.nan, 0.0, 0.0

    def check(self, x: float, xd: float, v: float, clamped: bool, k: int) -> str | None:
        """The first watchdog that trips at sample ``k``, or None."""
        p = self.plan
        self.fe = self.fe + 1 if abs(x - xd) > p.fe_limit_v else 0
        self.sat = self.sat + 1 if clamped else 0
        if x == self.x_prev:
            self.stuck += 1
            self.stuck_dev = max(self.stuck_dev, abs(v - self.u_ref))
        else:
            self.stuck, self.u_ref, self.stuck_dev = 0, v, 0.0
        self.x_prev = x
        if self.fe > p.fe_n:
            return (f"following error |x - x_d| = {abs(x - xd) * UM_PER_V:.3f} µm above "
                    f"{p.fe_limit_v * UM_PER_V:.3f} µm for {self.fe} samples at sample {k}")
        if self.sat > p.sat_n:
            return f"u held at the envelope limit {v:.3f} V for {self.sat} samples at sample {k}"
        if self.stuck >= p.stuck_n and self.stuck_dev > p.stuck_du_v:
            return (f"sensor stuck at {x * UM_PER_V:.4f} µm for {self.stuck} samples while u moved "
                    f"{self.stuck_dev:.3f} V (limit {p.stuck_du_v:.3f} V) at sample {k}")
        return None


def ramp_out(dev, guard: OutputGuard, ring: SharedRing, ctl: ControlBlock, pacer: Pacer, out: LoopOutcome) -> None:
    """Ramp to the safe voltage through the guard, paced by the clock (no reads);
    on a failed write, write the safe value directly."""
    t0 = pacer.start()
    ramp, i = guard.ramp(guard.safe), 0
    while True:
        prev = guard.last_v
        v = next(ramp, None)
        if v is None:
            break
        i += 1
        pacer.wait(i)
        try:
            dev.write_v(v)
        except DeviceError as exc:
            guard.last_v = prev
            out.ramp_failed = f"shutdown ramp failed at {prev:.3f} V ({exc})"
            break
        ctl.slots[C_LAST_U] = v
        ctl.slots[C_BEAT] += 1
        ring.add_ramp((pacer.clock.now_ns() - t0) * 1e-9, v, 3)
    if out.ramp_failed:
        _force_safe(dev, guard, ring, ctl, (pacer.clock.now_ns() - t0) * 1e-9, out)


def _force_safe(dev, guard: OutputGuard, ring: SharedRing, ctl: ControlBlock, t_s: float, out: LoopOutcome) -> None:
    """After a failed ramp: write the safe value directly (three tries) and say what happened."""
    out.fault = True
    for _ in range(3):
        try:
            dev.write_v(guard.safe)
        except DeviceError as exc:
            out.notes.append(f"direct safe write failed ({exc})")
            continue
        guard.last_v = guard.safe
        ctl.slots[C_LAST_U] = guard.safe
        ring.add_ramp(t_s, guard.safe, 3)
        out.notes.append(f"safe value {guard.safe:.3f} V written directly")
        return
    out.unsafe = True
    out.notes.append(f"COULD NOT DRIVE THE OUTPUT SAFE: it holds {guard.last_v:.3f} V")
