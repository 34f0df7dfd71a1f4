"""kill -9 at seeded instants, torn and damaged journals, ``piezoctl recover`` (issue 15, item 7).

The battery's trials are in :mod:`kill_battery` (``make soak`` runs 200 of
them); here a CI-fast, seeded subset.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from kill_battery import COLUMNS, session_trial, writer_trial
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.io.journal import MAX_BLOCK_ROWS, journal_path, read_blocks
from piezoctl.io.stream import RECOVERED, TraceStream, mark_status, read_status, recover_run

pytestmark = pytest.mark.faults
runner = CliRunner()
WRITER_TRIALS = 50
SESSION_TRIALS = 3


def test_kill_9_of_the_writer_at_seeded_instants(tmp_path):
    results = [writer_trial(seed, tmp_path) for seed in range(WRITER_TRIALS)]
    failed = [line for ok, line in results if not ok]
    print(f"kill -9 battery (writer): {WRITER_TRIALS - len(failed)} of {WRITER_TRIALS} recovered readable and "
          "bit-identical")
    assert not failed, "\n".join(failed)


@pytest.mark.parametrize("seed", range(1000, 1000 + SESSION_TRIALS))
def test_kill_9_of_a_session_supervisor(tmp_path, seed):
    ok, line = session_trial(seed, tmp_path)
    assert ok, line


def small_run(tmp_path, blocks=(5, 4096, 7, 300)):
    """A closed-not-marked run dir: returns the trace path and the record written."""
    rng = np.random.default_rng(7)
    path = tmp_path / "run" / "traces.h5"
    path.parent.mkdir()
    s = TraceStream(path, "run", COLUMNS, {"a_v": 1.5}, "x: 1\n")
    rows = []
    for m in blocks:
        r = rng.standard_normal((m, len(COLUMNS)))
        s.append({k: r[:, i] for i, (k, _u) in enumerate(COLUMNS)})
        rows.append(r)
    s.sync()
    s.journal.close()  # the writer died here: no close(), no mark_status()
    return path, np.concatenate(rows)


def test_a_journal_cut_at_any_byte_recovers_its_whole_blocks(tmp_path):
    path, record = small_run(tmp_path, blocks=(3, 2, 4))
    jp = journal_path(path)
    full = jp.read_bytes()
    ends, n = [], 0
    for b in read_blocks(jp):
        n += b.shape[0]
        ends.append(n)
    size_of = {}  # byte length of the journal up to the end of each block (24-byte header + rows)
    head = len(full) - sum(24 + 8 * len(COLUMNS) * m for m in (3, 2, 4))
    acc = head
    for m, e in zip((3, 2, 4), ends, strict=True):
        acc += 24 + 8 * len(COLUMNS) * m
        size_of[e] = acc
    for cut in range(head, len(full) + 1):
        jp.write_bytes(full[:cut])
        whole = max([e for e, sz in size_of.items() if sz <= cut], default=0)
        got = sum(b.shape[0] for b in read_blocks(jp))
        assert got == whole, cut
    # a flipped bit anywhere in a block's header or payload ends the journal before that block
    for pos in range(head, len(full), 37):
        bad = bytearray(full)
        bad[pos] ^= 0x10
        jp.write_bytes(bytes(bad))
        got = sum(b.shape[0] for b in read_blocks(jp))
        assert got == max([e for e, sz in size_of.items() if sz <= pos], default=0), pos


def test_recover_rebuilds_marks_and_is_idempotent(tmp_path):
    path, record = small_run(tmp_path)
    assert read_status(path) == "running"
    r = runner.invoke(app, ["recover", str(path.parent)])
    assert r.exit_code == 0, r.output
    n = record.shape[0]
    assert f"run: {n} samples up to t = {record[-1, 0]:.4f} s (rebuilt from the journal); status: {RECOVERED}" \
        in r.output
    with h5py.File(path) as f:
        g = f["runs/run"]
        assert f.attrs["status"] == g.attrs["status"] == RECOVERED and g.attrs["a_v"] == 1.5
        for i, (k, units) in enumerate(COLUMNS):
            assert np.array_equal(g[k][()].view("u8"), record[:, i].view("u8")) and g[k].attrs["units"] == units
            assert g[k].fletcher32 and g[k].compression == "gzip"  # checksummed chunks: damage reads as an error
    assert not journal_path(path).exists()
    before = path.read_bytes()
    r2 = runner.invoke(app, ["recover", str(path.parent)])
    assert r2.exit_code == 0 and f"run: {n} samples" in r2.output and "(nothing to do)" in r2.output
    assert path.read_bytes() == before  # idempotent: nothing rewritten


def test_a_cleanly_closed_session_keeps_no_journal_and_recover_leaves_it(tmp_path):
    path, record = small_run(tmp_path)
    s_path = tmp_path / "b" / "traces.h5"
    s_path.parent.mkdir()
    s = TraceStream(s_path, "run", COLUMNS, {}, "x: 1\n")
    s.append({k: record[:, i] for i, (k, _u) in enumerate(COLUMNS)})
    s.write_extra("ramp_out_u", np.linspace(1, 0, 5), "V", "shutdown ramp outputs")
    assert np.array_equal(s.ds["u"], record[:, 4])  # what the supervisor reads before the close
    s.close({"samples": record.shape[0]})
    mark_status(s_path, "completed")
    assert not journal_path(s_path).exists()
    rec = recover_run(s_path)
    assert rec.action == "nothing to do" and rec.status == "completed"
    with h5py.File(s_path) as f:
        assert f["runs/run/ramp_out_u"].shape == (5,) and f["runs/run"].attrs["samples"] == record.shape[0]


def test_killed_between_final_status_and_journal_removal(tmp_path):
    path, record = small_run(tmp_path)
    jp = journal_path(path)
    saved = jp.read_bytes()
    recover_run(path)
    mark_status(path, "completed")  # as if the session had finished
    jp.write_bytes(saved)  # ... and died before removing its journal
    rec = recover_run(path)
    assert rec.status == "completed" and not jp.exists() and rec.samples == {"run": record.shape[0]}


def test_recover_refuses_what_is_not_a_run(tmp_path):
    r = runner.invoke(app, ["recover", str(tmp_path)])
    assert r.exit_code == 1 and "no traces.h5 or traces.journal" in r.output
    (tmp_path / "traces.journal").write_bytes(b"garbage, not a journal header")
    r = runner.invoke(app, ["recover", str(tmp_path)])
    assert r.exit_code == 1 and "not a piezoctl trace journal" in r.output
    assert "Traceback" not in r.output


def test_blocks_are_bounded_and_checksummed(tmp_path):
    path, _ = small_run(tmp_path, blocks=(MAX_BLOCK_ROWS + 10,))
    assert [b.shape[0] for b in read_blocks(journal_path(path))] == [MAX_BLOCK_ROWS, 10]
    raw = bytearray(journal_path(path).read_bytes())
    raw[-1] ^= 1  # the last payload byte: the second block's CRC fails, the first stands
    journal_path(path).write_bytes(bytes(raw))
    assert [b.shape[0] for b in read_blocks(journal_path(path))] == [MAX_BLOCK_ROWS]


def test_columns_take_attributes_and_read_like_datasets(tmp_path):
    """What the supervisor does with ``stream.ds``: long names set after creation, samples read back."""
    path = tmp_path / "traces.h5"
    s = TraceStream(path, "run", COLUMNS, {}, "x: 1\n")
    s.ds["x"].attrs["long_name"] = "sensor position, calibrated"
    r = np.arange(20.0).reshape(10, 2).repeat(4, axis=1)[:, : len(COLUMNS)]
    s.append({k: r[:, i] for i, (k, _u) in enumerate(COLUMNS)})
    assert np.array_equal(s.ds["x"][()], r[:, 2]) and np.array_equal(np.asarray(s.ds["u"]), r[:, 4])
    assert s.f.id.get_vfd_handle() >= 0  # the file a forked loop process closes its descriptor of
    s._drop_shadow()  # e.g. a write error of the file to be: the close rebuilds from the journal
    s.close({})
    mark_status(path, "completed")
    with h5py.File(path) as f:
        assert f["runs/run/x"].attrs["long_name"] == "sensor position, calibrated"
        assert np.array_equal(f["runs/run/x"][()], r[:, 2]) and f.attrs["status"] == "completed"


def test_killed_after_the_close_before_the_final_status_keeps_extras(tmp_path):
    path = tmp_path / "traces.h5"
    s = TraceStream(path, "run", COLUMNS, {}, "x: 1\n")
    r = np.ones((50, len(COLUMNS)))
    s.append({k: r[:, i] for i, (k, _u) in enumerate(COLUMNS)})
    s.write_extra("ramp_out_u", np.linspace(1, 0, 5), "V", "shutdown ramp outputs")
    s.close({"reason": "completed"})  # ... and killed here, before mark_status
    rec = recover_run(path)
    assert rec.action == "closed before the kill; marked" and rec.samples == {"run": 50}
    assert not journal_path(path).exists()
    with h5py.File(path) as f:
        g = f["runs/run"]
        assert f.attrs["status"] == g.attrs["status"] == RECOVERED and g["ramp_out_u"].shape == (5,)
        assert g.attrs["reason"] == "completed"


def test_recover_refuses_a_journal_a_live_session_still_writes(tmp_path):
    path = tmp_path / "run" / "traces.h5"
    path.parent.mkdir()
    s = TraceStream(path, "run", COLUMNS, {}, "x: 1\n")
    r = runner.invoke(app, ["recover", str(path.parent)])
    assert r.exit_code == 1 and "still writing it" in r.output
    assert read_status(path) == "running" and journal_path(path).exists()  # untouched
    s.journal.close()  # the session's processes ended
    assert recover_run(path).status == RECOVERED
