"""``make bench``: run every benchmark, show its figures, end with one combined JSON line.

Each benchmark script prints its own table and ends with one JSON line; this
runs them one after the other (never in parallel: the machine has 2 cores and
timings would disturb each other) and merges those lines into one.
``bench_e2e.py`` comes last: the goal-table commands timed as whole
processes, each beside a ``python -c "import numpy"`` baseline.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ("bench_inner_loop.py", "bench_sweep.py", "bench_track.py", "bench_e2e.py")


#: Issue 13's goal table: (label, benchmark, key in its JSON, unit, goal).  Commands are whole processes.
GOALS = (
    ("piezoctl --help", "bench_e2e", "help", "s", 0.25),
    ("piezoctl --version", "bench_e2e", "version", "s", 0.25),
    ("check configs/paper.yaml", "bench_e2e", "check", "s", 0.8),
    ("simulate ... --no-report", "bench_e2e", "simulate", "s", 1.0),
    ("compare (3x3) --no-report", "bench_e2e", "compare_no_report", "s", 1.5),
    ("report on the 3x3 folder", "bench_e2e", "report", "s", 3.0),
    ("compare (3x3) with its report", "bench_e2e", "compare_report", "s", 4.0),
    ("5-s proposed run, fused loop", "bench_inner_loop", "piezoctl_loop_ms_median", "ms", 4.0),
    ("1000-run summary sweep, 2 processes", "bench_sweep", "sweep_s", "s", 4.0),
)


def goal_table(merged: dict) -> list[dict]:
    """Print issue 13's goals beside what this run measured (median); returns the rows."""
    rows = []
    print(f"\n{'goal (quiet machine, median)':<40}{'measured':>10}{'goal':>8}  met")
    for label, bench, key, unit, goal in GOALS:
        got = merged.get(bench, {})
        value = got.get("commands", {}).get(key, {}).get("median_s") if bench == "bench_e2e" else got.get(key)
        met = value is not None and value <= goal
        shown = "-" if value is None else f"{value:.3g} {unit}"
        print(f"{label:<40}{shown:>10}{goal:>6g} {unit}  {'yes' if met else 'NO'}")
        rows.append({"goal": label, "measured": value, "unit": unit, "target": goal, "met": met})
    return rows


def main() -> int:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    merged, failed = {}, []
    for name in SCRIPTS:
        path = HERE / name
        if not path.exists():
            continue
        print(f"=== {name}", flush=True)
        proc = subprocess.run([sys.executable, str(path)], env=env, capture_output=True, text=True)
        lines = proc.stdout.rstrip("\n").splitlines()
        body, last = lines[:-1], lines[-1] if lines else ""
        print("\n".join(body), flush=True)
        if proc.stderr.strip():
            print(proc.stderr.rstrip(), file=sys.stderr)
        try:
            merged[path.stem] = json.loads(last)
        except json.JSONDecodeError:
            failed.append(name)
            print(last)
        if proc.returncode != 0:
            failed.append(name)
    merged["failed"] = failed
    merged["goals"] = goal_table(merged)
    print(json.dumps(merged))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
