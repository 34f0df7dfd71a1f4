"""Closed-loop tracking sessions on a device in real time (``piezoctl track``).

A session has two processes:

* the **loop process** (forked) owns the device: it gets SCHED_FIFO, a CPU,
  mlockall and a frozen GC where permitted, and runs
  :class:`piezoctl.session.loop.SessionLoop` on the device's clock; SIGINT,
  SIGTERM and SIGHUP stop it, after which it ramps the output to the safe
  voltage;
* the **supervisor** (the calling process) streams the trace to HDF5 from a
  writer thread, shows the live view, forwards stop signals to the loop
  process, stops the loop (safely) if the writer dies, and, if the loop
  process dies (``kill -9``) or hangs, drives the output safe itself through
  an output-only handle on the device (:meth:`output_channel`).

Nothing is armed before its code is compiled: the controller and the
device's kernels are warmed before the fork, and the supervisor's watchdog
waits for the loop's first heartbeat with a start-up allowance.

Before anything is opened :func:`preflight` refuses an unstable gain set
(:func:`piezoctl.experiment.check.check_gain_set`), a fault latched for this
device (:mod:`piezoctl.session.latch`), output limits out of order or outside
the amplifier's and the card's ranges, a safe voltage outside the envelope,
and a reference outside the stage's travel (plus ``device.travel_margin_um``).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import os
import shutil
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezoctl.config import gain_set
from piezoctl.config.schema import Config
from piezoctl.controllers.composite import make_controller
from piezoctl.devices.base import DeviceError, open_device
from piezoctl.devices.clock import MonotonicClock, VirtualClock
from piezoctl.devices.guard import GuardLimits, OutputGuard, check_limits
from piezoctl.errors import ConfigError, DataError, LimitError, StorageError
from piezoctl.experiment.check import check_gain_set
from piezoctl.io.atomic import atomic_write, check_new_dir, make_dirs
from piezoctl.io.stream import SharedRing, StreamWriter, TraceStream
from piezoctl.reference import PeriodicReference
from piezoctl.session.control import C_LAST_U, C_STOP, STOP_WRITER_FAILED, ControlBlock
from piezoctl.session.latch import LEGACY, describe, latch_path, read_latches, write_latch
from piezoctl.session.loop import COLUMNS, STOP_SIGNALS, LoopOutcome, LoopPlan, SessionLoop, Stop, ramp_out
from piezoctl.session.outcome import close_trace, final_status
from piezoctl.session.policy import LatePolicy
from piezoctl.session.realtime import Pacer, acquire_realtime, loop_cpu
from piezoctl.sim.tracking import TRACE_UNITS, TrackingMetrics
from piezoctl.units import UM_PER_V, um_to_v

UNITS = {**TRACE_UNITS, "u_out": "V", "t_wall": "s", "lateness": "s", "compute": "s", "written": "1"}
LONG_NAMES = {"u_out": "value on the DAC after this sample (the guard's output, or the held value)",
              "t_wall": "when the loop picked the sample up, on the session's clock",
              "lateness": "how long the sample waited before the loop picked it up",
              "compute": "from picking the sample up to the end of its cycle",
              "written": "1: this sample's output reached the DAC; 0: missed (a newer sample was waiting)"}
#: Seconds without a loop heartbeat before the supervisor kills the loop process (hardware clock).
WATCHDOG_S = 2.0
#: The same for a loop on a virtual clock, which only a hang can stop (it never waits).
WATCHDOG_VIRTUAL_S = 30.0
#: Extra allowance before the first heartbeat (real-time set-up, page locking), s.
STARTUP_S = 10.0


@dataclass
class SessionResult:
    """What a session did, for the CLI and the tests.

    Attributes
    ----------
    status : str
        ``completed``, ``aborted: <reason>`` or ``interrupted``.
    exit_code : int
        0 completed, 1 aborted, 3 the shutdown ramp failed (safe value written
        directly), 4 the output could not be driven safe, 128 + signal when interrupted.
    out_dir : Path
    samples, overruns, missed : int
    timing_us : dict
        ``lateness_p50``, ``lateness_p99``, ``lateness_max``, ``compute_p50``, ``compute_p99``, ``compute_max``.
    realtime : str
        Which real-time settings were granted.
    metrics : TrackingMetrics or None
    notes : list of str
    pid : int
        The loop process.
    policy : str
        The late-cycle policy, one line.
    """

    status: str
    exit_code: int
    out_dir: Path
    samples: int = 0
    overruns: int = 0
    missed: int = 0
    timing_us: dict = field(default_factory=dict)
    realtime: str = ""
    metrics: TrackingMetrics | None = None
    notes: list = field(default_factory=list)
    pid: int = 0
    policy: str = ""


@dataclass
class _Session:
    """What a session is built from, before the fork."""

    cfg: Config
    dev: Any
    limits: GuardLimits
    ref: PeriodicReference
    u_start: float
    ctrl: Any
    plan: LoopPlan
    controller: str
    omega_rad_s: float
    feedforward: str
    out_dir: Path = Path()


def preflight(cfg: Config, controller: str, omega_rad_s: float, duration_s: float,
              dev) -> tuple[GuardLimits, PeriodicReference, float]:
    """Every check that needs no hardware; returns the guard limits, the reference and u at its start.

    ``dev`` (a :class:`~piezoctl.devices.base.SessionDevice`, not opened) gives the
    latch to check (its ``name``) and the card's AO range.

    Raises
    ------
    ConfigError, LimitError
        One line naming the value, the limit and the unit (or the latch that refused it).
    """
    gc = check_gain_set(cfg, controller)
    if not gc.ok:
        raise LimitError(f"gain set {controller} is unstable at ΔT = {cfg.dt_s:g} s: spectral radius "
                         f"{gc.spectral_radius:.3f} (nominal model), {gc.spectral_radius_true_plant:.3f} "
                         "(stage's plant), limit < 1; refused before touching the device (see `piezoctl check`)")
    name, latches = dev.name, read_latches(cfg)
    held_by = name if name in latches else LEGACY if LEGACY in latches else None
    if held_by is not None:
        raise LimitError(f"a fault is latched for {describe(held_by, latches[held_by])}; inspect it, then "
                         f"`piezoctl reset --device {name}` or `piezoctl track --reset-fault` "
                         f"(latch file {latch_path(cfg)})")
    if not 0 < duration_s <= 600:
        raise ConfigError(f"duration = {duration_s:g} s outside 0 s < duration <= 600 s")
    d = cfg.device
    limits = check_limits(d.envelope_v, d.safe_v, d.slew_v_per_s, d.ramp_v_per_s, cfg.dt_s,
                          d.amplifier_input_v, dev.ao_range_v)
    ref = PeriodicReference.from_config(cfg.reference, omega_rad_s)
    ref.check_travel(cfg.stage.travel_um, d.travel_margin_um)
    x0 = float(ref.sample(1, cfg.dt_s).x_d[0])
    u_start = x0 / cfg.model.static_gain
    if not limits.lo_v <= u_start <= limits.hi_v:
        raise LimitError(f"the reference starts at {x0 * UM_PER_V:.2f} µm, which needs u = {u_start:.2f} V, "
                         f"outside the envelope {limits.lo_v:.2f} V <= u <= {limits.hi_v:.2f} V")
    return limits, ref, u_start


def _prepare(cfg: Config, controller: str, omega_rad_s: float, duration_s: float, dev, hysteresis,
             ctrl, feedforward: str) -> _Session:
    """Preflight, the controller (warmed: compiled before anything is armed) and the loop's plan."""
    limits, ref, u_start = preflight(cfg, controller, omega_rad_s, duration_s, dev)
    d, dt = cfg.device, cfg.dt_s
    if not d.pace and not dev.capabilities.simulated:
        raise LimitError(f"device.pace = false on {dev.name}: an unpaced loop would drive hardware at an unknown "
                         "rate; allowed: true (false only for simulated devices)")
    if ctrl is None:  # the same gain-set resolver as simulate; the envelope is the PID's anti-windup limit
        ctrl = make_controller(gain_set(cfg, controller), cfg.model, dt, ref.period_s, hysteresis,
                               (limits.lo_v, limits.hi_v))
    ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0)  # compile before the loop
    ctrl.reset()
    n = int(round(duration_s / dt))
    rs = ref.sample(n, dt)
    policy = LatePolicy.resolve(d, dev.capabilities.simulated, dt)
    plan = LoopPlan(rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad, u_start, settle_n=int(round(d.settle_s / dt)),
                    fe_n=int(round(d.following_error_s / dt)), fe_limit_v=um_to_v(d.following_error_um),
                    sat_n=int(round(d.saturation_s / dt)), stuck_n=d.stuck_samples, stuck_du_v=d.stuck_du_v,
                    timeout_ns=int(d.read_timeout_s * 1e9), policy=policy, pace=d.pace)
    return _Session(cfg, dev, limits, ref, u_start, ctrl, plan, controller, float(omega_rad_s), feedforward)


