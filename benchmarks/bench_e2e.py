"""End-to-end benchmark: the goal-table commands timed as whole processes, start to exit.

What a user waits for is the whole process: interpreter start, imports, numba
cache load, the work, the files written, exit.  Each command of issue 13's goal
table runs here as ``python -m piezoctl ...`` in a fresh process, after one
untimed warm-up (numba cache and calibration cache warm, as for a user's second
command), then ``--runs`` timed times; it reports the median, min and max.

The machine is shared and noisy, so every round also times a baseline process,
``python -c "import numpy"``, in the same round; the ratio command / baseline
is the figure that travels between machines.  It prints a table and ends with
exactly one line of JSON (``make bench`` merges it).

Usage: ``python benchmarks/bench_e2e.py [--runs N] [--only NAME,NAME]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs" / "paper.yaml")

#: Issue 13's goals, s (quiet machine, warm cache, median).
GOALS = {
    "help": 0.25,
    "version": 0.25,
    "check": 0.8,
    "simulate": 1.0,
    "compare_no_report": 1.5,
    "report": 3.0,
    "compare_report": 4.0,
}


def commands(tmp: Path) -> dict[str, list[str]]:
    """The goal-table command lines (arguments after ``python -m piezoctl``)."""
    return {
        "help": ["--help"],
        "version": ["--version"],
        "check": ["check", CFG],
        "simulate": ["simulate", CFG, "--controller", "proposed", "--omega", "30",
                     "--out", str(tmp / "sim"), "--no-report"],
        "compare_no_report": ["compare", CFG, "--out", str(tmp / "cmp"), "--no-report", "--quiet"],
        "report": ["report", str(tmp / "cmp")],
        "compare_report": ["compare", CFG, "--out", str(tmp / "cmp_rep"), "--quiet"],
    }


def run_once(argv: list[str], env: dict[str, str]) -> float:
    """Wall time of one process, s; raises when it fails."""
    t0 = time.perf_counter()
    proc = subprocess.run(argv, env=env, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return elapsed


def fresh_out(name: str, tmp: Path) -> None:
    """Commands writing a new run folder start from none, as a user's first run does."""
    for sub in {"simulate": ("sim",), "compare_no_report": ("cmp",), "compare_report": ("cmp_rep",)}.get(name, ()):
        shutil.rmtree(tmp / sub, ignore_errors=True)


def summary(times: list[float]) -> dict[str, float]:
    return {"median_s": round(statistics.median(times), 4), "min_s": round(min(times), 4),
            "max_s": round(max(times), 4)}


def measure(names: list[str], runs: int, tmp: Path, env: dict[str, str]) -> dict[str, dict]:
    """Per command: times of ``runs`` rounds, each round beside a baseline process."""
    py = [sys.executable]
    base_argv = py + ["-c", "import numpy"]
    cmds = commands(tmp)
    for name in names:  # warm-up: numba cache, calibration cache, the compare folder report reads
        fresh_out(name, tmp)
        run_once(py + ["-m", "piezoctl", *cmds[name]], env)
    out: dict[str, dict] = {}
    for name in names:
        times, bases = [], []
        for _ in range(runs):
            bases.append(run_once(base_argv, env))
            fresh_out(name, tmp)
            times.append(run_once(py + ["-m", "piezoctl", *cmds[name]], env))
        med, bmed = statistics.median(times), statistics.median(bases)
        out[name] = {**summary(times), "baseline_median_s": round(bmed, 4),
                     "ratio": round(med / bmed, 2), "goal_s": GOALS[name],
                     "met": med <= GOALS[name]}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--only", default="", help="comma-separated subset of: " + ",".join(GOALS))
    args = ap.parse_args()
    names = [n for n in (args.only.split(",") if args.only else GOALS) if n]
    if "report" in names and "compare_no_report" not in names:
        names.insert(names.index("report"), "compare_no_report")  # report reads its folder
    tmp = Path(tempfile.mkdtemp(prefix="piezoctl-bench-e2e-"))
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT),
           "PIEZOCTL_CACHE_DIR": str(tmp / "cache"), "PIEZOCTL_STATE_DIR": str(tmp / "state"),
           "COLUMNS": "100"}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    try:
        res = measure(names, args.runs, tmp, env)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"end-to-end, whole processes, {args.runs} runs each (baseline: python -c 'import numpy')")
    print(f"{'command':<20}{'median s':>10}{'min':>8}{'max':>8}{'baseline':>10}{'ratio':>7}{'goal':>7}  met")
    for name, r in res.items():
        print(f"{name:<20}{r['median_s']:>10.3f}{r['min_s']:>8.3f}{r['max_s']:>8.3f}"
              f"{r['baseline_median_s']:>10.3f}{r['ratio']:>7.1f}{r['goal_s']:>7.2f}  {'yes' if r['met'] else 'NO'}")
    print(json.dumps({"runs": args.runs, "commands": res}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
