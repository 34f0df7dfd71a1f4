"""Closed-loop tracking sessions on a device in real time (``piezoctl track``).

A session has two processes:

* the **loop process** (forked) owns the device: it gets SCHED_FIFO, a CPU,
  mlockall and a frozen GC where permitted, and runs
  :func:`piezoctl.session.loop.run_loop`; SIGINT, SIGTERM and SIGHUP
  stop it, after which it ramps the output to the safe voltage;
* the **supervisor** (the calling process) streams the trace to HDF5 from a
  writer thread, forwards stop signals to the loop process and, if that
  process dies (``kill -9``) or hangs, drives the output safe itself through
  an output-only handle on the device (:meth:`output_channel`).

Before anything is opened :func:`preflight` refuses an unstable gain set
(:func:`piezoctl.experiment.check.check_gain_set`), a latched fault, output
limits out of order or outside the amplifier's and the card's ranges, a safe
voltage outside the envelope, and a reference outside the stage's travel
(plus ``device.travel_margin_um``).  A fault latches in a file
(:func:`latch_path`) until :func:`reset_fault`.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from piezoctl.config.schema import Config
from piezoctl.controllers.composite import make_controller
from piezoctl.devices.base import DeviceError, open_device
from piezoctl.devices.guard import GuardLimits, OutputGuard, check_limits
from piezoctl.errors import ConfigError, LimitError
from piezoctl.experiment.check import check_gain_set
from piezoctl.io.atomic import atomic_write, check_new_dir, make_dirs
from piezoctl.io.stream import H_BEAT, H_LAST_U, H_RAMP_N, SharedRing, StreamWriter, TraceStream, mark_status
from piezoctl.reference import PeriodicReference
from piezoctl.session.loop import COLUMNS, STOP_SIGNALS, LoopOutcome, LoopPlan, Stop, ramp_out, run_loop
from piezoctl.session.realtime import Pacer, acquire_realtime, loop_cpu
from piezoctl.sim.tracking import TRACE_UNITS, TrackingMetrics
from piezoctl.units import UM_PER_V, um_to_v

UNITS = {**TRACE_UNITS, "u_out": "V", "t_wall": "s", "lateness": "s", "compute": "s"}
#: Seconds without a loop heartbeat before the supervisor kills the loop process.
WATCHDOG_S = 2.0


@dataclass
class SessionResult:
    """What a session did, for the CLI and the tests.

    Attributes
    ----------
    status : str
        ``completed``, ``aborted: <reason>`` or ``interrupted``.
    exit_code : int
        0 completed, 1 aborted, 3 the shutdown ramp failed, 4 the output could
        not be driven safe, 128 + signal when interrupted.
    out_dir : Path
    samples, overruns : int
    timing_us : dict
        ``lateness_p50``, ``lateness_p99``, ``lateness_max``, ``compute_p50``, ``compute_p99``, ``compute_max``.
    realtime : str
        Which real-time settings were granted.
    metrics : TrackingMetrics or None
    notes : list of str
    pid : int
        The loop process.
    """

    status: str
    exit_code: int
    out_dir: Path
    samples: int = 0
    overruns: int = 0
    timing_us: dict = field(default_factory=dict)
    realtime: str = ""
    metrics: TrackingMetrics | None = None
    notes: list = field(default_factory=list)
    pid: int = 0


def latch_path(cfg: Config) -> Path:
    """The fault-latch file: ``device.fault_latch``, ``$PIEZOCTL_STATE_DIR/fault.latch`` or
    ``~/.local/state/piezoctl/fault.latch``."""
    if cfg.device.fault_latch:
        return Path(cfg.device.fault_latch).expanduser()
    base = os.environ.get("PIEZOCTL_STATE_DIR") or str(Path.home() / ".local" / "state" / "piezoctl")
    return Path(base) / "fault.latch"


def read_latch(cfg: Config) -> dict | None:
    """The latched fault, or None."""
    p = latch_path(cfg)
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {"reason": "unreadable latch file", "time_utc": "?", "run": "?"}


def write_latch(cfg: Config, reason: str, run: Path) -> None:
    """Latch a fault (best effort: a latch that cannot be written is reported, not raised)."""
    p = latch_path(cfg)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({"reason": reason, "run": str(run),
                             "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}))


def reset_fault(cfg: Config) -> dict | None:
    """Clear the latched fault; return what was latched (None if nothing)."""
    fault = read_latch(cfg)
    latch_path(cfg).unlink(missing_ok=True)
    return fault


def preflight(cfg: Config, controller: str, omega_rad_s: float, duration_s: float,
              ao_range_v=None) -> tuple[GuardLimits, PeriodicReference, float]:
    """Every check that needs no hardware; returns the guard limits, the reference and u at its start.

    Raises
    ------
    ConfigError, LimitError
        One line naming the value, the limit and the unit.
    """
    gc = check_gain_set(cfg, controller)
    if not gc.ok:
        raise LimitError(f"gain set {controller} is unstable at ΔT = {cfg.dt_s:g} s: spectral radius "
                         f"{gc.spectral_radius:.3f} (nominal model), {gc.spectral_radius_true_plant:.3f} "
                         "(stage's plant), limit < 1; refused before touching the device (see `piezoctl check`)")
    fault = read_latch(cfg)
    if fault is not None:
        raise LimitError(f"a fault is latched since {fault.get('time_utc')}: {fault.get('reason')} "
                         f"(run {fault.get('run')}); inspect it, then `piezoctl reset` or "
                         f"`piezoctl track --reset-fault` (latch {latch_path(cfg)})")
    if not 0 < duration_s <= 600:
        raise ConfigError(f"duration = {duration_s:g} s outside 0 s < duration <= 600 s")
    d = cfg.device
    limits = check_limits(d.envelope_v, d.safe_v, d.slew_v_per_s, d.ramp_v_per_s, cfg.dt_s,
                          d.amplifier_input_v, ao_range_v or d.ao_range_v)
    ref = PeriodicReference.from_config(cfg.reference, omega_rad_s)
    ref.check_travel(cfg.stage.travel_um, d.travel_margin_um)
    x0 = float(ref.sample(1, cfg.dt_s).x_d[0])
    u_start = x0 / cfg.model.static_gain
    if not limits.lo_v <= u_start <= limits.hi_v:
        raise LimitError(f"the reference starts at {x0 * UM_PER_V:.2f} µm, which needs u = {u_start:.2f} V, "
                         f"outside the envelope {limits.lo_v:.2f} V <= u <= {limits.hi_v:.2f} V")
    return limits, ref, u_start


def _new_folder(out_dir: Path) -> Path:
    """Create ``--out`` (new or empty); a file in the way or a read-only disk is one line."""
    out_dir = Path(out_dir)
    check_new_dir(out_dir)
    make_dirs(out_dir)
    return out_dir


def _set_pdeathsig() -> None:
    """Have the kernel send SIGTERM to this (loop) process when the supervisor dies."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _child(dev, ctrl, guard, ring, plan, cfg, w_fd, run_dir) -> int:
    """Body of the loop process; returns its exit status."""
    stop = Stop()
    stop.install()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    _set_pdeathsig()
    d = cfg.device
    rt = acquire_realtime(d.realtime, d.rt_priority, d.cpu)
    try:
        out = run_loop(dev, ctrl, guard, ring, plan, cfg.dt_s, stop)
    except BaseException as exc:  # a bug: still leave the output safe
        out = LoopOutcome(status=f"aborted: internal error in the loop ({type(exc).__name__}: {exc})", fault=True)
        ramp_out(dev, guard, ring, Pacer(cfg.dt_s, plan.pace), out)
    if out.fault:
        try:
            write_latch(cfg, out.status + (f"; {out.ramp_failed}" if out.ramp_failed else ""), run_dir)
        except OSError as exc:
            out.notes.append(f"could not latch the fault ({exc})")
    msg = json.dumps({"status": out.status, "samples": out.samples, "overruns": out.overruns,
                      "stop_signal": out.stop_signal, "ramp_failed": out.ramp_failed, "notes": out.notes,
                      "realtime": rt.line()}).encode()
    os.write(w_fd, msg)
    os.close(w_fd)
    try:
        dev.close()
    except DeviceError:
        pass
    return 0


