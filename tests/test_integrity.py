"""Outputs are written whole or not at all: full and read-only disks, Ctrl-C, races, kills (issue 15, 8 and 10).

Each test names the defect it guards; all fail on the code before the fix
(a traceback, a segfault, exit 0 or 1 instead of 130, a staging folder left).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import PAPER, ROOT
from typer.testing import CliRunner

from piezoctl.cli import app

runner = CliRunner()
SHORT = ("-d", "0.05", "--no-report")


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_line_error(r, *needles):
    """The command failed with exactly one 'error:' line holding every needle, and no traceback."""
    assert r.exit_code not in (0, None), r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, r.output
    assert "Traceback" not in r.output
    for n in needles:
        assert n in errors[0], r.output
    return errors[0]


def tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones included) with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture
def no_space(monkeypatch):
    """Every fsync fails with ENOSPC: the disk is full when the data must reach it."""

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)


# -- item 8: full disk, read-only disk, impossible --out ------------------------------------


@pytest.mark.parametrize("command", [
    ("simulate", *SHORT),
    ("calibrate",),
    ("identify", "-d", "1", "--band", "20", "2000"),
])
def test_full_disk_is_one_line_and_keeps_earlier_runs(tmp_path, no_space, command):
    earlier = tmp_path / "runs" / "earlier"
    earlier.mkdir(parents=True)
    (earlier / "traces.h5").write_bytes(b"earlier data")
    before = tree(tmp_path / "runs")
    r = invoke(*command, "--out", tmp_path / "runs" / "new")
    one_line_error(r, str(tmp_path / "runs" / "new"), "No space left on device")
    assert tree(tmp_path / "runs") == before  # nothing new, nothing changed, no staging folder


def test_full_disk_in_compare_is_one_line_and_keeps_the_finished_parts(tmp_path, monkeypatch):
    import builtins

    import piezoctl.io.atomic as atomic

    out = tmp_path / "cmp"
    args = ("compare", PAPER, "-c", "emk", "-w", "10,30", "-d", "0.05", "--scheduler", "serial",
            "--no-report", "--out", out)
    assert invoke(*args).exit_code == 0
    victim = sorted((out / "parts").glob("*.json"))[0]
    victim.unlink()  # one run to compute again
    before = tree(out)

    class Full:  # a file on a full disk: opening works, writing fails (ext4 reserves blocks at write)
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def open_full_for_parts(path, mode="r", *a, **k):  # the disk fills up when a part file is written
        fh = builtins.open(path, mode, *a, **k)  # noqa: SIM115  (closed by Full or by the caller)
        return Full(fh) if "/parts/" in str(path) and "w" in mode else fh

    monkeypatch.setattr(atomic, "open", open_full_for_parts, raising=False)
    r = invoke(*args)
    one_line_error(r, str(out / "parts"), "No space left on device")
    after = tree(out)
    assert {k: v for k, v in after.items() if k != ".lock"} == {k: v for k, v in before.items() if k != ".lock"}


def test_a_failed_sync_of_the_parts_is_one_line(tmp_path, monkeypatch):
    """Parts are made durable by one syncfs a second; a write-back error it reports (EIO) fails the
    compare with one line naming the parts folder, and a second compare finishes the folder."""
    import ctypes

    import piezoctl.io.atomic as atomic

    calls = []

    def failing_syncfs(fd):
        calls.append(os.readlink(f"/proc/self/fd/{fd}") if Path("/proc/self/fd").is_dir() else fd)
        ctypes.set_errno(errno.EIO)
        return -1

    out = tmp_path / "cmp"
    args = ("compare", PAPER, "-c", "emk", "-w", "10,30", "-d", "0.05", "--scheduler", "serial",
            "--no-report", "--out", out)
    monkeypatch.setattr(atomic, "_syncfs", lambda: failing_syncfs)
    r = invoke(*args)
    one_line_error(r, str(out / "parts"), "Input/output error", "EIO")
    assert calls and all(str(c).endswith("/parts") for c in calls if isinstance(c, str))
    monkeypatch.undo()
    r = invoke(*args)
    assert r.exit_code == 0, r.output
    assert len(list((out / "parts").glob("*.json"))) == 2


def test_sync_filesystem_makes_the_parts_durable_once_per_group(tmp_path, monkeypatch):
    """Writing parts costs no fsync per file; flush() ends with one sync of the parts' file system."""
    import piezoctl.io.atomic as atomic
    from piezoctl.io.parts import PartStore

    fsyncs, syncs = [], []
    monkeypatch.setattr(os, "fsync", lambda fd: fsyncs.append(fd))
    monkeypatch.setattr(atomic, "_syncfs", lambda: (lambda fd: syncs.append(fd) or 0))
    with PartStore(tmp_path / "c", {"kind": "test"}) as store:
        fsyncs.clear()
        for i in range(20):
            store.write({"key": f"k{i:02d}", "traces": False}, None)
        store.flush()
        assert fsyncs == [] and len(syncs) == 1
        store.flush()  # nothing new: no second sync
        assert len(syncs) == 1
        assert sorted(store.done([f"k{i:02d}" for i in range(20)])) == [f"k{i:02d}" for i in range(20)]
        writer = store._thread
        assert writer is not None and writer.is_alive()
    assert not writer.is_alive() and store._thread is None  # close() ended the writer thread
    reopened = PartStore(tmp_path / "c", {"kind": "test"})  # read back from the files, digests checked
    try:
        assert len(reopened.done([f"k{i:02d}" for i in range(20)])) == 20 and not reopened.damaged
    finally:
        reopened.close()


