"""``piezoctl rtcheck``: will a session at ΔT hold on this machine?  The cyclictest of this tool.

:func:`run_rtcheck` runs the session's own pacer, in a forked process that
makes the same real-time requests as the loop process
(:func:`~piezoctl.session.realtime.acquire_realtime`), for S seconds at ΔT;
each tick it does a cycle's work (the controller step and the output guard,
as the loop does between its read and its write).  It measures the wake-up
latency (when the pacer returned after the tick was due) and counts the
ticks whose work ended after the next tick — those whose output a session
would have missed — and judges them by the hardware late-cycle policy of
the config (:class:`~piezoctl.session.policy.LatePolicy`, strict by
default).  Where a session would not hold, :func:`remedies` says what on
this machine to change.
"""

from __future__ import annotations

import json
import os
import platform
import signal
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from piezoctl.devices.clock import MonotonicClock
from piezoctl.session.policy import LatePolicy
from piezoctl.session.realtime import Pacer, acquire_realtime, loop_cpu, rt_throttle


@dataclass
class RtCheck:
    """What ``rtcheck`` measured.

    Attributes
    ----------
    dt_us : float
        Tick period, µs.
    ticks : int
    cpu : int or None
        The CPU the loop was pinned to.
    granted : str
        The real-time line (granted and refused requests).
    latency_us : dict
        Wake-up latency ``p50``, ``p99``, ``p99.9``, ``max``, µs.
    cycle_us : dict
        A cycle's work ``p50``, ``p99``, ``max``, µs.
    missed : int
        Ticks whose work ended after the next tick (a session misses their output).
    longest_run : int
        Most such ticks in a row.
    policy : str
        The policy the verdict applies.
    broken : str
        The first policy rule broken, or ``""``.
    ok_dt_us : float
        The shortest ΔT (a multiple of 50 µs) at which no tick of this run would have missed.
    remedies : list of str
    """

    dt_us: float
    ticks: int
    cpu: int | None
    granted: str
    latency_us: dict
    cycle_us: dict
    missed: int
    longest_run: int
    policy: str
    broken: str
    ok_dt_us: float
    remedies: list = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """Whether a session at this ΔT holds under the policy."""
        return not self.broken


def _measure(cfg, duration_s: float) -> dict:
    """The timing run itself (in the process that made the real-time requests)."""
    from piezoctl.config import gain_set
    from piezoctl.controllers.composite import make_controller
    from piezoctl.devices.guard import OutputGuard, check_limits
    from piezoctl.reference import PeriodicReference

    d, dt = cfg.device, cfg.dt_s
    ref = PeriodicReference.from_config(cfg.reference, cfg.reference.omega_rad_s[0])
    n = int(round(duration_s / dt))
    rs = ref.sample(min(n, int(round(ref.period_s / dt)) + 1), dt)
    ctrl = make_controller(gain_set(cfg, "proposed"), cfg.model, dt, ref.period_s)
    guard = OutputGuard(check_limits(d.envelope_v, d.safe_v, d.slew_v_per_s, d.ramp_v_per_s, dt,
                                     d.amplifier_input_v, d.ao_range_v))
    ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0)  # compiled before the clock starts
    ctrl.reset()
    rt = acquire_realtime(d.realtime, d.rt_priority, d.cpu)
    clock = MonotonicClock()
    pacer = Pacer(dt, clock)
    wake, end = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    m = rs.x_d.size
    xd, dxd, ddxd, ph = rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad
    t0 = pacer.start(clock.now_ns() + 1_000_000)
    for k in range(n):
        wake[k] = pacer.wait(k)
        j = k % m
        guard(ctrl.step(xd[j], xd[j], dxd[j], ddxd[j], ph[j]))
        end[k] = clock.now_ns()
    due = t0 + np.arange(n, dtype=np.int64) * pacer.dt_ns
    return {"latency_ns": (wake - due).tolist(), "cycle_ns": (end - wake).tolist(),
            "late_ns": (end - due).tolist(), "granted": rt.line()}


