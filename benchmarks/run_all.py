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
    print(json.dumps(merged))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
