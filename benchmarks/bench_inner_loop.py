"""Benchmark of the inner loop: piezoctl's fused loop against a python-control route.

Measures, in one process (``make bench``):

1. piezoctl: a 5-s run (50 000 steps at 1e-4 s) of the proposed controller on
   the default virtual stage at 50 rad/s, noise included, through
   :func:`~piezoctl.sim.tracking.run_tracking` (whole run) and through
   :func:`~piezoctl.sim.tracking.run_closed_loop` (the fused loop alone);
2. the same sampled-data loop built the way a python-control user would: the
   true plant from ``c2d(tf2ss(G), 'zoh')``, the amplifier chain with its
   play-operator hysteresis and the controller as discrete ``nlsys`` blocks,
   joined by ``interconnect`` and run by ``input_output_response``;
3. one Python-level step through :class:`CompositeController.step` (the cost
   the 10 kHz hardware loop pays per sample).

It prints a table and ends with exactly one line of JSON.
"""

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"

import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from piezoctl.config.loader import default_gains  # noqa: E402
from piezoctl.config.schema import Config  # noqa: E402
from piezoctl.controllers.composite import make_controller  # noqa: E402
from piezoctl.experiment.calibrate import calibrate  # noqa: E402
from piezoctl.models.stage import VirtualStage, build_stage_physics  # noqa: E402
from piezoctl.reference import PeriodicReference  # noqa: E402
from piezoctl.sim.loop import closed_loop  # noqa: E402
from piezoctl.sim.tracking import run_closed_loop, run_tracking  # noqa: E402
from piezoctl.units import UM_PER_V  # noqa: E402

OMEGA_RAD_S = 50.0
CONTROLLER = "proposed"
TARGET_MS = 20.0
LOOP_GOAL_MS = 4.0        # issue 13: a 5-s proposed run through the fused loop
REPEATS = 30
STEP_CALLS = 20_000
PC_SHORT_S = 0.5          # python-control: always timed over this duration
PC_FULL_MAX_S = 30.0      # ... and over the full run if that is predicted to take less


def _stats_ms(times_s):
    """min, median and p90 of a list of durations, in ms."""
    a = np.asarray(times_s) * 1e3
    return float(a.min()), float(np.median(a)), float(np.percentile(a, 90))


def bench_piezoctl(cfg, table):
    """Time run_tracking and the bare fused loop (after a compiling warm-up)."""
    run_tracking(cfg, CONTROLLER, OMEGA_RAD_S, table)  # warm-up: numba load/compile
    runs, mae = [], None
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        res = run_tracking(cfg, CONTROLLER, OMEGA_RAD_S, table)
        runs.append(time.perf_counter() - t0)
        mae = res.metrics.mae_um
    dt = cfg.dt_s
    ref = PeriodicReference.from_config(cfg.reference, OMEGA_RAD_S)
    n = int(round(cfg.reference.duration_s / dt))
    rs = ref.sample(n, dt)
    loops, kernels, kernel_cpu = [], [], []
    phys = build_stage_physics(cfg.stage, dt)
    h = phys.hysteresis
    for _ in range(REPEATS):
        stage = VirtualStage(phys, seed=cfg.stage.seed)
        ctrl = make_controller(cfg.gains[CONTROLLER], cfg.model, dt, ref.period_s, table)
        t0 = time.perf_counter()
        _, _, _, _, done = run_closed_loop(stage, ctrl, rs)
        loops.append(time.perf_counter() - t0)
        assert done == n, "fused loop diverged"
        # The compiled kernel alone: noise drawn and outputs allocated (and touched) beforehand.
        stage, _ = VirtualStage(phys, seed=cfg.stage.seed), ctrl.reset()
        noise = stage.noise(n)
        outs = [np.zeros(n) for _ in range(4)]
        parts = np.zeros((6, n))
        t0, c0 = time.perf_counter(), time.thread_time()
        closed_loop(ctrl.kernel_id, stage.params, h.weights, h.thresholds_v, stage.xv, stage.play, noise,
                    ctrl.params, ctrl.state, ctrl.memory, ctrl.table, rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad,
                    outs[0], outs[1], outs[2], parts, outs[3])
        kernels.append(time.perf_counter() - t0)
        kernel_cpu.append(time.thread_time() - c0)
    return {"n": n, "run_ms": _stats_ms(runs), "loop_ms": _stats_ms(loops), "kernel_ms": _stats_ms(kernels),
            "kernel_cpu_ms": _stats_ms(kernel_cpu), "mae_um": mae}


