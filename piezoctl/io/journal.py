"""The trace journal: an append-only, checksummed record of a session's samples.

A session's writer never rewrites what it wrote: it appends blocks of samples
to ``traces.journal`` and fsyncs the file at least every 0.1 s.  Whatever
instant the writer dies at (``kill -9``, a power cut after the last fsync),
the journal holds a prefix of whole, checksummed blocks followed at most by
one torn block, which :func:`read_blocks` stops before.  ``traces.h5`` is made
from the journal (:func:`write_h5`), under a temporary name renamed into
place, at the session's close and by recovery.

Layout (little-endian):

* **header**: ``PZJOURN1`` (8 bytes), length L of the metadata (uint32),
  CRC-32 of the metadata (uint32), then L bytes of UTF-8 JSON: ``group``,
  ``columns`` (``[name, units]``, ``t`` first), ``attrs``, ``config_yaml``, ``kind``;
* **blocks**, each: magic ``0x4B4C4250`` (uint32), rows n (uint32), index of
  its first sample (uint64), CRC-32 of the payload (uint32), CRC-32 of the
  preceding 20 bytes (uint32), then the payload: n rows of one float64 per
  column, row-major, exactly as the loop recorded them.
"""

from __future__ import annotations

import fcntl
import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezoctl.errors import DataError

MAGIC = b"PZJOURN1"
_HEAD = struct.Struct("<8sII")
_BLOCK = struct.Struct("<IIQII")
BLOCK_MAGIC = 0x4B4C4250
#: Most rows in one block (a block is written with one ``write``).
MAX_BLOCK_ROWS = 4096
#: Chunk of the ``traces.h5`` datasets while streaming, samples (options: io.hdf5.DATASET_OPTIONS).
H5_CHUNK = 4096


def journal_path(trace_path: Path) -> Path:
    """The journal of a trace file: ``traces.h5`` → ``traces.journal``."""
    return Path(trace_path).with_suffix(".journal")


@dataclass
class JournalMeta:
    """What the journal's header holds.

    Attributes
    ----------
    group : str
        Run name (``/runs/<group>``).
    columns : list of (str, str)
        Dataset names and units, ``t`` first.
    attrs : dict
        Run-group attributes at the start.
    config_yaml : str
    kind : str
    """

    group: str
    columns: list
    attrs: dict
    config_yaml: str
    kind: str = "track"

    def encode(self) -> bytes:
        body = json.dumps({"group": self.group, "columns": [list(c) for c in self.columns], "attrs": self.attrs,
                           "config_yaml": self.config_yaml, "kind": self.kind}, default=_jsonable).encode()
        return _HEAD.pack(MAGIC, len(body), zlib.crc32(body)) + body


