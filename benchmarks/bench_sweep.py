"""Benchmark of ``piezoctl compare``: throughput and parallel efficiency of the sweep runner.

Measures, in one process (``make bench``), on the default executor (a local
process pool with one worker per core):

1. the single-run time: one 5-s run (50 000 steps) of the proposed
   controller at 30 rad/s through ``run_tracking``, median after a warm-up;
2. the 3 x 3 paper comparison (``piezoctl compare configs/paper.yaml``),
   traces kept, as a plain compare does;
3. a 1 000-run sweep: the proposed controller at 5 ω x 10 kp x 20 k1, 5 s
   each, summaries only (the sweep default);
4. the same sweep again into the same folder: every run reused, which is the
   cost of planning, checking the parts and rebuilding the tables.

Each compare's wall time covers everything ``run_compare`` does: planning and
validating the sweep, the (cached) calibration, the worker start, the runs,
the part files and the final tables.  Parallel efficiency is
``runs x single-run time / (wall time x workers)``.  It prints a table and
ends with exactly one line of JSON.
"""

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"

import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PIEZOCTL_CACHE_DIR", tempfile.mkdtemp(prefix="piezoctl-bench-cache-"))

from piezoctl.batch.compare import prepare, run_compare  # noqa: E402
from piezoctl.cli.options import with_options  # noqa: E402
from piezoctl.config import load_config  # noqa: E402
from piezoctl.experiment.calibrate import load_or_calibrate  # noqa: E402
from piezoctl.sim.tracking import run_tracking  # noqa: E402

REPEATS = 15
SWEEP_OMEGAS = "10,20,30,40,50"
SWEEP_KP = ",".join(f"{kp:g}" for kp in (1500, 2000, 3000, 4000, 5000, 6000, 8000, 10000, 12000, 15000))
SWEEP_K1 = ",".join(f"{k1:g}" for k1 in range(200, 1200, 50))


def single_run_s(cfg, table) -> float:
    """Median wall time of one 5-s proposed run at 30 rad/s, s."""
    run_tracking(cfg, "proposed", 30.0, table)  # warm-up: numba load/compile
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        run_tracking(cfg, "proposed", 30.0, table)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


PHASES: dict = {}
SWEEP_GOAL_S = 4.0  # issue 13: a 1 000-run summary sweep on 2 processes


def timed_compare(cfg, out: Path, origins=None):
    """(result, plan seconds, total wall seconds) of one compare into ``out``.

    Also leaves in :data:`PHASES` when the runs were submitted, when the first and the
    last finished (s from the start), from run_compare's progress callback.
    """
    PHASES.clear()

    def progress(done: int, total: int) -> None:
        now = time.perf_counter() - t0
        if done == 0:
            PHASES["submitted_s"] = now
        elif "first_s" not in PHASES:
            PHASES["first_s"] = now
        if done == total:
            PHASES["last_s"] = now

    t0 = time.perf_counter()
    plan = prepare(cfg, origins)
    t_plan = time.perf_counter() - t0
    result = run_compare(cfg, out, plan=plan, progress=progress)
    return result, t_plan, time.perf_counter() - t0


def main() -> None:
    base = load_config(ROOT / "configs" / "paper.yaml")
    table, _ = load_or_calibrate(base)
    t1 = single_run_s(base, table)
    workers = os.cpu_count() or 1
    tmp = Path(tempfile.mkdtemp(prefix="piezoctl-bench-sweep-"))
    try:
        report(base, t1, workers, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def report(base, t1: float, workers: int, tmp: Path) -> None:
    """Run the three compares into ``tmp`` and print the table and the JSON line."""
    paper_cfg = replace(base, compare=replace(base.compare, workers=workers))
    paper, paper_plan_s, paper_s = timed_compare(paper_cfg, tmp / "paper")
    assert len(paper.rows) == 9 and paper.ok

    sweep_cfg, origins = with_options(base, omegas=SWEEP_OMEGAS, controllers="proposed", workers=workers,
                                      sets=(f"proposed.kp={SWEEP_KP}", f"proposed.k1={SWEEP_K1}"))
    sweep, sweep_plan_s, sweep_s = timed_compare(sweep_cfg, tmp / "sweep", origins)
    assert len(sweep.rows) == 1000 and sweep.computed == 1000
    ph = dict(PHASES)
    again, _, again_s = timed_compare(sweep_cfg, tmp / "sweep", origins)
    assert again.computed == 0 and again.reused == 1000

    def eff(n, wall):
        return n * t1 / (wall * workers)

    rows = [
        ("single 5-s run (proposed, 30 rad/s)", f"{1e3 * t1:.1f} ms", "", ""),
        ("3x3 paper compare, traces kept", f"{paper_s:.2f} s", f"{9 / paper_s:.1f}", f"{100 * eff(9, paper_s):.0f} %"),
        ("1000-run sweep, summaries", f"{sweep_s:.2f} s", f"{1000 / sweep_s:.1f}",
         f"{100 * eff(1000, sweep_s):.0f} %"),
        ("  of which planning + validation", f"{sweep_plan_s:.2f} s", "", ""),
        ("  pool start + tables until submitted", f"{ph['submitted_s'] - sweep_plan_s:.2f} s", "", ""),
        ("  until the first chunk is back", f"{ph['first_s'] - ph['submitted_s']:.2f} s", "", ""),
        ("  first to last chunk", f"{ph['last_s'] - ph['first_s']:.2f} s", "", ""),
        ("  parts flushed, traces.h5 + tables", f"{sweep_s - ph['last_s']:.2f} s", "", ""),
        ("same sweep again (all reused)", f"{again_s:.2f} s", "", ""),
    ]
    print(f"piezoctl compare on {workers} local worker processes (OPENBLAS_NUM_THREADS=1)")
    print(f"{'':40s} {'wall':>10s} {'runs/s':>8s} {'efficiency':>11s}")
    for name, wall, rate, e in rows:
        print(f"{name:40s} {wall:>10s} {rate:>8s} {e:>11s}")
    failed = len(sweep.failed)
    goal_met = sweep_s <= SWEEP_GOAL_S
    print(f"goal (issue 13): 1000-run summary sweep <= {SWEEP_GOAL_S:g} s -> {'PASS' if goal_met else 'FAIL'}")
    print(f"sweep: {failed} failed runs; MAE {min(r['mae_um'] for r in sweep.rows if r['mae_um'] is not None):.4f}"
          f"..{max(r['mae_um'] for r in sweep.rows if r['mae_um'] is not None):.4f} µm")
    print(json.dumps({
        "workers": workers, "single_run_ms": round(1e3 * t1, 2),
        "paper_compare_s": round(paper_s, 3), "paper_runs_per_s": round(9 / paper_s, 2),
        "paper_efficiency": round(eff(9, paper_s), 3), "paper_plan_s": round(paper_plan_s, 3),
        "sweep_runs": 1000, "sweep_s": round(sweep_s, 3), "sweep_runs_per_s": round(1000 / sweep_s, 1),
        "sweep_efficiency": round(eff(1000, sweep_s), 3), "sweep_plan_s": round(sweep_plan_s, 3),
        "sweep_rerun_s": round(again_s, 3), "sweep_failed": failed,
        "sweep_runs_phase_s": round(ph["last_s"] - ph["first_s"], 3),
        "sweep_finish_s": round(sweep_s - ph["last_s"], 3),
        "sweep_goal_s": SWEEP_GOAL_S, "sweep_goal_met": bool(goal_met),
    }))


if __name__ == "__main__":
    main()