def bench_step_object(cfg, table):
    """p50/p99 (µs) of one CompositeController.step call from Python."""
    dt = cfg.dt_s
    ref = PeriodicReference.from_config(cfg.reference, OMEGA_RAD_S)
    rs = ref.sample(STEP_CALLS, dt)
    ctrl = make_controller(cfg.gains[CONTROLLER], cfg.model, dt, ref.period_s, table)
    cols = [a.tolist() for a in (rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad)]
    for k in range(1000):  # warm-up
        ctrl.step(cols[0][k], cols[0][k], cols[1][k], cols[2][k], cols[3][k])
    ctrl.reset()
    clock = time.perf_counter_ns
    ns = np.empty(STEP_CALLS)
    for k in range(STEP_CALLS):
        xd = cols[0][k]
        t0 = clock()
        ctrl.step(xd + 1e-3, xd, cols[1][k], cols[2][k], cols[3][k])
        ns[k] = clock() - t0
    return float(np.percentile(ns, 50)) / 1e3, float(np.percentile(ns, 99)) / 1e3


# ----------------------------------------------------------------------------
# python-control route
# ----------------------------------------------------------------------------

def _quantize(v, lsb, lo, hi):
    """Clip to [lo, hi] and round to the converter's code (as the virtual stage does)."""
    v = min(max(v, lo), hi)
    if lsb > 0.0:
        v = min(lo + math.floor((v - lo) / lsb + 0.5) * lsb, hi)
    return v


def _actuator_out(t, x, u, p):
    """DAC, amplifier clamp and PI hysteresis: w = Γ[u] + d/b (x: play outputs)."""
    ua = _quantize(u[0], p["dac_lsb"], p["dac_lo"], p["dac_hi"])
    ua = min(max(ua, p["amp_lo"]), p["amp_hi"])
    play = np.minimum(np.maximum(x, ua - p["r"]), ua + p["r"])
    return [p["w0"] * ua + p["wts"] @ play + u[1]]


def _actuator_upd(t, x, u, p):
    """Advance the play operators."""
    ua = _quantize(u[0], p["dac_lsb"], p["dac_lo"], p["dac_hi"])
    ua = min(max(ua, p["amp_lo"]), p["amp_hi"])
    return np.minimum(np.maximum(x, ua - p["r"]), ua + p["r"])


def _law(x, u, p):
    """The composite law in plain Python (same equations as law.composite_step).

    x = [x_prev, z, k, mem_0 .. mem_{L-1}];  u = [x_true, noise, xd, dxd, ddxd, kappa*H].
    Returns (ADC reading y, u_cmd, observer increment, f_hat, k).
    """
    y = _quantize(u[0] + u[1], p["adc_lsb"], p["adc_lo"], p["adc_hi"])
    a1, a2, b, alpha, dt = p["a1"], p["a2"], p["b"], p["alpha"], p["dt"]
    k = int(x[2])
    dx = 0.0 if k == 0 else (y - x[0]) / dt
    r = dx - u[3] + alpha * (y - u[2])
    d_hat = x[1] + p["k1"] * r
    base = a1 * dx + a2 * y - alpha * dx + alpha * u[3] + u[4]
    h_ff = b * u[5]
    nper, kp = p["nper"], p["kp"]
    if k <= nper:
        f_hat = -kp * (k / nper) * r
    else:
        n0 = int(math.floor(nper))
        frac, m = nper - n0, x.size - 3
        f_del = (1.0 - frac) * x[3 + (k - n0) % m] + frac * x[3 + (k - n0 - 1) % m]
        f_hat = min(max(f_del, -p["rho"]), p["rho"]) - kp * r
    ucmd = (base - d_hat - p["lam"] * r) / b - h_ff / b + p["kq"] * f_hat / b
    dz = dt * p["k1"] * (base - h_ff - b * ucmd - d_hat)
    return y, ucmd, dz, f_hat, k


def _ctrl_out(t, x, u, p):
    """Controller outputs [u_cmd, ADC reading]."""
    y, ucmd, _, _, _ = _law(x, u, p)
    return [ucmd, y]


def _ctrl_upd(t, x, u, p):
    """Controller state update: x_prev, observer z, k and the ring buffer (copied)."""
    y, _, dz, f_hat, k = _law(x, u, p)
    xn = x.copy()
    xn[0], xn[1], xn[2] = y, x[1] + dz, k + 1
    xn[3 + k % (x.size - 3)] = f_hat
    return xn