#: Room kept free beyond a session's own estimate, bytes.
_DISK_HEADROOM_BYTES = 16 << 20


def _new_folder(out_dir: Path, samples: int) -> Path:
    """Create ``--out`` (new or empty); a file in the way, a read-only disk or too little room is one line.

    The session's journal and its traces.h5 each hold every sample of every column
    (8 bytes each); a disk without room for both is refused before anything is
    written, since HDF5 cannot fail cleanly once its disk is full.
    """
    out_dir = Path(out_dir)
    check_new_dir(out_dir)
    existed = out_dir.exists()
    make_dirs(out_dir)  # a read-only disk says so here, before the room is measured
    need = 2 * samples * len(COLUMNS) * 8 + _DISK_HEADROOM_BYTES
    try:
        free = shutil.disk_usage(out_dir).free
    except OSError:
        free = need  # cannot tell: let the writes themselves report
    if free < need:
        if not existed:
            out_dir.rmdir()  # still empty: nothing of this session is left behind
        raise StorageError(f"cannot write {out_dir}: this session needs up to {need / 1e6:.0f} MB and its disk has "
                           f"{free / 1e6:.0f} MB free; nothing was written")
    return out_dir


class _Recorder:
    """The trace file, the shared ring, the control block and the writer thread of one session."""

    def __init__(self, s: _Session, config_yaml: str):
        cfg, dev, limits, d = s.cfg, s.dev, s.limits, s.cfg.device
        self.names = ["t", "x_d", "x", "e", "u", "u_out", "u_applied", *s.ctrl.part_names,
                      "t_wall", "lateness", "compute", "written"]
        p = s.plan.policy
        caps = dev.capabilities
        attrs = {"controller": s.controller, "omega_rad_s": s.omega_rad_s, "duration_s": s.plan.x_d.size * cfg.dt_s,
                 "dt_s": cfg.dt_s, "period_s": s.ref.period_s, "device": dev.identity, "device_name": dev.name,
                 "device_simulated": caps.simulated, "device_paced": caps.paced,
                 "device_latency_samples": caps.latency_samples, "clock": repr(dev.clock),
                 "feedforward": s.feedforward, "envelope_v": [limits.lo_v, limits.hi_v], "safe_v": limits.safe_v,
                 "slew_v_per_s": d.slew_v_per_s, "ramp_v_per_s": d.ramp_v_per_s, "u_start_v": s.u_start,
                 "max_stall_ms": p.max_stall_ms, "max_consecutive_missed": p.max_consecutive_missed,
                 "max_missed_fraction": p.max_missed_fraction, "late_policy": p.describe()}
        self.stream = TraceStream(s.out_dir / "traces.h5", f"{s.controller}_w{s.omega_rad_s:g}",
                                  [(k, UNITS[k]) for k in self.names], attrs, config_yaml)
        for k, text in LONG_NAMES.items():
            self.stream.ds[k].attrs["long_name"] = text
        self.ring = SharedRing(len(COLUMNS))
        self.ctl = ControlBlock()
        self.ctl.reset()
        self.col = {k: i for i, k in enumerate(COLUMNS)}
        self.writer = StreamWriter(self.ring, self.stream, self.convert)

    def convert(self, rows: np.ndarray) -> dict:
        """Ring rows → trace columns (positions in µm)."""
        b = {k: rows[:, self.col[k]] for k in self.names if k in self.col}
        b["x_d"], b["x"] = b["x_d"] * UM_PER_V, b["x"] * UM_PER_V
        b["e"] = b["x"] - b["x_d"]
        return b