def _supervise_safe(dev, limits: GuardLimits, ring: SharedRing, dt_s: float) -> str:
    """Drive the output safe from another process after the loop process died."""
    last = float(ring.header[H_LAST_U])
    guard = OutputGuard(limits, last_v=last if math.isfinite(last) else limits.safe_v, dac=dev.ao_codes)
    if not hasattr(dev, "output_channel"):
        return f"{dev.identity} has no output to drive safe"
    ch = dev.output_channel()
    try:
        for v in guard.ramp(limits.safe_v):
            ch.write_v(v)
            ring.add_ramp(float("nan"), v, 3)
            time.sleep(dt_s)
        return f"supervisor ramped the output from {last:.3f} V to the safe {limits.safe_v:.3f} V"
    except DeviceError as exc:
        try:
            ch.write_v(limits.safe_v)
            return f"supervisor ramp failed ({exc}); safe value written directly"
        except DeviceError as exc2:
            return f"SUPERVISOR COULD NOT DRIVE THE OUTPUT SAFE ({exc2})"
    finally:
        ch.close()


def run_track(cfg: Config, config_yaml: str, controller: str, omega_rad_s: float, duration_s: float,
              out_dir: Path, *, device="sim", hysteresis=None, feedforward_origin: str = "none",
              ctrl=None, echo=print, overrun_budget: int | None = None) -> SessionResult:
    """Run one tracking session; see the module docstring.

    Parameters
    ----------
    cfg : Config
    config_yaml : str
        Resolved config, stored with the run.
    controller : str
        Gain set name.
    omega_rad_s, duration_s : float
        Reference angular velocity (rad/s) and session length (s).
    out_dir : Path
        Run folder (new or empty): ``config.yaml`` and ``traces.h5``.
    device : str or device object
        ``sim``, ``mock``, ``comedi:/dev/comedi0``, or a device built by the caller (tests).
    hysteresis : StaticHysteresis, optional
        Feedforward table.
    ctrl : object, optional
        A controller with ``reset``/``step``/``parts``/``part_names`` (tests); default from the gain set.
    echo : callable
        Prints progress lines.
    overrun_budget : int, optional
        Overrides ``device.overrun_budget``.
    """
    dev = open_device(device, cfg) if isinstance(device, str) else device
    limits, ref, u_start = preflight(cfg, controller, omega_rad_s, duration_s, getattr(dev, "ao_range_v", None))
    d, dt = cfg.device, cfg.dt_s
    if ctrl is None:
        ctrl = make_controller(cfg.gains[controller], cfg.model, dt, ref.period_s, hysteresis)
    ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0)  # compile before the loop
    ctrl.reset()
    n = int(round(duration_s / dt))
    rs = ref.sample(n, dt)
    paced = d.pace and not str(getattr(dev, "identity", "")).startswith("sim")
    plan = LoopPlan(rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad, u_start,
                    settle_n=int(round(d.settle_s / dt)), grace_n=int(round(d.grace_s / dt)),
                    fe_n=int(round(d.following_error_s / dt)), fe_limit_v=um_to_v(d.following_error_um),
                    sat_n=int(round(d.saturation_s / dt)), stuck_n=d.stuck_samples, stuck_du_v=d.stuck_du_v,
                    timeout_ns=int(d.read_timeout_s * 1e9),
                    overrun_budget=d.overrun_budget if overrun_budget is None else int(overrun_budget),
                    pace=paced)
    guard = OutputGuard(limits, dac=dev.ao_codes)  # in the codes the card receives
    dev.open()  # DeviceError: one line, nothing written yet
    out_dir = _new_folder(out_dir)
    atomic_write(out_dir / "config.yaml", config_yaml)
    names = ["t", "x_d", "x", "e", "u", "u_out", "u_applied", *ctrl.part_names, "t_wall", "lateness", "compute"]
    attrs = {"controller": controller, "omega_rad_s": float(omega_rad_s), "duration_s": n * dt, "dt_s": dt,
             "period_s": ref.period_s, "device": dev.identity, "feedforward": feedforward_origin,
             "envelope_v": [limits.lo_v, limits.hi_v], "safe_v": limits.safe_v,
             "slew_v_per_s": d.slew_v_per_s, "ramp_v_per_s": d.ramp_v_per_s, "u_start_v": u_start}
    stream = TraceStream(out_dir / "traces.h5", f"{controller}_w{omega_rad_s:g}",
                         [(k, UNITS[k]) for k in names], attrs, config_yaml)
    ring = SharedRing(len(COLUMNS))
    col = {k: i for i, k in enumerate(COLUMNS)}

    def convert(rows):
        b = {k: rows[:, col[k]] for k in names if k in col}
        b["x_d"], b["x"] = b["x_d"] * UM_PER_V, b["x"] * UM_PER_V
        b["e"] = b["x"] - b["x_d"]
        return b

    r_fd, w_fd = os.pipe()
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    pid = os.fork()
    if pid == 0:  # the loop process
        code = 1
        try:
            os.close(r_fd)
            code = _child(dev, ctrl, guard, ring, plan, cfg, w_fd, out_dir)
        finally:
            os._exit(code)
    os.close(w_fd)
    got = {"signum": 0, "at": 0.0}

    def forward(signum, frame):
        if not got["signum"]:
            got["signum"], got["at"] = signum, time.monotonic()
        try:
            os.kill(pid, signum)
        except ProcessLookupError:
            pass

    old = {s: signal.signal(s, forward) for s in STOP_SIGNALS}
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    cpu = loop_cpu(d.cpu) if d.realtime else None
    try:
        others = set(os.sched_getaffinity(0)) - {cpu}
        if cpu is not None and others:
            os.sched_setaffinity(0, others)
    except OSError:
        pass
    writer = StreamWriter(ring, stream, convert)
    writer.start()
    echo(f"session: loop process pid {pid} on {dev.identity}; trace {out_dir / 'traces.h5'}")
    notes: list[str] = []
    beat, beat_t, killed = -1.0, time.monotonic(), ""
    ramp_s = (limits.hi_v - limits.lo_v) / d.ramp_v_per_s + 2.0
    while True:
        try:
            done, wstatus = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            done, wstatus = pid, 0
        if done:
            break
        now = time.monotonic()
        if ring.header[H_BEAT] != beat:
            beat, beat_t = float(ring.header[H_BEAT]), now
        if not killed and (now - beat_t > WATCHDOG_S or (got["signum"] and now - got["at"] > ramp_s + WATCHDOG_S)):
            killed = "loop process stopped responding; killed by the supervisor"
            os.kill(pid, signal.SIGKILL)
        time.sleep(0.01)
    chunks = []
    while True:
        b = os.read(r_fd, 65536)
        if not b:
            break
        chunks.append(b)
    os.close(r_fd)
    report = json.loads(b"".join(chunks)) if chunks else None
    if report is None:
        why = killed or (f"loop process died ({signal.Signals(os.WTERMSIG(wstatus)).name})"
                         if os.WIFSIGNALED(wstatus) else f"loop process exited with {os.waitstatus_to_exitcode(wstatus)}")
        safing = _supervise_safe(dev, limits, ring, dt)
        report = {"status": f"aborted: {why}; {safing}", "samples": int(stream.n), "overruns": 0,
                  "stop_signal": "", "ramp_failed": "" if "ramp" not in safing or "ramped" in safing else safing,
                  "notes": [safing], "realtime": "unknown (loop process died)"}
        try:
            write_latch(cfg, report["status"], out_dir)
        except OSError as exc:
            notes.append(f"could not latch the fault ({exc})")
    writer.finish()
    ramp = ring.ramp[: int(ring.header[H_RAMP_N])]
    if ramp.size:
        stream.write_extra("ramp_in_u", ramp[ramp[:, 2] == 1, 1], "V", "start-up ramp and settle hold outputs")
        stream.write_extra("ramp_out_u", ramp[ramp[:, 2] == 3, 1], "V", "shutdown ramp outputs")
    status = report["status"]
    timing, metrics = {}, None
    if stream.n:
        lat, comp = stream.ds["lateness"][()] * 1e6, stream.ds["compute"][()] * 1e6
        for name, a in (("lateness", lat), ("compute", comp)):
            timing.update({f"{name}_p50": float(np.percentile(a, 50)), f"{name}_p99": float(np.percentile(a, 99)),
                           f"{name}_max": float(a.max())})
        metrics = TrackingMetrics.compute(stream.ds["e"][()], stream.ds["u"][()], ref.period_s / dt)
    final = {"samples": stream.n, "overruns": report["overruns"], "realtime": report["realtime"],
             "stop_signal": report["stop_signal"], "reason": status, **{f"{k}_us": v for k, v in timing.items()}}
    if metrics is not None:
        final.update({"mae_um": metrics.mae_um, "max_abs_e_um": metrics.max_abs_e_um})
    stream.close(final)
    mark_status(out_dir / "traces.h5", status)
    for s, h in old.items():  # only now: a late signal must not cut the file's close short
        signal.signal(s, h)
    notes += report["notes"]
    if status == "completed":
        code = 0
    elif status == "interrupted":
        code = 128 + int(signal.Signals[report["stop_signal"]])
    else:
        code = 1
    if report["ramp_failed"]:
        code = 4 if any("COULD NOT" in n for n in notes) else 3
    return SessionResult(status, code, out_dir, int(stream.n), int(report["overruns"]), timing,
                         report["realtime"], metrics, notes, pid)