def build_python_control_loop(ct, cfg, table, period_s):
    """Plant (c2d of tf2ss), actuator nlsys (hysteresis), controller nlsys, interconnected."""
    dt, phys = cfg.dt_s, build_stage_physics(cfg.stage, cfg.dt_s)
    m = cfg.stage.model
    g = ct.tf([m.b], [1.0, m.a1, m.a2])
    plant = ct.c2d(ct.tf2ss(g, inputs="w", outputs="x"), dt, method="zoh", name="plant")
    h = phys.hysteresis
    ap = {"w0": h.w0, "wts": h.weights.copy(), "r": h.thresholds_v.copy(),
          "dac_lsb": phys.dac.lsb_v, "dac_lo": phys.dac.lo_v, "dac_hi": phys.dac.hi_v,
          "amp_lo": phys.amplifier_input_v[0], "amp_hi": phys.amplifier_input_v[1]}
    act = ct.nlsys(_actuator_upd, _actuator_out, inputs=["u", "d"], outputs=["w"],
                   states=h.n, dt=dt, name="actuator", params=ap)
    gs, nom = cfg.gains[CONTROLLER], cfg.model
    nper = period_s / dt
    cp = {"a1": nom.a1, "a2": nom.a2, "b": nom.b, "alpha": gs.alpha, "lam": gs.lam,
          "k1": gs.k1, "kq": gs.kq, "kp": gs.kp * dt, "rho": gs.rho, "dt": dt, "nper": nper,
          "adc_lsb": phys.adc.lsb_v, "adc_lo": phys.adc.lo_v, "adc_hi": phys.adc.hi_v}
    n_mem = int(math.floor(nper)) + 2
    ctrl = ct.nlsys(_ctrl_upd, _ctrl_out, inputs=["x", "n", "xd", "dxd", "ddxd", "hff"],
                    outputs=["u", "y"], states=3 + n_mem, dt=dt, name="ctrl", params=cp)
    sys = ct.interconnect([plant, act, ctrl], inplist=["n", "xd", "dxd", "ddxd", "hff", "d"],
                          outlist=["y", "u"], inputs=["n", "xd", "dxd", "ddxd", "hff", "d"],
                          outputs=["y", "u"], name="loop")
    return sys, phys


def run_python_control(ct, cfg, table, duration_s):
    """One timed python-control run; returns (seconds, steps, MAE µm, states)."""
    dt = cfg.dt_s
    ref = PeriodicReference.from_config(cfg.reference, OMEGA_RAD_S)
    n = int(round(duration_s / dt))
    t0 = time.perf_counter()
    sys, phys = build_python_control_loop(ct, cfg, table, ref.period_s)
    rs = ref.sample(n, dt)
    noise = np.random.default_rng(cfg.stage.seed).standard_normal(n) * phys.noise_v
    drift = (phys.drift_offset + phys.drift_amplitude * np.sin(phys.drift_omega_rad_s * rs.t_s)) / phys.b
    hff = table.kappa * table.H(rs.phase_rad)
    U = np.vstack([noise, rs.x_d, rs.dx_d, rs.ddx_d, hff, drift])
    resp = ct.input_output_response(sys, rs.t_s, U)
    elapsed = time.perf_counter() - t0
    y = resp.outputs[0]
    if not np.all(np.isfinite(y)):
        raise RuntimeError("python-control route diverged")
    mae = float(np.mean(np.abs(y - rs.x_d)) * UM_PER_V)
    return elapsed, n, mae, sys.nstates


def bench_python_control(cfg, table, full_n):
    """Time a short python-control run, and the full one if it fits in PC_FULL_MAX_S."""
    import control as ct

    short_s, short_n, short_mae, nstates = run_python_control(ct, cfg, table, PC_SHORT_S)
    out = {"short": (short_s, short_n, short_mae), "full": None, "nstates": nstates}
    predicted = short_s / short_n * full_n
    out["predicted_full_s"] = predicted
    if predicted < PC_FULL_MAX_S:
        out["full"] = run_python_control(ct, cfg, table, cfg.reference.duration_s)[:3]
    return out