def _set_pdeathsig() -> None:
    """Have the kernel send SIGTERM to this (loop) process when the supervisor dies."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)


def _child(s: _Session, rec: _Recorder, w_fd: int) -> int:
    """Body of the loop process; returns its exit status."""
    with contextlib.suppress(OSError, ValueError, RuntimeError):  # the file is the supervisor's alone:
        os.close(rec.stream.f.id.get_vfd_handle())  # never flushed from here, nor locked after it died
    stop = Stop()
    stop.install()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    _set_pdeathsig()
    d, dev = s.cfg.device, s.dev
    rt = acquire_realtime(d.realtime, d.rt_priority, d.cpu)
    guard = OutputGuard(s.limits, dac=s.dev.ao_codes)  # in the codes the card receives
    try:
        out = SessionLoop(dev, s.ctrl, guard, rec.ring, rec.ctl, s.plan, s.cfg.dt_s, stop).run()
    except BaseException as exc:  # a bug: still leave the output safe
        out = LoopOutcome()
        out.abort(f"internal error in the loop ({type(exc).__name__}: {exc})")
        ramp_out(dev, guard, rec.ring, rec.ctl, Pacer(s.cfg.dt_s, dev.clock), out)
    if out.fault:
        try:
            write_latch(s.cfg, dev.name, out.status + (f"; {out.ramp_failed}" if out.ramp_failed else ""), s.out_dir)
        except (OSError, ConfigError) as exc:
            out.notes.append(f"could not latch the fault ({exc})")
    msg = json.dumps({"status": out.status, "samples": out.samples, "overruns": out.overruns, "missed": out.missed,
                      "stop_signal": out.stop_signal, "ramp_failed": out.ramp_failed, "unsafe": out.unsafe,
                      "notes": out.notes, "realtime": rt.line()}).encode()
    os.write(w_fd, msg)
    os.close(w_fd)
    with contextlib.suppress(DeviceError):
        dev.close()
    return 0


def _fork_loop(s: _Session, rec: _Recorder) -> tuple[int, int]:
    """Start the loop process; return its pid and the read end of its report pipe."""
    r_fd, w_fd = os.pipe()
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    pid = os.fork()
    if pid == 0:  # the loop process
        code = 1
        try:
            os.close(r_fd)
            code = _child(s, rec, w_fd)
        finally:
            os._exit(code)
    os.close(w_fd)
    return pid, r_fd


def _supervise_safe(s: _Session, ctl: ControlBlock, ring: SharedRing) -> tuple[str, str, bool]:
    """Drive the output safe from this process after the loop process died.

    Returns what happened, why the ramp failed (``""`` if it did not) and whether the output is unsafe.
    """
    limits, dev = s.limits, s.dev
    last = float(ctl.slots[C_LAST_U])
    guard = OutputGuard(limits, last_v=last if math.isfinite(last) else limits.safe_v, dac=dev.ao_codes)
    try:
        ch = dev.output_channel()
    except DeviceError as exc:
        if dev.capabilities.simulated:
            return f"nothing to drive safe ({exc})", "", False
        return f"SUPERVISOR COULD NOT OPEN THE OUTPUT ({exc})", f"no output handle ({exc})", True
    pacer = Pacer(s.cfg.dt_s, VirtualClock() if dev.clock.virtual else MonotonicClock())
    pacer.start()
    try:
        for i, v in enumerate(guard.ramp(limits.safe_v), start=1):
            pacer.wait(i)
            ch.write_v(v)
            ring.add_ramp(float("nan"), v, 3)
        return f"supervisor ramped the output from {last:.3f} V to the safe {limits.safe_v:.3f} V", "", False
    except DeviceError as exc:
        try:
            ch.write_v(limits.safe_v)
            return (f"supervisor ramp failed ({exc}); safe value written directly",
                    f"supervisor ramp failed ({exc})", False)
        except DeviceError as exc2:
            return f"SUPERVISOR COULD NOT DRIVE THE OUTPUT SAFE ({exc2})", f"supervisor ramp failed ({exc})", True
    finally:
        ch.close()


class _Signals:
    """Forward stop signals to the loop process; remember the first."""

    def __init__(self, pid: int):
        self.pid, self.signum, self.at = pid, 0, 0.0
        self.old = {sig: signal.signal(sig, self) for sig in STOP_SIGNALS}
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)

    def __call__(self, signum, frame):
        if not self.signum:
            self.signum, self.at = signum, time.monotonic()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signum)

    def restore(self) -> None:
        """Put the previous handlers back (only once the file is closed)."""
        for sig, h in self.old.items():
            signal.signal(sig, h)


def _wait_for_loop(s: _Session, rec: _Recorder, pid: int, sigs: _Signals, view) -> tuple[int, str]:
    """Poll the loop process until it ends: heartbeat watchdog, writer death, live view.

    Returns its wait status and why it was killed (``""`` if it was not).
    """
    d, limits, ctl = s.cfg.device, s.limits, rec.ctl
    limit_s = WATCHDOG_VIRTUAL_S if s.dev.clock.virtual else WATCHDOG_S
    ramp_s = (limits.hi_v - limits.lo_v) / d.ramp_v_per_s + 2.0
    beat, beat_t, killed, shown = -1, time.monotonic(), "", 0.0
    while True:
        try:
            done, wstatus = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            done, wstatus = pid, 0
        if done:
            return wstatus, killed
        now = time.monotonic()
        if ctl.beat != beat:
            beat, beat_t = ctl.beat, now
        allowance = limit_s + (STARTUP_S if beat <= 0 else 0.0)
        if not killed and (now - beat_t > allowance or (sigs.signum and now - sigs.at > ramp_s + allowance)):
            killed = "loop process stopped responding; killed by the supervisor"
            os.kill(pid, signal.SIGKILL)
        if rec.writer.error is not None and not ctl.slots[C_STOP]:
            ctl.slots[C_STOP] = STOP_WRITER_FAILED  # the loop aborts and ramps safe
        if view is not None and now - shown >= view.period_s:
            shown = now
            view.update(rec, s)
        time.sleep(0.01)


def _read_report(r_fd: int) -> dict | None:
    chunks = []
    while True:
        b = os.read(r_fd, 65536)
        if not b:
            break
        chunks.append(b)
    os.close(r_fd)
    try:
        return json.loads(b"".join(chunks)) if chunks else None
    except ValueError:
        return None


def _died_report(s: _Session, rec: _Recorder, wstatus: int, killed: str) -> dict:
    """The report when the loop process died without one: drive the output safe from here."""
    why = killed or (f"loop process died ({signal.Signals(os.WTERMSIG(wstatus)).name})"
                     if os.WIFSIGNALED(wstatus) else f"loop process exited with {os.waitstatus_to_exitcode(wstatus)}")
    safing, ramp_failed, unsafe = _supervise_safe(s, rec.ctl, rec.ring)
    report: dict[str, Any] = {"status": f"aborted: {why}; {safing}", "samples": int(rec.stream.n),
                              "overruns": 0, "missed": 0,
                              "stop_signal": "", "ramp_failed": ramp_failed, "unsafe": unsafe,
                              "notes": [safing], "realtime": "unknown (loop process died)"}
    try:
        write_latch(s.cfg, s.dev.name, report["status"], s.out_dir)
    except (OSError, ConfigError) as exc:
        report["notes"].append(f"could not latch the fault ({exc})")
    return report


def run_track(cfg: Config, config_yaml: str, controller: str, omega_rad_s: float, duration_s: float,
              out_dir: Path, *, device="sim", hysteresis=None, feedforward_origin: str = "none",
              ctrl=None, echo=print, view=None) -> SessionResult:
    """Run one tracking session; see the module docstring.

    Parameters
    ----------
    cfg : Config
    config_yaml : str
        Resolved config, stored with the run.
    controller : str
        Gain set name (``pid`` included, as for ``simulate``).
    omega_rad_s, duration_s : float
        Reference angular velocity (rad/s) and session length (s).
    out_dir : Path
        Run folder (new or empty): ``config.yaml`` and ``traces.h5``.
    device : str or device object
        ``sim``, ``mock``, ``mock:realtime``, ``comedi:/dev/comedi0``, or a device built by the caller (tests).
    hysteresis : StaticHysteresis, optional
        Feedforward table.
    ctrl : object, optional
        A controller with ``reset``/``step``/``parts``/``part_names`` (tests); default from the gain set.
    echo : callable
        Prints progress lines.
    view : LiveView, optional
        Shown by the supervisor while the loop runs (:mod:`piezoctl.session.live`).
    """
    dev = open_device(device, cfg) if isinstance(device, str) else device
    s = _prepare(cfg, controller, omega_rad_s, duration_s, dev, hysteresis, ctrl, feedforward_origin)
    dev.open()  # DeviceError: one line, nothing written yet; kernels are compiled here
    s.out_dir = _new_folder(out_dir, s.plan.x_d.size)
    atomic_write(s.out_dir / "config.yaml", config_yaml)
    rec = _Recorder(s, config_yaml)
    pid, r_fd = _fork_loop(s, rec)
    sigs = _Signals(pid)
    cpu = loop_cpu(cfg.device.cpu) if cfg.device.realtime else None
    try:
        others = set(os.sched_getaffinity(0)) - {cpu}
        if cpu is not None and others:
            os.sched_setaffinity(0, others)
    except OSError:
        pass
    rec.writer.start()
    echo(f"session: loop process pid {pid} on {dev.identity}; trace {s.out_dir / 'traces.h5'}")
    echo(s.plan.policy.describe())
    wstatus, killed = _wait_for_loop(s, rec, pid, sigs, view)
    if view is not None:
        view.close()
    report = _read_report(r_fd) or _died_report(s, rec, wstatus, killed)
    writer_error = ""
    try:
        rec.writer.finish()
    except DataError as exc:
        writer_error = str(exc)
    status, code = final_status(report, writer_error)
    notes: list[str] = []
    timing, metrics = close_trace(s, rec, report, status, notes)
    sigs.restore()  # only now: a late signal must not cut the file's close short
    return SessionResult(status, code, s.out_dir, int(rec.stream.n), int(report["overruns"]),
                         int(report["missed"]), timing, report["realtime"], metrics,
                         report["notes"] + notes, pid, s.plan.policy.describe())
