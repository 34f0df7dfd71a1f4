"""The real-time loop of a ``track`` session, as run in the loop process.

One cycle k: wait for tick k, read the sensor, step the controller, pass
the output through the guard, write it, check the watchdogs, record the
sample into the shared ring.  The first fault ends the loop; whatever the
reason (fault, a signal, the end), the output then ramps to the safe
voltage through the same guard.  Phases: ``ramp_in`` (safe voltage → the
reference's start, then a settle hold), ``loop``, ``ramp_out``.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass, field

import numpy as np

from piezoctl.devices.base import DeviceError
from piezoctl.devices.guard import OutputFault, OutputGuard
from piezoctl.io.stream import H_BEAT, H_LAST_U, H_N, H_OVERRUNS, H_PHASE, H_WRITTEN, SharedRing
from piezoctl.session.realtime import Pacer
from piezoctl.units import UM_PER_V

#: Ring columns, in order.
COLUMNS = ("t", "x_d", "x", "u", "u_out", "u_applied", "u1", "u2", "u3", "d_hat", "f_hat",
           "t_wall", "lateness", "compute")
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
    settle_n, grace_n, fe_n, sat_n, stuck_n : int
        Samples: settle hold, start-up grace, following-error, saturation and stuck windows.
    fe_limit_v, stuck_du_v : float
        Following-error limit (sensor V) and stuck threshold (V).
    timeout_ns : int
        Longest sensor read, ns.
    overrun_budget : int
        Overruns allowed after the grace.
    pace : bool
        Pace on the monotonic clock (devices that pace themselves ignore it).
    """

    x_d: np.ndarray
    dx_d: np.ndarray
    ddx_d: np.ndarray
    phase: np.ndarray
    u_start_v: float
    settle_n: int
    grace_n: int
    fe_n: int
    fe_limit_v: float
    sat_n: int
    stuck_n: int
    stuck_du_v: float
    timeout_ns: int
    overrun_budget: int
    pace: bool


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
    stop_signal : str
        Name of the signal that stopped it, or ``""``.
    ramp_failed : str
        Why the shutdown ramp failed (the safe value was then written directly), or ``""``.
    fault : bool
        Whether the end latches a fault.
    """

    status: str = "completed"
    samples: int = 0
    overruns: int = 0
    stop_signal: str = ""
    ramp_failed: str = ""
    fault: bool = False
    notes: list = field(default_factory=list)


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


def _abort(out: LoopOutcome, reason: str) -> None:
    out.status, out.fault = f"aborted: {reason}", True


def run_loop(dev, ctrl, guard: OutputGuard, ring: SharedRing, plan: LoopPlan, dt_s: float,
             stop: Stop) -> LoopOutcome:
    """Ramp in, track, ramp out; every output through ``guard``.

    Returns
    -------
    LoopOutcome
    """
    out = LoopOutcome()
    hdr, data = ring.header, ring.data
    cap = ring.capacity
    self_paced = plan.pace and not getattr(dev, "paced", False)
    pacer = Pacer(dt_s, enabled=self_paced)
    ramp_pacer = Pacer(dt_s, enabled=self_paced)  # ramp-in reads every sample, like the loop
    on_phase = getattr(dev, "on_phase", lambda phase: None)
    x_lo, x_hi = dev.limits.x_min_v, dev.limits.x_max_v
    read, write, step, pc = dev.read_v, dev.write_v, ctrl.step, time.perf_counter_ns

    def checked_read(where: str):
        t = pc()
        try:
            x = read()
        except DeviceError as exc:
            return None, f"sensor read failed {where} ({exc})"
        if pc() - t > plan.timeout_ns:
            return None, f"sensor read took {(pc() - t) / 1e6:.3f} ms {where}, limit {plan.timeout_ns / 1e6:.3f} ms"
        if not x_lo < x < x_hi:
            if x != x:
                return None, f"sensor reading is NaN {where}"
            return None, (f"sensor at the ADC rail {where}: x = {x * UM_PER_V:.2f} µm, rails "
                          f"{x_lo * UM_PER_V:.2f} µm and {x_hi * UM_PER_V:.2f} µm")
        return x, None

    def put(v_req, where):
        prev = guard.last_v
        v = guard(v_req)
        try:
            write(v)
        except DeviceError as exc:
            guard.last_v = prev  # the output still holds the previous value
            raise DeviceError(f"{exc} {where}") from None
        hdr[H_LAST_U] = v
        hdr[H_BEAT] += 1

    # -- ramp in: start at the safe voltage, ramp to the reference's start, settle ---
    hdr[H_PHASE] = 1
    on_phase("ramp_in")
    j = 0
    t0 = ramp_pacer.start()
    try:
        put(guard.last_v, "at start")
        ring.add_ramp(0.0, guard.last_v, 1)
        plan_in = list(guard.ramp(plan.u_start_v)) + [plan.u_start_v] * plan.settle_n
        for v in plan_in:
            j += 1
            ramp_pacer.wait(j)
            if stop.signum:
                break
            x, why = checked_read("during the start-up ramp")
            if why:
                _abort(out, why)
                break
            put(v, "during the start-up ramp")
            ring.add_ramp((pc() - t0) * 1e-9, guard.last_v, 1)
    except (DeviceError, OutputFault) as exc:
        _abort(out, str(exc))

    # -- the loop -------------------------------------------------------------------
    k = 0
    if out.status == "completed" and not stop.signum:
        hdr[H_PHASE] = 2
        on_phase("loop")
        ctrl.reset()
        n = plan.x_d.size
        xd, dxd, ddxd, ph = plan.x_d, plan.dx_d, plan.ddx_d, plan.phase
        dt_ns = pacer.dt_ns
        fe, sat, stuck, overruns, grace_over = 0, 0, 0, 0, 0
        x_prev, u_ref, stuck_dev = math.nan, 0.0, 0.0
        parts = ctrl.parts
        fe_lim = plan.fe_limit_v
        t0 = pacer.start()
        try:
            while k < n:
                ts = pacer.wait(k)
                x, why = checked_read(f"at sample {k}")
                if why:
                    _abort(out, why)
                    break
                xdk = xd[k]
                u = step(x, xdk, dxd[k], ddxd[k], ph[k])
                prev = guard.last_v
                try:
                    v = guard(u)
                except OutputFault as exc:
                    _abort(out, f"{exc} at sample {k}")
                    break
                try:
                    ua = write(v)
                except DeviceError as exc:
                    guard.last_v = prev
                    _abort(out, f"AO write failed at sample {k} ({exc})")
                    break
                hdr[H_LAST_U] = v
                # watchdogs
                fe = fe + 1 if abs(x - xdk) > fe_lim else 0
                sat = sat + 1 if guard.clamped else 0
                if x == x_prev:
                    stuck += 1
                    d = abs(v - u_ref)
                    stuck_dev = d if d > stuck_dev else stuck_dev
                else:
                    stuck, u_ref, stuck_dev = 0, v, 0.0
                x_prev = x
                row = data[k % cap]
                row[0], row[1], row[2], row[3], row[4], row[5] = k * dt_s, xdk, x, u, v, ua
                row[6:11] = parts[:5]
                te = pc()
                due = t0 + k * dt_ns if pacer.enabled else ts  # unpaced: no schedule, no lateness
                row[11], row[12], row[13] = (ts - t0) * 1e-9, (ts - due) * 1e-9, (te - ts) * 1e-9
                k += 1
                hdr[H_N] = k
                hdr[H_BEAT] = k
                if fe > plan.fe_n:
                    _abort(out, f"following error |x - x_d| = {abs(x - xdk) * UM_PER_V:.3f} µm above "
                           f"{fe_lim * UM_PER_V:.3f} µm for {fe} samples at sample {k - 1}")
                    break
                if sat > plan.sat_n:
                    _abort(out, f"u held at the envelope limit {v:.3f} V for {sat} samples at sample {k - 1}")
                    break
                if stuck >= plan.stuck_n and stuck_dev > plan.stuck_du_v:
                    _abort(out, f"sensor stuck at {x * UM_PER_V:.4f} µm for {stuck} samples while u moved "
                           f"{stuck_dev:.3f} V (limit {plan.stuck_du_v:.3f} V) at sample {k - 1}")
                    break
                if pacer.enabled and te > due + dt_ns:
                    overruns += 1
                    hdr[H_OVERRUNS] = overruns
                    if k > plan.grace_n:
                        grace_over += 1
                        if grace_over > plan.overrun_budget:
                            _abort(out, f"overrun budget exceeded: {grace_over} overruns after the start-up "
                                   f"grace > {plan.overrun_budget} allowed (cycle {k - 1} ended "
                                   f"{(te - due) / 1e3:.1f} µs after its tick, period {dt_ns / 1e3:.1f} µs)")
                            break
                if k - hdr[H_WRITTEN] >= cap - 1:
                    _abort(out, f"trace writer fell behind by {k - int(hdr[H_WRITTEN])} samples")
                    break
                if stop.signum:
                    break
        except DeviceError as exc:  # pragma: no cover - read/write errors are caught above
            _abort(out, str(exc))
        out.overruns = overruns
    out.samples = k
    if stop.signum and out.status == "completed":
        out.status, out.stop_signal = "interrupted", signal.Signals(stop.signum).name

    # -- ramp out, whatever happened ---------------------------------------------------
    hdr[H_PHASE] = 3
    on_phase("ramp_out")
    ramp_out(dev, guard, ring, Pacer(dt_s, enabled=plan.pace), out)  # no reads: the clock paces
    hdr[H_PHASE] = 4
    return out


def ramp_out(dev, guard: OutputGuard, ring: SharedRing, pacer: Pacer, out: LoopOutcome) -> None:
    """Ramp to the safe voltage through the guard; on a failed write, write the safe value directly."""
    t0 = pacer.start()
    for i, v in enumerate(guard.ramp(guard.safe), start=1):
        pacer.wait(i)
        prev = guard.last_v
        try:
            dev.write_v(v)
        except DeviceError as exc:
            guard.last_v = prev
            out.ramp_failed = f"shutdown ramp failed at {prev:.3f} V ({exc})"
            break
        ring.header[H_LAST_U] = v
        ring.add_ramp((time.perf_counter_ns() - t0) * 1e-9, v, 3)
    if out.ramp_failed:
        out.fault = True
        for _ in range(3):
            try:
                dev.write_v(guard.safe)
            except DeviceError as exc:
                out.notes.append(f"direct safe write failed ({exc})")
                continue
            guard.last_v = guard.safe
            ring.header[H_LAST_U] = guard.safe
            ring.add_ramp((time.perf_counter_ns() - t0) * 1e-9, guard.safe, 3)
            out.notes.append(f"safe value {guard.safe:.3f} V written directly")
            break
        else:
            out.notes.append("COULD NOT DRIVE THE OUTPUT SAFE")