def main():
    """Run all measurements, print the table, end with one JSON line."""
    t_start = time.perf_counter()
    cfg = Config(gains=default_gains())
    table = calibrate(cfg).hysteresis
    pz = bench_piezoctl(cfg, table)
    n = pz["n"]
    run_min, run_med, run_p90 = pz["run_ms"]
    loop_min, loop_med, loop_p90 = pz["loop_ms"]
    pz_short_mae = run_tracking(cfg, CONTROLLER, OMEGA_RAD_S, table, duration_s=PC_SHORT_S).metrics.mae_um
    step_p50, step_p99 = bench_step_object(cfg, table)
    pc = bench_python_control(cfg, table, n)
    pc_s, pc_n, pc_mae = pc["full"] if pc["full"] else pc["short"]
    pc_us = pc_s / pc_n * 1e6
    pz_ns = run_med / n * 1e6
    ratio = pc_us * 1e3 / pz_ns
    ratio_loop = pc_us * 1e3 / (loop_med / n * 1e6)
    pz_mae_same = pz["mae_um"] if pc["full"] else pz_short_mae
    met = run_med < TARGET_MS

    print(f"inner-loop benchmark: {CONTROLLER} at {OMEGA_RAD_S:g} rad/s, dt = {cfg.dt_s:g} s, "
          f"{n} steps ({n * cfg.dt_s:g} s), noise on, {REPEATS} repeats")
    print(f"{'measurement':44s} {'min':>9s} {'median':>9s} {'p90':>9s} {'ns/step':>9s}")
    print(f"{'piezoctl run_tracking (ms)':44s} {run_min:9.2f} {run_med:9.2f} {run_p90:9.2f} {pz_ns:9.1f}")
    print(f"{'piezoctl run_closed_loop, loop only (ms)':44s} {loop_min:9.2f} {loop_med:9.2f} "
          f"{loop_p90:9.2f} {loop_med / n * 1e6:9.1f}")
    k_min, k_med, k_p90 = pz["kernel_ms"]
    kc_min, kc_med, _ = pz["kernel_cpu_ms"]
    print(f"{'closed_loop kernel alone (ms)':44s} {k_min:9.2f} {k_med:9.2f} {k_p90:9.2f} {k_med / n * 1e6:9.1f}")
    print(f"{'  same, thread CPU time (ms)':44s} {kc_min:9.2f} {kc_med:9.2f}")
    print(f"  setup + traces + metrics (median diff): {run_med - loop_med:.2f} ms")
    print(f"target: run_tracking median < {TARGET_MS:g} ms -> {'PASS' if met else 'FAIL'}")
    loop_met = loop_med <= LOOP_GOAL_MS
    print(f"goal (issue 13): fused loop median <= {LOOP_GOAL_MS:g} ms -> {'PASS' if loop_met else 'FAIL'}")
    print(f"CompositeController.step from Python: p50 {step_p50:.2f} us, p99 {step_p99:.2f} us "
          f"({STEP_CALLS} calls, incl. ~0.05 us clock overhead)")
    print(f"python-control {pc['nstates']} states: plant c2d(tf2ss(G), zoh) + actuator nlsys "
          f"(DAC, clamp, {cfg.stage.hysteresis.operators} play operators, drift) + controller nlsys "
          f"(ADC, law, learning ring buffer); noise as input; interconnect + input_output_response")
    print("  nothing of the stage omitted; x_d derivatives and kappa*H(phase) precomputed as inputs; "
          "times include building the systems")
    s_s, s_n, s_mae = pc["short"]
    print(f"python-control {s_n} steps: {s_s:.2f} s ({s_s / s_n * 1e6:.1f} us/step)")
    if pc["full"]:
        f_s, f_n, _ = pc["full"]
        print(f"python-control {f_n} steps: {f_s:.2f} s ({f_s / f_n * 1e6:.1f} us/step)")
    else:
        print(f"python-control full run skipped: predicted {pc['predicted_full_s']:.1f} s "
              f"> {PC_FULL_MAX_S:g} s")
    print(f"ratio python-control / piezoctl per step: {ratio:.0f}x (whole run), "
          f"{ratio_loop:.0f}x (fused loop only)")
    print(f"MAE over {pc_n * cfg.dt_s:g} s: piezoctl {pz_mae_same:.4f} um, "
          f"python-control {pc_mae:.4f} um")
    print(f"(short {s_n}-step check: piezoctl {pz_short_mae:.4f} um, python-control {s_mae:.4f} um)")
    print(f"total benchmark time: {time.perf_counter() - t_start:.1f} s")
    print(json.dumps({
        "bench": "inner_loop", "steps": n,
        "piezoctl_run_ms_median": round(run_med, 3), "piezoctl_run_ms_min": round(run_min, 3),
        "piezoctl_run_ms_p90": round(run_p90, 3),
        "piezoctl_loop_ms_median": round(loop_med, 3), "piezoctl_loop_ms_min": round(loop_min, 3),
        "piezoctl_ns_per_step": round(pz_ns, 1), "piezoctl_loop_ns_per_step": round(loop_med / n * 1e6, 1),
        "target_ms": TARGET_MS, "target_met": bool(met),
        "kernel_ms_median": round(k_med, 3), "kernel_ms_min": round(k_min, 3),
        "kernel_cpu_ms_median": round(kc_med, 3),
        "loop_goal_ms": LOOP_GOAL_MS, "loop_goal_met": bool(loop_met),
        "step_object_us_p50": round(step_p50, 3), "step_object_us_p99": round(step_p99, 3),
        "python_control_s_per_step_us": round(pc_us, 2), "python_control_run_s": round(pc_s, 3),
        "python_control_steps": pc_n, "python_control_states": pc["nstates"],
        "python_control_hysteresis": True,
        "ratio_python_control_over_piezoctl": round(ratio, 1),
        "ratio_python_control_over_piezoctl_loop": round(ratio_loop, 1),
        "mae_um_piezoctl": round(pz_mae_same, 5), "mae_um_python_control": round(pc_mae, 5),
    }))


if __name__ == "__main__":
    main()