def _jsonable(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


def _write_all(fd: int, data: bytes | memoryview) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def fsync_dir(path: Path) -> None:
    """fsync a folder, so that a create or rename in it is on disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class JournalWriter:
    """Append-only writer of a journal (created here; must not exist).

    Parameters
    ----------
    path : Path
    meta : JournalMeta
    """

    def __init__(self, path: Path, meta: JournalMeta):
        self.path, self.meta = Path(path), meta
        self.n_cols = len(meta.columns)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held while a process of the session lives
        self.n = 0
        _write_all(self.fd, meta.encode())
        self.sync()
        fsync_dir(self.path.parent)

    def append(self, rows: np.ndarray) -> None:
        """Append samples ``rows`` (m, n_cols) in blocks of at most :data:`MAX_BLOCK_ROWS`."""
        rows = np.ascontiguousarray(rows, dtype="<f8")
        if rows.ndim != 2 or rows.shape[1] != self.n_cols:
            raise ValueError(f"journal rows of shape {rows.shape}; expected (m, {self.n_cols})")
        for a in range(0, rows.shape[0], MAX_BLOCK_ROWS):
            part = rows[a:a + MAX_BLOCK_ROWS]
            payload = part.tobytes()
            head = struct.pack("<IIQI", BLOCK_MAGIC, part.shape[0], self.n, zlib.crc32(payload))
            _write_all(self.fd, head + struct.pack("<I", zlib.crc32(head)) + payload)
            self.n += part.shape[0]

    def sync(self) -> None:
        """fsync the journal: every sample appended so far is on disk."""
        os.fsync(self.fd)

    def close(self) -> None:
        """fsync and close."""
        if self.fd >= 0:
            self.sync()
            os.close(self.fd)
            self.fd = -1


def lock_for_recovery(path: Path) -> int:
    """Take the journal's lock (a file descriptor to close when done).

    Raises
    ------
    DataError
        A process of the session (the supervisor, or its loop process ramping
        out) still holds the journal.
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as exc:
        raise DataError(f"{path}: cannot open the journal ({exc.strerror or exc})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise DataError(f"{path}: the session is still writing it; recover once its processes have ended") from None
    return fd


def read_meta(path: Path) -> tuple[JournalMeta, int]:
    """The journal's header and the offset of its first block.

    Raises
    ------
    DataError
        No journal, or a header that is not one (wrong magic, torn, bad checksum).
    """
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD.size)
            if len(head) < _HEAD.size:
                raise DataError(f"{path}: journal header is torn ({len(head)} bytes); nothing to recover")
            magic, n, crc = _HEAD.unpack(head)
            body = f.read(n)
    except OSError as exc:
        raise DataError(f"{path}: cannot read the journal ({exc.strerror or exc})") from None
    if magic != MAGIC or len(body) != n or zlib.crc32(body) != crc:
        raise DataError(f"{path}: not a piezoctl trace journal, or its header is damaged")
    d = json.loads(body)
    meta = JournalMeta(d["group"], [tuple(c) for c in d["columns"]], d["attrs"], d["config_yaml"], d["kind"])
    return meta, _HEAD.size + n


def read_blocks(path: Path) -> Iterator[np.ndarray]:
    """The journal's whole, valid blocks in order, each (n, n_cols) float64; stops at the first torn one."""
    meta, offset = read_meta(path)
    n_cols, expect = len(meta.columns), 0
    with open(path, "rb") as f:
        f.seek(offset)
        while True:
            head = f.read(_BLOCK.size)
            if len(head) < _BLOCK.size:
                return
            magic, n, first, crc, head_crc = _BLOCK.unpack(head)
            if magic != BLOCK_MAGIC or zlib.crc32(head[:-4]) != head_crc or first != expect \
                    or not 0 < n <= MAX_BLOCK_ROWS:
                return
            payload = f.read(n * n_cols * 8)
            if len(payload) != n * n_cols * 8 or zlib.crc32(payload) != crc:
                return
            expect += n
            yield np.frombuffer(payload, dtype="<f8").reshape(n, n_cols)


def read_columns(path: Path, names=None) -> dict[str, np.ndarray]:
    """The journal's valid samples as columns (all, or ``names``), each shape (K,)."""
    meta, _ = read_meta(path)
    idx = {name: i for i, (name, _u) in enumerate(meta.columns)}
    want = list(idx) if names is None else list(names)
    parts: dict[str, list] = {k: [] for k in want}
    for b in read_blocks(path):
        for k in want:
            parts[k].append(b[:, idx[k]])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


class H5Builder:
    """The documented ``traces.h5`` under construction as ``out`` + ``.tmp``, renamed into place by :meth:`finish`.

    Never trusted before :meth:`finish`: a kill leaves the old ``out`` (and the
    journal, from which :func:`write_h5` rebuilds it).

    Parameters
    ----------
    out : Path
    meta : JournalMeta
    """

    def __init__(self, out: Path, meta: JournalMeta):
        import h5py

        from piezoctl.io.hdf5 import DATASET_OPTIONS
        from piezoctl.io.traces import LONG_NAMES, stamp_provenance

        self.out, self.tmp = Path(out), Path(str(out) + ".tmp")
        self.tmp.unlink(missing_ok=True)
        self.f = h5py.File(self.tmp, "w")
        stamp_provenance(self.f, config_yaml=meta.config_yaml, kind=meta.kind, status="running")
        self.g = self.f.create_group("runs").create_group(meta.group)
        for k, v in meta.attrs.items():
            self.g.attrs[k] = "none" if v is None else v
        self.ds = []
        for name, units in meta.columns:
            d = self.g.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(H5_CHUNK,), dtype="f8",
                                   **DATASET_OPTIONS)
            d.attrs["units"], d.attrs["long_name"] = units, LONG_NAMES.get(name, name)
            self.ds.append(d)
        self.ds[0].make_scale("t")
        for d in self.ds[1:]:
            d.dims[0].attach_scale(self.ds[0])
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        """Append samples ``rows`` (m, n_cols), columns in the journal's order."""
        m = rows.shape[0]
        for i, d in enumerate(self.ds):
            d.resize((self.n + m,))
            d[self.n:] = rows[:, i]
        self.n += m

    def sync(self) -> None:
        """Flush HDF5's buffers and fsync the temporary file."""
        self.f.flush()
        os.fsync(self.f.id.get_vfd_handle())

    def finish(self, status: str, attrs: dict | None = None, extras=()) -> int:
        """Write ``attrs``, ``extras`` and ``status``, fsync, rename over ``out``; the samples written."""
        from piezoctl.io.hdf5 import DATASET_OPTIONS

        for k, v in (attrs or {}).items():
            self.g.attrs[k] = "none" if v is None else v
        for name, data, units, long_name in extras:
            e = self.g.create_dataset(name, data=np.asarray(data, dtype=float), **DATASET_OPTIONS)
            e.attrs["units"], e.attrs["long_name"] = units, long_name
        self.g.attrs["samples_flushed"] = self.n
        self.g.attrs["status"] = status
        self.f.attrs["status"] = status
        self.f.flush()
        os.fsync(self.f.id.get_vfd_handle())
        self.f.close()
        os.replace(self.tmp, self.out)
        fsync_dir(self.out.parent)
        return self.n

    def abandon(self) -> None:
        """Close and remove the temporary file."""
        try:
            self.f.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def write_h5(journal: Path, out: Path, *, status: str, attrs: dict | None = None, extras=(),
             col_attrs: dict | None = None) -> int:
    """Make the documented ``traces.h5`` at ``out`` from the journal, atomically.

    The file is written as ``out`` + ``.tmp``, fsynced and renamed over
    ``out``; a reader sees the old file or the new one, never a part.

    Parameters
    ----------
    journal, out : Path
    status : str
        Root and run-group ``status``.
    attrs : dict, optional
        Run-group attributes added to the journal's.
    extras : iterable of (name, data, units, long_name)
        Datasets outside the time base.
    col_attrs : dict, optional
        Column name → dataset attributes to set.

    Returns
    -------
    int
        Samples written (the journal's valid prefix).
    """
    meta, _ = read_meta(journal)
    b = H5Builder(out, meta)
    try:
        names = [c for c, _u in meta.columns]
        for name, kv in (col_attrs or {}).items():
            for k, v in kv.items():
                b.ds[names.index(name)].attrs[k] = v
        for rows in read_blocks(journal):
            b.append(rows)
        return b.finish(status, attrs, extras)
    except BaseException:
        b.abandon()
        raise
