"""Long-run behaviour of the learning law: 10 simulated minutes at 50 rad/s.

``make soak`` runs the proposed controller on the default virtual stage (sensor
noise on) for ``--minutes`` simulated minutes, with the paper's law and with
the Q-filtered law, and prints the MAE of each minute for both, then one JSON
line.  It is a benchmark, not a test: it takes a while and its figures are for
reading.
"""

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from piezoctl.config import load_config  # noqa: E402
from piezoctl.experiment.calibrate import calibrate  # noqa: E402
from piezoctl.sim.tracking import run_tracking  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def per_minute(cfg, table, q_filter_hz, minutes, omega):
    """MAE per simulated minute (µm), the 5-s MAE (µm) and the u range (V) of one law."""
    g = dataclasses.replace(cfg.gains["proposed"], q_filter_hz=q_filter_hz)
    c = dataclasses.replace(cfg, gains={**cfg.gains, "proposed": g})
    t0 = time.perf_counter()
    r = run_tracking(c, "proposed", omega, table, duration_s=60.0 * minutes)
    wall = time.perf_counter() - t0
    e = np.abs(r.traces["e"])
    n = int(round(60.0 / cfg.dt_s))
    mae = [float(e[i * n:(i + 1) * n].mean()) for i in range(e.size // n)]
    five = float(e[: int(round(5.0 / cfg.dt_s))].mean())
    lo, hi = cfg.stage.amplifier_input_v
    at_rail = bool(np.any(r.traces["u_applied"] <= lo) or np.any(r.traces["u_applied"] >= hi))
    return {"mae_per_minute_um": mae, "mae_5s_um": five, "u_min_v": float(r.traces["u"].min()),
            "u_max_v": float(r.traces["u"].max()), "u_at_rail": at_rail, "wall_s": wall}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--omega", type=float, default=50.0)
    ap.add_argument("--q-filter-hz", type=float, default=500.0)
    args = ap.parse_args()
    cfg = load_config(os.path.join(ROOT, "configs", "paper.yaml"))
    table = calibrate(cfg).hysteresis
    # At --omega the period is a fractional number of samples, and the linear interpolation of
    # the delayed memory low-passes it a little; at omega_int the period is exactly 1250
    # samples, the interpolation is a pure delay, and only a Q-filter bounds the law.
    omega_int = 2.0 * np.pi / (1250 * cfg.dt_s)
    out = {"bench": "soak", "minutes": args.minutes, "q_filter_hz": args.q_filter_hz, "cases": []}
    for omega in (args.omega, omega_int):
        case = {"omega_rad_s": omega, "period_samples": 2 * np.pi / omega / cfg.dt_s}
        print(f"omega = {omega:.3f} rad/s (period {case['period_samples']:.2f} samples), {args.minutes:g} min, noise on")
        for label, fc in (("paper_law", 0.0), ("q_filtered", args.q_filter_hz)):
            res = per_minute(cfg, table, fc, args.minutes, omega)
            case[label] = res
            mins = " ".join(f"{v:.4f}" for v in res["mae_per_minute_um"])
            print(f"  {label:11s} (q_filter_hz = {fc:g}): 5-s MAE {res['mae_5s_um']:.4f} µm; per minute [µm]: {mins}")
            print(f"  {'':11s} u in {res['u_min_v']:.2f}..{res['u_max_v']:.2f} V, at a rail: {res['u_at_rail']}, "
                  f"{res['wall_s']:.1f} s wall")
        a, b = case["paper_law"], case["q_filtered"]
        case["last_over_first_paper"] = a["mae_per_minute_um"][-1] / a["mae_per_minute_um"][0]
        case["last_over_first_q"] = b["mae_per_minute_um"][-1] / b["mae_per_minute_um"][0]
        case["mae_5s_q_over_paper"] = b["mae_5s_um"] / a["mae_5s_um"]
        print(f"  last/first minute: paper law {case['last_over_first_paper']:.2f}, Q-filtered "
              f"{case['last_over_first_q']:.2f}; 5-s MAE Q-filtered / paper {case['mae_5s_q_over_paper']:.3f}")
        out["cases"].append(case)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
