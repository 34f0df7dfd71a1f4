"""The kill -9 soak: ``make soak`` kills the trace writer 200 times and a session's supervisor 20 times.

Each trial is seeded and kills at an instant defined by progress (the
journal holds at least N samples, N drawn from the seed), then recovers the
run and checks that every dataset reads and every sample the writer had
fsynced is bit-identical to the loop's own record (see
``tests/kill_battery.py``).  Prints each failure, the tally, then one JSON line.
"""

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from kill_battery import session_trial, writer_trial  # noqa: E402


def run(kind: str, trial, seeds) -> dict:
    passed, failed, t0 = 0, [], time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"piezoctl-soak-{kind}-") as tmp:
        for seed in seeds:
            try:
                ok, line = trial(seed, Path(tmp))
            except Exception as exc:  # a trial that cannot run is a failed trial
                ok, line = False, f"{kind} seed {seed}: {type(exc).__name__}: {exc}"
            passed += ok
            if not ok:
                failed.append(line)
                print(f"  FAILED {line}", flush=True)
    n = len(seeds)
    print(f"kill -9 of the {kind}: {passed} of {n} trials recovered readable and bit-identical "
          f"({time.perf_counter() - t0:.1f} s)", flush=True)
    return {"kind": kind, "trials": n, "passed": passed, "failed": failed}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200, help="kill -9 trials of the trace writer")
    ap.add_argument("--session-trials", type=int, default=20, help="kill -9 trials of a track supervisor (mock)")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    a = ap.parse_args()
    out = {"bench": "soak_kill", "results": [
        run("writer", writer_trial, range(a.seed, a.seed + a.trials)),
        run("session supervisor", session_trial, range(a.seed + 10_000, a.seed + 10_000 + a.session_trials)),
    ]}
    total = sum(r["trials"] for r in out["results"])
    ok = sum(r["passed"] for r in out["results"])
    print(f"tally: {ok} of {total} kill -9 trials recovered readable and bit-identical")
    out["passed"], out["trials"] = ok, total
    print(json.dumps(out))
    return 0 if ok == total else 1


if __name__ == "__main__":
    sys.exit(main())
