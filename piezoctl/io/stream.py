"""Streaming a session's trace to HDF5 while it runs, so that no acquired sample is lost.

The loop (in its own process) writes each sample into a :class:`SharedRing`
and bumps a committed counter; a writer thread of the supervisor process
(:class:`StreamWriter`) appends what is committed to ``traces.h5`` at least
every 0.1 s, then flushes the file and fsyncs it.  The loop never touches
the file.

File status (root and run-group attribute ``status``): ``running`` while the
session runs; ``completed``, ``aborted: <reason>`` or ``interrupted`` (the signal in ``stop_signal``)
written only after the file was closed cleanly (:func:`mark_status`).

Recovery of a file left by a killed session (status still ``running``): the
attribute ``samples_flushed`` of the run group counts the samples known to be
on disk; :func:`recover` trims every dataset to it and sets the status to
``interrupted: recovered``.  Datasets are contiguous in time, so the file
opens with plain h5py (no SWMR, no ``h5clear``).
"""

from __future__ import annotations

import mmap
import os
import threading
from pathlib import Path

import h5py
import numpy as np

from piezoctl.errors import DataError
from piezoctl.io.traces import LONG_NAMES, stamp_provenance

#: Header slots of the shared ring (float64).
H_N, H_WRITTEN, H_LAST_U, H_PHASE, H_BEAT, H_OVERRUNS, H_RAMP_N = range(7)
N_HEADER = 8
FLUSH_PERIOD_S = 0.05
_OPTS = dict(compression="gzip", compression_opts=4, shuffle=True)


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


class TraceStream:
    """An HDF5 trace file grown block by block.

    Parameters
    ----------
    path : Path
        File to create (must not exist).
    group : str
        Run name, the group ``/runs/<group>``.
    columns : sequence of (name, units)
        Datasets, ``t`` first (the dimension scale).
    attrs : dict
        Run-group attributes.
    config_yaml : str
        Resolved config, stored as a root attribute.
    """

    def __init__(self, path: Path, group: str, columns, attrs: dict, config_yaml: str, kind: str = "track"):
        self.path = Path(path)
        self.f = h5py.File(self.path, "w-")
        f = self.f
        stamp_provenance(f, config_yaml=config_yaml, kind=kind, status="running")
        self.g = f.create_group("runs").create_group(group)
        for k, v in attrs.items():
            self.g.attrs[k] = "none" if v is None else v
        self.g.attrs["status"] = "running"
        self.g.attrs["samples_flushed"] = 0
        self.ds = {}
        for name, units in columns:
            ds = self.g.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(4096,), dtype="f8", **_OPTS)
            ds.attrs["units"] = units
            ds.attrs["long_name"] = LONG_NAMES.get(name, name)
            self.ds[name] = ds
        self.ds["t"].make_scale("t")
        for name, ds in self.ds.items():
            if name != "t":
                ds.dims[0].attach_scale(self.ds["t"])
        self.n = 0
        self.sync()

    def append(self, block: dict) -> None:
        """Append equal-length arrays, one per column."""
        m = len(block["t"])
        if m == 0:
            return
        for name, ds in self.ds.items():
            ds.resize((self.n + m,))
            ds[self.n:] = block[name]
        self.n += m

    def sync(self) -> None:
        """Record the sample count, flush HDF5's buffers and fsync the file."""
        self.g.attrs["samples_flushed"] = self.n
        self.f.flush()
        os.fsync(self.f.id.get_vfd_handle())

    def write_extra(self, name: str, data: np.ndarray, units: str, long_name: str) -> None:
        """A dataset outside the time base (e.g. the shutdown ramp)."""
        ds = self.g.create_dataset(name, data=np.asarray(data, dtype=float), **_OPTS)
        ds.attrs["units"], ds.attrs["long_name"] = units, long_name

    def close(self, attrs: dict | None = None) -> None:
        """Write final attributes, sync and close (the status stays ``running``; see :func:`mark_status`)."""
        for k, v in (attrs or {}).items():
            self.g.attrs[k] = "none" if v is None else v
        self.sync()
        self.f.close()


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
    """Set the status of a cleanly closed trace file (root and every run), then fsync it."""
    with h5py.File(path, "r+") as f:
        f.attrs["status"] = status
        for g in f["runs"].values():
            g.attrs["status"] = status
        f.flush()
        os.fsync(f.id.get_vfd_handle())


def read_status(path: Path) -> str:
    """The status attribute of a trace file."""
    with h5py.File(path, "r") as f:
        return str(f.attrs.get("status", "unknown"))


def recover(path: Path) -> dict:
    """Make a trace file left by a killed session consistent.

    Trims every time-based dataset of each run to its ``samples_flushed``
    and sets a ``running`` status to ``interrupted: recovered``.

    Returns
    -------
    dict
        Run name → samples kept.

    Raises
    ------
    DataError
        The file cannot be opened.
    """
    kept = {}
    try:
        with h5py.File(path, "r+") as f:
            for name, g in f["runs"].items():
                n = int(g.attrs.get("samples_flushed", 0))
                for ds in g.values():
                    if isinstance(ds, h5py.Dataset) and ds.maxshape == (None,) and ds.shape[0] > n:
                        ds.resize((n,))
                kept[name] = n
                if str(g.attrs.get("status", "")) == "running":
                    g.attrs["status"] = "interrupted: recovered"
            if str(f.attrs.get("status", "")) == "running":
                f.attrs["status"] = "interrupted: recovered"
    except OSError as exc:
        raise DataError(f"{path}: cannot open the trace file for recovery ({exc})") from None
    return kept
