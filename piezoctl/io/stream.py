"""Streaming a session's trace to disk while it runs, so that no acquired sample is lost.

The loop (in its own process) writes each sample into a :class:`SharedRing`
and bumps a committed counter; a writer thread of the supervisor process
(:class:`StreamWriter`) appends what is committed to the append-only journal
``traces.journal`` (:mod:`piezoctl.io.journal`: checksummed blocks, never
rewritten) at least every 0.1 s, then fsyncs it.  The loop never touches a
file.  ``traces.h5`` is a skeleton (status ``running``, no samples) while the
session runs; at the close it is written whole from the journal under a
temporary name and renamed into place (:meth:`TraceStream.close`).

File status (root and run-group attribute ``status``): ``running`` until the
session's end is on disk; ``completed``, ``aborted: <reason>`` or
``interrupted`` (the signal in ``stop_signal``) written after the file was
closed cleanly (:func:`mark_status`, which then removes the journal).

Recovery of a run left by a killed session (``piezoctl recover RUN_DIR``,
:func:`recover_run`): a journal still there means the session never
finished; ``traces.h5`` is rebuilt from the journal's whole blocks, every
sample bit for bit as the loop recorded it, status ``interrupted:
recovered``.  Crash consistent by construction: at any instant the journal
holds every block written before it (a torn last block is dropped), and
``traces.h5`` is either the old file or the new one.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import threading
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from piezoctl.errors import DataError
from piezoctl.io.journal import (
    H5Builder,
    JournalMeta,
    JournalWriter,
    fsync_dir,
    journal_path,
    lock_for_recovery,
    read_blocks,
    read_columns,
    write_h5,
)

#: Header slots of the shared ring (float64).
H_N, H_WRITTEN, H_LAST_U, H_PHASE, H_BEAT, H_OVERRUNS, H_RAMP_N = range(7)
N_HEADER = 8
FLUSH_PERIOD_S = 0.05
RECOVERED = "interrupted: recovered"
#: The file to be is fsynced every this many journal fsyncs (~1 s), so that the close has little left to do.
SHADOW_SYNC_EVERY = 20


class SharedRing:
    """Loop samples and ramp outputs in memory shared between the loop and the supervisor.

    Parameters
    ----------
    n_cols : int
        Values per sample.
    capacity : int
        Samples the ring holds before the writer must have drained them.
    ramp_capacity : int
        Ramp outputs (t in s, u in V) kept for the file.
    """

    def __init__(self, n_cols: int, capacity: int = 1 << 17, ramp_capacity: int = 1 << 16):
        self.n_cols, self.capacity, self.ramp_capacity = n_cols, capacity, ramp_capacity
        size = 8 * (N_HEADER + capacity * n_cols + 3 * ramp_capacity)
        self._mm = mmap.mmap(-1, size, mmap.MAP_SHARED)
        buf = np.frombuffer(self._mm, dtype=np.float64)
        self.header = buf[:N_HEADER]
        self.data = buf[N_HEADER:N_HEADER + capacity * n_cols].reshape(capacity, n_cols)
        self.ramp = buf[N_HEADER + capacity * n_cols:].reshape(ramp_capacity, 3)  # t, u, phase

    def rows(self, a: int, b: int) -> np.ndarray:
        """Copy of samples a..b-1 (b - a <= capacity), shape (b - a, n_cols)."""
        i, j = a % self.capacity, b % self.capacity
        if b - a == 0:
            return np.zeros((0, self.n_cols))
        if i < j:
            return self.data[i:j].copy()
        return np.concatenate([self.data[i:], self.data[:j]])

    def add_ramp(self, t_s: float, u_v: float, phase: int) -> None:
        """Log one ramp output (phase 1: in, 3: out)."""
        n = int(self.header[H_RAMP_N])
        if n < self.ramp_capacity:
            self.ramp[n] = (t_s, u_v, phase)
            self.header[H_RAMP_N] = n + 1


class _Column:
    """One column of a :class:`TraceStream`: ``col[()]`` reads its samples from the journal,
    ``col.attrs[k] = v`` sets a dataset attribute of the final file."""

    def __init__(self, stream: TraceStream, name: str):
        self.stream, self.name = stream, name
        self.attrs = _ColumnAttrs(stream, name)

    def __getitem__(self, key):
        return read_columns(self.stream.journal.path, [self.name])[self.name][key]

    def __array__(self, dtype=None, copy=None):
        a = self[()]
        return a if dtype is None else a.astype(dtype)


class _ColumnAttrs(MutableMapping):
    """Dataset attributes of one column, kept for the final file (and set on the file to be)."""

    def __init__(self, stream: TraceStream, name: str):
        self.stream, self.name = stream, name

    def _own(self) -> dict:
        return self.stream.col_attrs.setdefault(self.name, {})

    def __getitem__(self, k):
        return self._own()[k]

    def __setitem__(self, k, v) -> None:
        self._own()[k] = v
        if self.stream.shadow is not None:
            try:
                self.stream.shadow.ds[self.stream.names.index(self.name)].attrs[k] = v
            except Exception:
                self.stream._drop_shadow()

    def __delitem__(self, k) -> None:
        del self._own()[k]

    def __iter__(self):
        return iter(self._own())

    def __len__(self) -> int:
        return len(self._own())


class _JournalColumns(Mapping):
    """The columns of a :class:`TraceStream` by name (``stream.ds["e"][()]``, ``stream.ds["e"].attrs``)."""

    def __init__(self, stream: TraceStream):
        self.stream = stream

    def __getitem__(self, name: str) -> _Column:
        if name not in self.stream.names:
            raise KeyError(name)
        return _Column(self.stream, name)

    def __iter__(self):
        return iter(self.stream.names)

    def __len__(self) -> int:
        return len(self.stream.names)


class TraceStream:
    """A session's trace, streamed to an append-only journal and made into ``traces.h5`` at close.

    At creation ``traces.journal`` gets its header and ``traces.h5`` a
    skeleton (no samples, status ``running``); :meth:`append` adds samples to
    the journal only; :meth:`close` writes the whole ``traces.h5`` from the
    journal under a temporary name and renames it into place.  The journal is
    removed by :func:`mark_status`, once the final status is on disk.

    Parameters
    ----------
    path : Path
        Trace file to create (must not exist, nor its journal).
    group : str
        Run name, the group ``/runs/<group>``.
    columns : sequence of (name, units)
        Datasets, ``t`` first (the dimension scale).
    attrs : dict
        Run-group attributes.
    config_yaml : str
        Resolved config, stored as a root attribute.

    Attributes
    ----------
    n : int
        Samples appended.
    ds : mapping of str to ndarray
        The samples in the journal, by column (read on access).
    """

    def __init__(self, path: Path, group: str, columns, attrs: dict, config_yaml: str, kind: str = "track"):
        self.path = Path(path)
        if self.path.exists():
            raise DataError(f"{self.path}: trace file already exists; refusing to overwrite it")
        self.names = [name for name, _units in columns]
        meta = JournalMeta(group, [(name, units) for name, units in columns],
                           {k: ("none" if v is None else v) for k, v in attrs.items()}, config_yaml, kind)
        self.journal = JournalWriter(journal_path(self.path), meta)
        self.extras: list = []
        self.n = 0
        self.ds = _JournalColumns(self)
        write_h5(self.journal.path, self.path, status="running")  # the skeleton
        self.shadow: H5Builder | None = H5Builder(self.path, meta)  # the final file, grown as we go
        self._syncs = 0
        self.col_attrs: dict[str, dict] = {}

    @property
    def f(self):
        """The h5py file being grown (a forked loop process closes its descriptor); ValueError when none."""
        if self.shadow is None:
            raise ValueError(f"{self.path}: no HDF5 file open while streaming (journal only)")
        return self.shadow.f

    def append(self, block: dict) -> None:
        """Append equal-length arrays, one per column: to the journal, then to the file to be."""
        m = len(block["t"])
        if m == 0:
            return
        rows = np.column_stack([np.asarray(block[k], dtype=float) for k in self.names])
        self.journal.append(rows)
        self.n += m
        if self.shadow is not None:
            try:
                self.shadow.append(rows)
            except Exception:  # the close then rebuilds the file from the journal
                self._drop_shadow()

    def _drop_shadow(self) -> None:
        shadow, self.shadow = self.shadow, None
        if shadow is not None:
            with contextlib.suppress(Exception):
                shadow.abandon()

    def sync(self) -> None:
        """fsync the journal (every sample appended so far is on disk), then the file to be (less to do at close)."""
        self.journal.sync()
        self._syncs += 1
        if self.shadow is not None and self._syncs % SHADOW_SYNC_EVERY == 0:
            try:
                self.shadow.sync()
            except Exception:
                self._drop_shadow()

    def write_extra(self, name: str, data: np.ndarray, units: str, long_name: str) -> None:
        """A dataset outside the time base (e.g. the shutdown ramp), written at :meth:`close`."""
        self.extras.append((name, np.asarray(data, dtype=float), units, long_name))

    def close(self, attrs: dict | None = None) -> None:
        """Close the journal and write ``traces.h5`` from it with ``attrs`` (status still ``running``).

        Raises
        ------
        DataError
            The file cannot be written (the journal stays, for :func:`recover`).
        """
        self.journal.close()
        final = {k: ("none" if v is None else v) for k, v in (attrs or {}).items()}
        try:
            if self.shadow is not None and self.shadow.n == self.n:
                try:
                    self.shadow.finish("running", final, self.extras)
                    return
                except Exception:
                    self._drop_shadow()
            self._drop_shadow()
            write_h5(self.journal.path, self.path, status="running", attrs=final, extras=self.extras,
                     col_attrs=self.col_attrs)
        except OSError as exc:
            raise DataError(f"{self.path}: cannot write the trace file ({exc}); the samples are kept in "
                            f"{self.journal.path} (piezoctl recover {self.path.parent})") from None


class StreamWriter(threading.Thread):
    """Drain a :class:`SharedRing` into a :class:`TraceStream` every ``FLUSH_PERIOD_S``.

    Parameters
    ----------
    ring : SharedRing
    stream : TraceStream
    convert : callable
        ``rows (m, n_cols) -> dict`` of columns for :meth:`TraceStream.append`.
    """

    def __init__(self, ring: SharedRing, stream: TraceStream, convert):
        super().__init__(name="piezoctl-trace-writer", daemon=True)
        self.ring, self.stream, self.convert = ring, stream, convert
        self.stop_event = threading.Event()
        self.error: BaseException | None = None

    def drain(self) -> None:
        """Append everything committed so far, then flush and fsync."""
        n = int(self.ring.header[H_N])
        done = self.stream.n
        while done < n:
            b = min(n, done + self.ring.capacity // 4)
            self.stream.append(self.convert(self.ring.rows(done, b)))
            done = b
        self.stream.sync()
        self.ring.header[H_WRITTEN] = done

    def run(self) -> None:
        try:
            while not self.stop_event.wait(FLUSH_PERIOD_S):
                self.drain()
            self.drain()
        except BaseException as exc:  # reported by finish()
            self.error = exc

    def finish(self) -> None:
        """Stop after a last drain; re-raise a writer failure as DataError."""
        self.stop_event.set()
        self.join()
        if self.error is not None:
            raise DataError(f"{self.stream.path}: trace writer failed ({self.error})")


def mark_status(path: Path, status: str) -> None:
    """Set the final status of a closed trace file (root and every run), fsync it, drop its journal."""
    with h5py.File(path, "r+") as f:
        f.attrs["status"] = status
        for g in f["runs"].values():
            g.attrs["status"] = status
        f.flush()
        os.fsync(f.id.get_vfd_handle())
    journal_path(path).unlink(missing_ok=True)
    fsync_dir(Path(path).parent)


def read_status(path: Path) -> str:
    """The status attribute of a trace file (``running`` while only its journal is sure)."""
    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs.get("status", "unknown"))
    except OSError:
        if journal_path(path).exists():
            return "running"
        raise


@dataclass
class Recovery:
    """What :func:`recover_run` did.

    Attributes
    ----------
    path : Path
        The trace file.
    samples : dict
        Run name → samples kept.
    t_last_s : dict
        Run name → time of the last sample kept, s (NaN when none).
    action : str
        ``rebuilt from the journal``, ``trimmed to samples_flushed`` or ``nothing to do``.
    status : str
        The file's status afterwards.
    """

    path: Path
    samples: dict
    t_last_s: dict
    action: str
    status: str


def recover_run(path: Path) -> Recovery:
    """Make a trace file left by a killed session readable and consistent (idempotent).

    * A journal next to it (the session never marked its final status):
      ``traces.h5`` is rebuilt from the journal's whole blocks, status
      ``interrupted: recovered``, and the journal removed.
    * No journal, status ``running`` (a file of the older in-place format):
      every time-based dataset is trimmed to ``samples_flushed``.
    * Otherwise nothing changes.

    Raises
    ------
    DataError
        Neither a readable trace file nor a journal.
    """
    path = Path(path)
    jp = journal_path(path)
    action = "nothing to do"
    lock = lock_for_recovery(jp) if jp.exists() else -1
    try:
        Path(str(path) + ".tmp").unlink(missing_ok=True)  # the dead session's file to be: never trusted
        state = _whole_state(path, jp) if jp.exists() else None
        if state == "final":  # killed between marking the final status and removing the journal
            jp.unlink()
        elif state == "closed":  # killed after the close, before the final status: keep its extras
            with h5py.File(path, "r+") as f:
                for g in f["runs"].values():
                    g.attrs["status"] = RECOVERED
                f.attrs["status"] = RECOVERED
                f.flush()
                os.fsync(f.id.get_vfd_handle())
            jp.unlink()
            fsync_dir(path.parent)
            action = "closed before the kill; marked"
        elif jp.exists():
            write_h5(jp, path, status=RECOVERED)
            jp.unlink()
            fsync_dir(path.parent)
            action = "rebuilt from the journal"
        with h5py.File(path, "r+" if action == "nothing to do" else "r") as f:
            samples, t_last = {}, {}
            for name, g in f["runs"].items():
                n = int(g.attrs.get("samples_flushed", g["t"].shape[0] if "t" in g else 0))
                if str(g.attrs.get("status", "")) == "running":
                    for ds in g.values():
                        if isinstance(ds, h5py.Dataset) and ds.maxshape == (None,) and ds.shape[0] > n:
                            ds.resize((n,))
                    g.attrs["status"] = RECOVERED
                    action = "trimmed to samples_flushed"
                samples[name] = n
                t_last[name] = float(g["t"][n - 1]) if n and "t" in g else float("nan")
            if str(f.attrs.get("status", "")) == "running":
                f.attrs["status"] = RECOVERED
            status = str(f.attrs.get("status", "unknown"))
    except OSError as exc:
        raise DataError(f"{path}: cannot open the trace file for recovery ({exc})") from None
    finally:
        if lock >= 0:
            os.close(lock)
    return Recovery(path, samples, t_last, action, status)


def _whole_state(path: Path, journal: Path) -> str | None:
    """``final`` or ``closed`` when ``path`` opens and holds every sample of ``journal``
    (with a final status, or still ``running``), else None (rebuild it)."""
    try:
        with h5py.File(path, "r") as f:
            final = str(f.attrs.get("status", "running")) != "running"
            n = {int(g.attrs.get("samples_flushed", -1)) for g in f["runs"].values()}
    except (OSError, KeyError):
        return None
    try:
        whole = n == {sum(b.shape[0] for b in read_blocks(journal))}
    except DataError:
        whole = final  # a damaged journal: a final file is the record
    return ("final" if final else "closed") if whole else None


def recover(path: Path) -> dict:
    """:func:`recover_run`, returning run name → samples kept."""
    return recover_run(path).samples
