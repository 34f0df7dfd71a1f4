"""A compare killed with SIGKILL halfway leaves only whole files, and the rerun finishes it."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import PAPER, ROOT

from piezoctl.io.parts import PartStore

N_RUNS = 120
KP = ",".join(str(3000 + 50 * i) for i in range(N_RUNS))


def _compare(out, *extra):
    return [sys.executable, "-m", "piezoctl", "compare", str(PAPER), "-c", "proposed", "-w", "30", "-d", "4",
            "--set", f"proposed.kp={KP}", "--out", str(out), "--no-report", *extra]


def _parts(out):
    return sorted((out / "parts").glob("*.json")) if (out / "parts").exists() else []


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_halfway_then_rerun_finishes(tmp_path):
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "sweep"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(_compare(out, "--workers", "1"), cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    workers = []
    while not _parts(out) and proc.poll() is None and time.monotonic() < deadline:
        try:
            workers = psutil.Process(proc.pid).children(recursive=True) or workers
        except psutil.NoSuchProcess:
            break
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    proc.stderr.close()
    # the orphaned worker notices and exits: nothing keeps computing
    gone, alive = psutil.wait_procs(workers, timeout=5)
    assert not alive

    done_before = {p.name: p.stat().st_mtime_ns for p in _parts(out)}
    assert 0 < len(done_before) < N_RUNS, "the sweep was not killed halfway"
    for p in (out / "parts").iterdir():  # no torn file under a final name
        if not p.name.startswith("."):
            assert json.loads(p.read_text())["status"] == "ok"
    assert not (out / "mae.json").exists()

    r = subprocess.run(_compare(out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = re.search(r"(\d+) runs, (\d+) computed on .*, (\d+) reused", r.stdout)
    assert m, r.stdout
    total, computed, reused = map(int, m.groups())
    assert total == N_RUNS and reused == len(done_before) and computed == N_RUNS - len(done_before)

    rows = json.loads((out / "mae.json").read_text())["rows"]
    keys = [row["key"] for row in rows]
    assert len(rows) == N_RUNS and len(set(keys)) == N_RUNS and all(row["status"] == "ok" for row in rows)
    assert sorted(p.stem for p in _parts(out)) == sorted(keys)
    assert not [p for p in out.rglob(".*") if ".tmp-" in p.name]
    # the parts finished before the kill were reused as they were, not computed again
    assert {p.name: p.stat().st_mtime_ns for p in _parts(out) if p.name in done_before} == done_before


def test_partial_and_torn_parts_are_recomputed(tmp_path):
    """A temporary file, a torn part and a part of another key are all ignored (and the tmp removed)."""
    store = PartStore(tmp_path / "f", {"config": 1})
    parts = tmp_path / "f" / "parts"
    (parts / ".abc.json.tmp-123").write_text("{")
    (parts / "aaaa.json").write_text('{"key": "aaaa", "sta')
    (parts / "bbbb.json").write_text('{"key": "other"}')
    (parts / "cccc.json").write_text('{"key": "cccc", "traces": true}')  # its .h5 is missing
    store.write({"key": "dddd", "status": "ok"}, None)
    store.flush()
    assert list(store.done(["aaaa", "bbbb", "cccc", "dddd"])) == ["dddd"]
    store.close()
    PartStore(tmp_path / "f", {"config": 1}).close()
    assert not (parts / ".abc.json.tmp-123").exists()


def test_one_compare_per_folder_at_a_time(tmp_path):
    from piezoctl.errors import ConfigError

    with PartStore(tmp_path / "f", {"config": 1}), pytest.raises(ConfigError, match="another compare is writing"):
        PartStore(tmp_path / "f", {"config": 1})
    with pytest.raises(ConfigError, match=r"different config \(differs in config\)"):
        PartStore(tmp_path / "f", {"config": 2})
