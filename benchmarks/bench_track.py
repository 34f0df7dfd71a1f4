"""Cost of one real-time control step of ``piezoctl track``: controller, guard and recording.

Times, step by step with the monotonic clock, the same operations the loop of
:mod:`piezoctl.session.loop` does between reading the sensor and the next
tick (controller ``step``, the output guard, the watchdog bookkeeping and the
store into the shared ring), on a recorded sensor trace; and the whole cycle
of the session's own loop (:class:`~piezoctl.session.loop.SessionLoop`, the
mock's timed FIFO and stage included) on the mock's virtual clock, as wall
time per sample.  Prints figures and ends with one JSON line.  Target: p99 < 10 µs.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from piezoctl.config import load_config  # noqa: E402
from piezoctl.controllers.composite import make_controller  # noqa: E402
from piezoctl.devices.guard import OutputGuard, check_limits  # noqa: E402
from piezoctl.devices.mock import MockDevice, MockHardware  # noqa: E402
from piezoctl.io.stream import H_LAST_U, H_N, SharedRing  # noqa: E402
from piezoctl.reference import PeriodicReference  # noqa: E402
from piezoctl.session.control import ControlBlock  # noqa: E402
from piezoctl.session.loop import COLUMNS, LoopPlan, SessionLoop, Stop  # noqa: E402
from piezoctl.session.policy import LatePolicy  # noqa: E402

N = 50_000
CFG = load_config(Path(__file__).resolve().parents[1] / "configs" / "paper.yaml")


def run(with_device: bool) -> np.ndarray:
    cfg, d = CFG, CFG.device
    ref = PeriodicReference.from_config(cfg.reference, 30.0)
    rs = ref.sample(N, cfg.dt_s)
    ctrl = make_controller(cfg.gains["proposed"], cfg.model, cfg.dt_s, ref.period_s)
    guard = OutputGuard(check_limits(d.envelope_v, d.safe_v, d.slew_v_per_s, d.ramp_v_per_s, cfg.dt_s,
                                     d.amplifier_input_v, d.ao_range_v))
    ring = SharedRing(len(COLUMNS))
    hdr, data, cap, parts = ring.header, ring.data, ring.capacity, ctrl.parts
    dev = MockDevice(cfg, (), MockHardware(None))
    dev.open()
    x_meas = rs.x_d + 0.001 * np.random.default_rng(0).standard_normal(N)
    pc = time.perf_counter_ns
    cost = np.empty(N, dtype=np.int64)
    fe = sat = 0
    x_prev = np.nan
    for k in range(N):
        ts = pc()
        x = dev.read_v() if with_device else x_meas[k]
        xdk = rs.x_d[k]
        u = ctrl.step(x, xdk, rs.dx_d[k], rs.ddx_d[k], rs.phase_rad[k])
        v = guard(u)
        ua = dev.write_v(v) if with_device else v
        hdr[H_LAST_U] = v
        fe = fe + 1 if abs(x - xdk) > 1.0 else 0
        sat = sat + 1 if guard.clamped else 0
        x_prev = x  # noqa: F841
        row = data[k % cap]
        row[0], row[1], row[2], row[3], row[4], row[5] = k * 1e-4, xdk, x, u, v, ua
        row[6:11] = parts[:5]
        te = pc()
        row[11], row[12], row[13], row[14] = 0.0, 0.0, (te - ts) * 1e-9, 1.0
        hdr[H_N] = k + 1
        cost[k] = pc() - ts
    return cost[1000:] / 1e3  # µs, after warm-up


def whole_loop() -> float:
    """Wall µs per sample of the session's loop on the virtual-clock mock (ramps excluded by subtraction)."""
    cfg, d = CFG, CFG.device
    ref = PeriodicReference.from_config(cfg.reference, 30.0)
    rs = ref.sample(N, cfg.dt_s)
    ctrl = make_controller(cfg.gains["proposed"], cfg.model, cfg.dt_s, ref.period_s)
    limits = check_limits(d.envelope_v, d.safe_v, d.slew_v_per_s, d.ramp_v_per_s, cfg.dt_s,
                          d.amplifier_input_v, d.ao_range_v)
    x0 = float(rs.x_d[0])
    walls = []
    for n in (N // 10, N):
        plan = LoopPlan(rs.x_d[:n], rs.dx_d[:n], rs.ddx_d[:n], rs.phase_rad[:n], x0 / cfg.model.static_gain, 0,
                        10**9, 1.0, 10**9, 10**9, 1.0, 10**9, LatePolicy.resolve(d, True, cfg.dt_s))
        dev = MockDevice(cfg, (), MockHardware(None))
        dev.open()
        t = time.perf_counter()
        SessionLoop(dev, ctrl, OutputGuard(limits), SharedRing(len(COLUMNS)), ControlBlock(None), plan, cfg.dt_s,
                    Stop()).run()
        walls.append(time.perf_counter() - t)
    return (walls[1] - walls[0]) / (N - N // 10) * 1e6


def main() -> None:
    from piezoctl.session.realtime import acquire_realtime

    print(acquire_realtime(True).line(), "(as the loop process)")
    step = run(False)
    cycle = run(True)
    loop_us = whole_loop()
    out = {
        "step_p50_us": float(np.percentile(step, 50)), "step_p99_us": float(np.percentile(step, 99)),
        "step_max_us": float(step.max()),
        "cycle_with_mock_p50_us": float(np.percentile(cycle, 50)),
        "cycle_with_mock_p99_us": float(np.percentile(cycle, 99)),
        "session_loop_us_per_sample": loop_us,
        "steps": int(step.size), "target_p99_us": 10.0, "cpus": os.cpu_count(),
    }
    print(f"control step (controller + guard + recording): p50 {out['step_p50_us']:.2f} µs, "
          f"p99 {out['step_p99_us']:.2f} µs, max {out['step_max_us']:.1f} µs over {step.size} steps")
    print(f"whole cycle with the mock's read and write:     p50 {out['cycle_with_mock_p50_us']:.2f} µs, "
          f"p99 {out['cycle_with_mock_p99_us']:.2f} µs")
    print(f"the session's loop on the virtual-clock mock: {loop_us:.2f} µs a sample (wall, mean), "
          f"{100e-6 / (loop_us * 1e-6):.1f}x real time at ΔT = 100 µs")
    print(f"target p99 < 10 µs: {'met' if out['step_p99_us'] < 10 else 'MISSED'}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