def _can_mount(path: Path, *options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(path)],
                       capture_output=True)
    return r.returncode == 0


@pytest.fixture
def tiny_disk(tmp_path):
    """A 256 kB tmpfs (needs root; skipped elsewhere)."""
    where = tmp_path / "tiny"
    if not _can_mount(where, "size=256k"):
        pytest.skip("cannot mount a tmpfs here (not root)")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.fixture
def read_only_disk(tmp_path):
    """A read-only tmpfs (needs root; skipped elsewhere)."""
    where = tmp_path / "ro"
    if not _can_mount(where, "size=64k", "ro"):
        pytest.skip("cannot mount a tmpfs here (not root)")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def test_really_full_disk_simulate_no_segfault(tiny_disk):
    """On a real full disk h5py crashed (rc 139) after ENOSPC: the file is now built in memory."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "piezoctl", "simulate", "-d", "2", "--no-report",
                        "--out", str(tiny_disk / "run")], capture_output=True, text=True, cwd=ROOT, env=env)
    assert r.returncode == 1, (r.returncode, r.stderr[-2000:])
    assert r.stderr.strip().splitlines()[-1].startswith("error: cannot write ")
    assert "No space left on device" in r.stderr and "Traceback" not in r.stderr
    assert list(tiny_disk.iterdir()) == []


@pytest.mark.parametrize("command", [
    ("simulate", *SHORT),
    ("calibrate",),
    ("compare", PAPER, "-c", "emk", "-w", "10", "-d", "0.05", "--scheduler", "serial", "--no-report"),
    ("track", "-d", "0.05"),
])
def test_read_only_disk_is_one_line(read_only_disk, command):
    r = invoke(*command, "--out", read_only_disk / "x")
    one_line_error(r, str(read_only_disk / "x"), "Read-only file system")


@pytest.mark.parametrize("command", [
    ("simulate", *SHORT),
    ("calibrate",),
    ("identify", "-d", "1", "--band", "20", "2000"),
    ("compare", PAPER, "-c", "emk", "-w", "10", "-d", "0.05", "--scheduler", "serial", "--no-report"),
    ("track", "-d", "0.05"),
])
def test_out_under_a_file_is_one_line(tmp_path, command):
    (tmp_path / "notes.txt").write_text("keep me")
    r = invoke(*command, "--out", tmp_path / "notes.txt" / "run")
    one_line_error(r, "notes.txt")
    assert r.exit_code == 2
    assert (tmp_path / "notes.txt").read_text() == "keep me"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_out_under_proc_is_one_line():
    r = invoke("simulate", *SHORT, "--out", "/proc/piezoctl-test-run")
    one_line_error(r, "/proc/piezoctl-test-run")


# -- item 10: atomic outputs, cleaned up ---------------------------------------------------


def test_stale_staging_folders_are_swept_and_only_ours(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    pid = dead_pid()
    marked = runs / f".old.partial-{pid}"  # left by a kill, with our marker
    marked.mkdir()
    (marked / ".piezoctl-stage").write_text(json.dumps({"pid": pid, "host": os.uname().nodename,
                                                        "start": None, "created": time.time()}))
    (marked / "traces.h5").write_bytes(b"\0" * 1000)
    legacy = runs / f".older.partial-{pid}"  # left by an earlier version: only run files
    legacy.mkdir()
    (legacy / "config.yaml").write_text("{}\n")
    (legacy / "traces.h5").write_bytes(b"\0" * 1000)
    tmp_file = runs / f".hysteresis.h5.tmp-{pid}"
    tmp_file.write_bytes(b"partial")
    alive = runs / f".busy.partial-{os.getpid()}"  # a live writer's: kept
    alive.mkdir()
    (alive / ".piezoctl-stage").write_text(json.dumps({"pid": os.getpid(), "host": os.uname().nodename,
                                                       "start": None, "created": time.time()}))
    foreign = runs / f".photos.partial-{pid}"  # not ours: other files, no marker
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"jpeg")
    r = invoke("simulate", *SHORT, "--out", runs / "new")
    assert r.exit_code == 0, r.output
    assert not marked.exists() and not legacy.exists() and not tmp_file.exists()
    assert alive.exists() and (foreign / "holiday.jpg").read_bytes() == b"jpeg"
    assert sorted(p.name for p in runs.iterdir()) == sorted([".busy.partial-" + str(os.getpid()),
                                                             f".photos.partial-{pid}", "new"])


@pytest.mark.parametrize(("command", "hook"), [
    (("simulate", *SHORT), "piezoctl.io.traces.write_run_group"),
    (("calibrate",), "piezoctl.io.hysteresis_file.stamp_provenance"),
])
def test_ctrl_c_during_the_write_exits_130_with_nothing_written(tmp_path, monkeypatch, command, hook):
    """SIGINT while an HDF5 file is being written: exit 130, no folder, no staging folder."""
    import importlib

    module_name, name = hook.rsplit(".", 1)
    module = importlib.import_module(module_name)
    real = getattr(module, name)
    sent = []

    def interrupted(*a, **k):
        sent.append(True)
        os.kill(os.getpid(), signal.SIGINT)  # the user's Ctrl-C lands mid-write
        return real(*a, **k)

    monkeypatch.setattr(module, name, interrupted)
    runs = tmp_path / "runs"
    r = invoke(*command, "--out", runs / "run")
    assert sent
    assert r.exit_code == 130, (r.exit_code, r.output)
    assert "interrupted: nothing was written" in r.output and "Traceback" not in r.output
    assert list(runs.iterdir()) == []


def test_ctrl_c_of_a_real_simulate_while_it_writes(tmp_path):
    """A real SIGINT, sent once the staging folder exists (the write is under way)."""
    runs = tmp_path / "runs"
    runs.mkdir()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "piezoctl", "simulate", "-d", "20", "--no-report",
                             "--out", str(runs / "run")], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if any(p.name.startswith(".run.partial-") for p in runs.iterdir()):
            proc.send_signal(signal.SIGINT)
            break
        time.sleep(0.001)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    assert "interrupted: nothing was written" in err and "Traceback" not in err
    assert list(runs.iterdir()) == []


def test_two_runs_racing_for_one_out(tmp_path, monkeypatch):
    """The other run renames its folder into place first: this one says so in one line."""
    import piezoctl.sim.run_folder as run_folder

    final = tmp_path / "runs" / "run"
    real = run_folder.write_traces

    def racing(path, *a, **k):
        real(path, *a, **k)
        final.mkdir()  # the other simulate --out X wins the rename
        (final / "traces.h5").write_bytes(b"the other run's")

    monkeypatch.setattr(run_folder, "write_traces", racing)
    r = invoke("simulate", *SHORT, "--out", final)
    one_line_error(r, str(final), "another run wrote it")
    assert (final / "traces.h5").read_bytes() == b"the other run's"
    assert sorted(p.name for p in final.parent.iterdir()) == ["run"]


def test_atomic_write_leaves_old_or_new(tmp_path, monkeypatch):
    """A failed rewrite of a table keeps the old file and leaves no temporary file."""
    from piezoctl.io.tables import Table, write_tables

    t = Table(["a"], [[1.0]])
    write_tables(tmp_path, "mae", ["a"], [[1.0]], [t], {"rows": 1})
    before = tree(tmp_path)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as info:
        write_tables(tmp_path, "mae", ["a"], [[2.0]], [t], {"rows": 2})
    assert info.value.errno == errno.ENOSPC and "mae.csv" in str(info.value)
    assert tree(tmp_path) == before


def test_large_files_are_built_on_disk_after_a_free_space_check(tmp_path, monkeypatch):
    """Above the in-memory limit traces.h5 is built under its temporary name, checksummed, renamed;
    with too little free space it is refused in one line before HDF5 writes anything."""
    import shutil as sh
    from collections import namedtuple

    import h5py

    import piezoctl.io.hdf5 as hdf5

    monkeypatch.setattr(hdf5, "IN_MEMORY_MAX_BYTES", 1000)
    r = invoke("simulate", *SHORT, "--out", tmp_path / "big")
    assert r.exit_code == 0, r.output
    path = tmp_path / "big" / "traces.h5"
    assert path.read_bytes().startswith(hdf5.MAGIC)
    hdf5.verified_bytes(path)
    with h5py.File(path, "r") as f:
        assert f["runs"][next(iter(f["runs"]))]["x"].fletcher32

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(sh, "disk_usage", lambda p: usage(10**9, 10**9 - 1000, 1000))
    r = invoke("simulate", *SHORT, "--out", tmp_path / "runs" / "full")
    one_line_error(r, str(tmp_path / "runs" / "full" / "traces.h5"), "MB free")
    assert list((tmp_path / "runs").iterdir()) == []


def test_track_refuses_a_disk_without_room_for_its_samples(tmp_path, monkeypatch):
    """Issue 15 item 8: a full disk made `track` segfault inside HDF5; now it is refused before writing."""
    import collections

    import piezoctl.session.supervisor as supervisor

    usage = collections.namedtuple("usage", "total used free")
    seen = []

    def tiny(path):
        seen.append(Path(path))
        return usage(10**6, 10**6 - 1000, 1000)  # 1 kB free

    monkeypatch.setattr(supervisor.shutil, "disk_usage", tiny)
    out = tmp_path / "session"
    r = invoke("track", PAPER, "--device", "mock", "-c", "proposed", "-w", "30", "-d", "0.05", "-q", "--out", out)
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and f"cannot write {out}" in lines[0] and "MB free; nothing was written" in lines[0]
    assert "Traceback" not in r.output
    assert not out.exists() and seen == [out]  # measured on the session's own folder, then removed


@pytest.mark.parametrize("kind", ["bytes", "memoryview", "str"])
def test_atomic_write_in_pieces_gives_the_bytes_back(tmp_path, monkeypatch, kind):
    """Large outputs are handed to write(2) in pieces (large writes stalled 0.3-0.7 s per 30 MB here);
    the file holds exactly the data, whatever its type and however it divides into pieces."""
    import io

    import numpy as np

    import piezoctl.io.atomic as atomic

    monkeypatch.setattr(atomic, "WRITE_CHUNK_BYTES", 1000)
    raw = np.random.default_rng(7).bytes(10_500)
    data = {"bytes": raw, "memoryview": io.BytesIO(raw).getbuffer(), "str": raw.hex()}[kind]
    atomic.atomic_write(tmp_path / "f", data)
    expected = raw.hex().encode() if kind == "str" else raw
    assert (tmp_path / "f").read_bytes() == expected
    assert [p.name for p in tmp_path.iterdir()] == ["f"]