def _in_child(cfg, duration_s: float) -> dict:
    """Run :func:`_measure` in a forked process, so that this one keeps its scheduling."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            os.close(r)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            data = json.dumps(_measure(cfg, duration_s)).encode()
            with os.fdopen(w, "wb") as f:
                f.write(data)
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    _, status = os.waitpid(pid, 0)
    if not data:
        raise OSError(f"rtcheck: the timing process ended with status {status} and no result")
    return json.loads(data)


def _pct(a: np.ndarray, qs) -> dict:
    return {name: float(np.percentile(a, q)) / 1e3 for name, q in qs} | {"max": float(a.max()) / 1e3}


def run_rtcheck(cfg, duration_s: float) -> RtCheck:
    """Measure this machine at ``cfg.dt_s`` for ``duration_s`` s and judge it by the hardware policy."""
    return summarize(cfg, _in_child(cfg, duration_s))


def summarize(cfg, raw: dict) -> RtCheck:
    """Judge a timing run: ``raw`` has ``latency_ns``, ``cycle_ns``, ``late_ns`` (end of the tick's work
    after its due time) per tick, and the ``granted`` line."""
    lat, cyc, late = (np.asarray(raw[k], dtype=np.int64) for k in ("latency_ns", "cycle_ns", "late_ns"))
    dt_ns = int(round(cfg.dt_s * 1e9))
    missed_mask = late > dt_ns
    policy = LatePolicy.resolve(cfg.device, simulated=False, dt_s=cfg.dt_s)
    tracker = policy.tracker(late.size)
    broken = ""
    for k in range(late.size):
        why = tracker.sample(k + 1, int(lat[k]), not missed_mask[k], bool(missed_mask[k]), k)
        if why:
            broken = why
            break
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, missed_mask.astype(np.int8), 0])))[::2]
    worst = int(late.max())
    ok_dt_us = float(50 * int(np.ceil(worst / 50_000.0 + 1e-9)))
    res = RtCheck(cfg.dt_s * 1e6, int(late.size), loop_cpu(cfg.device.cpu) if cfg.device.realtime else None,
                  raw["granted"], _pct(lat, (("p50", 50), ("p99", 99), ("p99.9", 99.9))),
                  _pct(cyc, (("p50", 50), ("p99", 99))), int(missed_mask.sum()),
                  int(runs.max()) if runs.size else 0, policy.describe(), broken, ok_dt_us)
    if not res.passed:
        res.remedies = remedies(res)
    return res


def _read(path: str) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return ""


def remedies(res: RtCheck) -> list[str]:
    """Concrete changes to this machine (or the config) that would help, each one line."""
    out = []
    if "SCHED_FIFO" in res.granted.split("; refused")[-1] and "refused" in res.granted:
        out.append("SCHED_FIFO was refused: grant real-time priority and locked memory to the operator "
                   "(/etc/security/limits.d/piezoctl.conf: '@realtime - rtprio 99' and '@realtime - memlock "
                   "unlimited', then log in again), or run with CAP_SYS_NICE")
    if "PREEMPT_RT" not in platform.version() and "PREEMPT RT" not in platform.version():
        out.append(f"the kernel is not PREEMPT_RT ({platform.release()}): install a real-time kernel "
                   "(Debian/Ubuntu: linux-image-rt-amd64 / linux-realtime) and boot it")
    cmdline = _read("/proc/cmdline")
    cpu = res.cpu if res.cpu is not None else "N"
    if "isolcpus" not in cmdline:
        out.append(f"CPU {cpu} is shared with everything else: boot with isolcpus={cpu} nohz_full={cpu} "
                   f"rcu_nocbs={cpu} and keep device.cpu: {cpu}")
    governors = {_read(f"/sys/devices/system/cpu/cpu{i}/cpufreq/scaling_governor") for i in range(os.cpu_count() or 1)}
    governors.discard("")
    if governors and governors != {"performance"}:
        out.append(f"CPU frequency governor {', '.join(sorted(governors))}: set it to performance "
                   "(cpupower frequency-set -g performance)")
    if _read("/sys/devices/system/cpu/smt/active") == "1":
        out.append("SMT (hyper-threading) is on: the loop's sibling thread steals its core; turn it off "
                   "(echo off > /sys/devices/system/cpu/smt/control, or in the BIOS)")
    out.append(f"keep interrupts off CPU {cpu}: stop irqbalance and write a mask without it to "
               "/proc/irq/default_smp_affinity and /proc/irq/*/smp_affinity")
    if "hypervisor" in _read("/proc/cpuinfo"):
        idle = _read("/sys/devices/system/cpu/cpuidle/current_driver") or "unknown"
        out.append(f"this is a virtual machine (cpuidle driver {idle}): a vCPU that sleeps between ticks halts "
                   "and wakes late; run on bare metal, or boot the guest with idle=poll and pin its vCPUs on the "
                   "host (on an idle guest the wake-ups were slower than on a busy one)")
    t = rt_throttle()
    if t is not None and t[0] >= 0 and res.cycle_us["p99"] * 1e3 > 0.9 * res.dt_us * 1e3:
        out.append(f"a cycle takes nearly ΔT: the RT throttle ({t[0]}/{t[1]} µs) would stop the loop for "
                   f"{(t[1] - t[0]) / 1e3:.0f} ms a second")
    if res.ok_dt_us > res.dt_us:
        out.append(f"or a longer ΔT: at dt_s: {res.ok_dt_us * 1e-6:g} ({res.ok_dt_us:.0f} µs) no tick of this run "
                   "would have missed (the gain set must then be checked again: piezoctl check)")
    return out


def as_dict(res: RtCheck) -> dict:
    """Plain dict (JSON line)."""
    return asdict(res) | {"passed": res.passed}
