"""The kill -9 battery (issue 15, item 7): shared by ``tests/test_faults_kill.py`` and ``make soak``.

Two kinds of trial, each seeded, each killing at an instant defined by
progress (the journal holds at least N bytes of samples, N drawn from the
seed), never by a sleep or the machine's speed:

* :func:`writer_trial`: the supervisor's own writer (:class:`StreamWriter`
  into a :class:`TraceStream`) runs in a forked process, draining a
  :class:`SharedRing` this process fills with a seeded record; it is killed
  with SIGKILL mid-stream.  After :func:`recover_run`, every dataset must
  read, hold at least every sample the writer had fsynced (its ``H_WRITTEN``
  in the shared ring), and be bit-identical to the record.
* :func:`session_trial`: ``piezoctl track --device mock`` in a subprocess; its
  supervisor is killed with SIGKILL.  After ``piezoctl recover`` (run twice:
  idempotent), every dataset reads, ``t`` is k·ΔT bit for bit and ``u_out``
  is bit-identical to a run of the mock's AO log (what left the card).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import yaml

from piezoctl.errors import DataError
from piezoctl.io.journal import journal_path, read_blocks, read_meta
from piezoctl.io.stream import H_N, H_WRITTEN, RECOVERED, SharedRing, StreamWriter, TraceStream, recover_run

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = [("t", "s"), ("x_d", "µm"), ("x", "µm"), ("e", "µm"), ("u", "V"), ("u_out", "V"), ("lateness", "s")]
#: Longest wait for the thing a trial races (a hung writer or session fails the trial, it never hangs the run).
DEADLINE_S = 120.0


def _wait(cond, what: str) -> None:
    end = time.monotonic() + DEADLINE_S
    while not cond():
        if time.monotonic() > end:
            raise TimeoutError(f"gave up waiting for {what}")
        time.sleep(0.0002)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.ascontiguousarray(a, dtype="<f8"), np.ascontiguousarray(b, dtype="<f8")
    return a.shape == b.shape and np.array_equal(a.view("<u8"), b.view("<u8"))


def _all_datasets_read(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        out["__status__"] = str(f.attrs["status"])
    return out


def _header_whole(jp: Path) -> bool:
    try:
        read_meta(jp)
    except DataError:
        return False
    return True


def writer_trial(seed: int, tmp: Path) -> tuple[bool, str]:
    """One kill -9 of the trace writer; returns (passed, one line)."""
    rng = np.random.default_rng(seed)
    k_total = int(rng.integers(8_000, 40_000))
    n_cols = len(COLUMNS)
    record = rng.standard_normal((k_total, n_cols))
    record[:, 0] = np.arange(k_total) * 1e-4
    record[rng.random(k_total) < 0.01, 1] = np.nan  # NaNs survive bit for bit too
    kill_rows = int(rng.integers(1, k_total))
    chunks = np.cumsum(rng.integers(1, 3000, size=k_total))  # commit points of the "loop"
    ring = SharedRing(n_cols, capacity=1 << 14)
    path = tmp / f"w{seed}" / "traces.h5"
    path.parent.mkdir(parents=True)
    jp = journal_path(path)
    names = [c for c, _ in COLUMNS]
    pid = os.fork()
    if pid == 0:  # the writer process
        code = 1
        try:
            stream = TraceStream(path, "run", COLUMNS, {"seed": seed}, "trial: true\n")
            w = StreamWriter(ring, stream, lambda rows: {k: rows[:, i] for i, k in enumerate(names)})
            w.start()
            w.join()  # runs until killed
        finally:
            os._exit(code)
    committed = 0
    try:
        _wait(lambda: jp.exists() and os.path.getsize(jp) > 0, "the journal")
        _wait(lambda: _header_whole(jp), "the journal's header")
        threshold = read_meta(jp)[1] + kill_rows * 8 * n_cols
        end = time.monotonic() + DEADLINE_S
        todo = [min(int(c), k_total) for c in chunks if c < k_total] + [k_total]
        # One loop races the writer: commit the record chunk by chunk as the ring has room, and
        # kill the instant the journal holds kill_rows samples (mostly in the middle of a drain).
        while os.path.getsize(jp) < threshold:
            if todo and todo[0] - int(ring.header[H_WRITTEN]) <= ring.capacity:
                c = todo.pop(0)
                ring.data[np.arange(committed, c) % ring.capacity] = record[committed:c]
                committed = c
                ring.header[H_N] = c
            elif time.monotonic() > end:
                raise TimeoutError(f"gave up waiting for {kill_rows} samples in the journal")
            else:
                time.sleep(0.0001)
    finally:
        os.kill(pid, signal.SIGKILL)  # the instant: as soon as the journal holds kill_rows samples
        os.waitpid(pid, 0)
    flushed = int(ring.header[H_WRITTEN])
    left = sum(b.shape[0] for b in read_blocks(jp))
    rec = recover_run(path)
    again = recover_run(path)
    data = _all_datasets_read(path)
    kept = rec.samples["run"]
    g = {k: data[f"runs/run/{k}"] for k in names}
    problems = []
    if not flushed <= kept == left <= committed:
        problems.append(f"kept {kept}, fsynced {flushed}, whole in journal {left}, committed {committed}")
    if not all(_same_bits(g[k], record[:kept, i]) for i, k in enumerate(names)):
        problems.append("recovered samples differ from the record")
    if data["__status__"] != RECOVERED or again.samples != rec.samples or jp.exists() \
            or Path(str(path) + ".tmp").exists():
        problems.append(f"status {data['__status__']!r}, second recovery {again.samples}")
    line = f"writer seed {seed}: killed at >= {kill_rows} samples; kept {kept} (fsynced {flushed})"
    return not problems, line + ("; " + "; ".join(problems) if problems else "")


def session_config(tmp: Path, seed: int) -> Path:
    doc = yaml.safe_load((ROOT / "configs" / "paper.yaml").read_text())
    doc["device"] = {**(doc.get("device") or {}), "pace": False, "realtime": False, "read_timeout_s": 1.0,
                     "fault_latch": str(tmp / "latch")}
    doc["stage"] = {**(doc.get("stage") or {}), "seed": seed}
    p = tmp / "cfg.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def session_trial(seed: int, tmp: Path) -> tuple[bool, str]:
    """One kill -9 of a track session's supervisor on the mock; returns (passed, one line)."""
    from piezoctl.devices.mock import MockHardware

    rng = np.random.default_rng(seed)
    kill_rows = int(rng.integers(500, 40_000))
    tmp = tmp / f"s{seed}"
    tmp.mkdir(parents=True)
    run = tmp / "run"
    env = {**os.environ, "PIEZOCTL_MOCK_LOG": str(tmp / "ao"), "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-m", "piezoctl", "track", str(session_config(tmp, seed)), "--device",
                          "mock", "--omega", "30", "--duration", "60", "--out", str(run)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        line = p.stdout.readline()
        m = re.search(r"loop process pid (\d+)", line)
        if not m:
            return False, f"session seed {seed}: did not start: {line}{p.stderr.read()}"
        child = int(m.group(1))
        jp = journal_path(run / "traces.h5")
        _wait(lambda: jp.exists() and os.path.getsize(jp) > 0, "the journal")
        meta_end = read_meta(jp)[1]
        n_cols = len(read_meta(jp)[0].columns)
        _wait(lambda: os.path.getsize(jp) >= meta_end + kill_rows * 8 * n_cols or p.poll() is not None,
              f"{kill_rows} samples in the journal")
        p.kill()
        p.wait()
        _wait(lambda: _gone(child), "the loop process to ramp out and exit")  # PDEATHSIG: it ramps safe
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    shutil.copy(jp, tmp / "journal.at-kill")
    left = sum(b.shape[0] for b in read_blocks(tmp / "journal.at-kill"))
    outs = [subprocess.run([sys.executable, "-m", "piezoctl", "recover", str(run)], capture_output=True, text=True,
                           cwd=ROOT, env=env) for _ in range(2)]
    problems = []
    if any(o.returncode != 0 for o in outs):
        problems.append(f"recover failed: {outs[0].stderr.strip()} {outs[1].stderr.strip()}")
    data = _all_datasets_read(run / "traces.h5")
    g = next(k.split("/")[1] for k in data if k.startswith("runs/"))
    t = data[f"runs/{g}/t"]
    kept = t.size
    m0 = re.search(r": (\d+) samples up to t = ([0-9.]+) s", outs[0].stdout)
    if not m0 or int(m0.group(1)) != kept or f"status: {RECOVERED}" not in outs[1].stdout:
        problems.append(f"recover printed {outs[0].stdout!r} / {outs[1].stdout!r}")
    if kept != left or kept < kill_rows - 4096:
        problems.append(f"kept {kept}, whole in the journal {left}, killed at >= {kill_rows}")
    if not _same_bits(t, np.arange(kept) * 1e-4):
        problems.append("t is not k·ΔT bit for bit")
    ao = MockHardware(str(tmp / "ao")).writes
    u_out = data[f"runs/{g}/u_out"]
    if kept and not _is_run_of(u_out, ao):
        problems.append("u_out is not a run of the AO log")
    if ao.size < 2 or abs(ao[-1]) > 20.0 / 65535 or np.abs(np.diff(ao)).max() > 1e4 * 1e-4:
        problems.append(f"the AO log does not end at the safe 0 V within the slew limit (last {ao[-1]:.6f} V)")
    if data["__status__"] != RECOVERED:
        problems.append(f"status {data['__status__']!r}")
    line = f"session seed {seed}: killed at >= {kill_rows} samples; kept {kept}"
    return not problems, line + ("; " + "; ".join(problems) if problems else "")


def _is_run_of(seq: np.ndarray, log: np.ndarray) -> bool:
    """Whether ``seq`` appears in ``log`` as consecutive values, bit for bit."""
    s, lg = np.ascontiguousarray(seq, "<f8").view("<u8"), np.ascontiguousarray(log, "<f8").view("<u8")
    for start in np.flatnonzero(lg == s[0]):
        if start + s.size <= lg.size and np.array_equal(lg[start:start + s.size], s):
            return True
    return False
