"""How piezoctl writes HDF5: one set of dataset options, files built in memory, content checksums.

* :data:`DATASET_OPTIONS`: gzip (level 4) with the shuffle filter, and HDF5's
  ``fletcher32`` checksum on every chunk, so that a flipped bit in a dataset is
  an error on read, not a silently different number.
  :func:`dataset_options` keeps gzip only where it pays: a noisy float64
  trace (a controller output, an observer estimate) shrinks by 15-20 % for 6x
  the write time, so it is stored raw (still checksummed), while a time axis
  or a quantised ADC/DAC reading (2-3x smaller) stays compressed.
* :data:`LIBVER`: the HDF5 1.8 file format, whose superblock and object headers
  (where attributes live) carry checksums too; read by HDF5 >= 1.8 (MATLAB's
  ``h5read`` since R2011, h5netcdf, xarray).
* :func:`h5_writer`: the file is built in memory and its bytes written by
  :func:`~piezoctl.io.atomic.atomic_write`.  The HDF5 library never sees the
  disk, so a full or read-only disk is an ordinary ``OSError`` (one line), never
  a crash inside the library, and the destination is either old or complete.
  Files expected above 1 GiB are built on disk under the temporary name after
  a free-space check, so memory stays flat.
* Every file starts with a 512-byte HDF5 user block (which HDF5 readers skip)
  holding ``piezoctl sha256 <hex>``: the SHA-256 of the rest of the file.
  :func:`open_verified` checks it *before* the HDF5 library parses a byte, so
  a damaged file is one line naming it, never a crash or a hang inside the
  library (a flipped metadata byte can make HDF5 loop forever), and never a
  silently different number.
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np

from piezoctl.errors import DataError, StorageError
from piezoctl.io.atomic import DeferredSigint, atomic_write, fsync_dir, storage_error, tmp_name

#: Options of every dataset piezoctl writes.
DATASET_OPTIONS: dict = {"compression": "gzip", "compression_opts": 4, "shuffle": True, "fletcher32": True}
#: Options of a dataset stored uncompressed (still checksummed).
RAW_OPTIONS: dict = {"fletcher32": True}
#: gzip is kept where a probe compresses to at most this fraction of its size.
COMPRESS_BELOW = 0.7
#: Samples :func:`dataset_options` probes, in four blocks spread over the dataset.
PROBE_SAMPLES = 4096


def dataset_options(data: np.ndarray) -> dict:
    """Dataset options for ``data``: :data:`DATASET_OPTIONS` where gzip pays, else :data:`RAW_OPTIONS`.

    A probe of :data:`PROBE_SAMPLES` values in four blocks spread over the
    array (a run's first second is not its typical second), byte-shuffled as
    HDF5's shuffle filter does, is compressed with zlib; at most
    :data:`COMPRESS_BELOW` of its size keeps gzip (small arrays always do).
    Either way every chunk carries a fletcher32 checksum, and any HDF5 reader
    reads both without a plugin.
    """
    arr = np.ascontiguousarray(data)
    if arr.size <= PROBE_SAMPLES or arr.dtype.itemsize == 1:
        return DATASET_OPTIONS
    flat, block = arr.reshape(-1), PROBE_SAMPLES // 4
    starts = np.linspace(0, flat.size - block, 4).astype(int)
    probe = np.concatenate([flat[i:i + block] for i in starts])
    shuffled = probe.view(np.uint8).reshape(-1, arr.dtype.itemsize).T.tobytes()
    ratio = len(zlib.compress(shuffled, 1)) / len(shuffled)
    return DATASET_OPTIONS if ratio <= COMPRESS_BELOW else RAW_OPTIONS


#: File format bounds: HDF5 1.8 (checksummed metadata).
LIBVER = ("v108", "v108")
#: Size of the user block that holds the checksum, bytes.
USERBLOCK = 512
#: How the user block starts.
MAGIC = b"piezoctl sha256 "


#: A file expected larger than this is built on disk, not in memory, bytes.
IN_MEMORY_MAX_BYTES = 1 << 30
#: Free space kept beyond a large file's expected size, bytes.
_HEADROOM_BYTES = 64 << 20


@contextmanager
def h5_writer(path: Path, *, shown: Path | None = None, size_hint: int | None = None) -> Iterator[h5py.File]:
    """Yield a new in-memory HDF5 file; when the block succeeds, write it atomically to ``path``.

    Parameters
    ----------
    path : Path
        Destination (replaced atomically; its folder must exist).
    shown : Path, optional
        The path named in an error message.
    size_hint : int, optional
        An upper bound of the file's size, bytes.  Above
        :data:`IN_MEMORY_MAX_BYTES` the file is built under its temporary name
        on disk instead (memory stays flat), after checking that the disk has
        room for it: a full disk is refused in one line before HDF5 writes.

    Ctrl-C while the file is built is held back until the build is done, then
    raised before anything is written.

    Raises
    ------
    StorageError
        The bytes could not be written (``path`` is unchanged).
    KeyboardInterrupt
        Ctrl-C arrived while the file was built (``path`` is unchanged).
    """
    path = Path(path)
    if size_hint is not None and size_hint > IN_MEMORY_MAX_BYTES:
        with _on_disk(path, shown or path, size_hint) as f:
            yield f
        return
    buf = io.BytesIO()
    with DeferredSigint() as sigint, h5py.File(buf, "w", libver=LIBVER, userblock_size=USERBLOCK) as f:
        yield f
    sigint.check()  # Ctrl-C while building: stop before anything reaches the disk
    view = buf.getbuffer()
    header = MAGIC + hashlib.sha256(view[USERBLOCK:]).hexdigest().encode() + b"\n"
    view[:len(header)] = header
    atomic_write(path, view, shown=shown)
    del view


@contextmanager
def _on_disk(path: Path, shown: Path, size_hint: int) -> Iterator[h5py.File]:
    """:func:`h5_writer` for a large file: built under its temporary name, checksummed, renamed."""
    need = int(size_hint) + _HEADROOM_BYTES
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError as exc:
        raise storage_error(exc, shown) from None
    if free < need:
        raise StorageError(f"cannot write {shown}: it needs up to {need / 1e6:.0f} MB and its disk has "
                           f"{free / 1e6:.0f} MB free; earlier data is left as it was")
    tmp = tmp_name(path)
    try:
        with DeferredSigint() as sigint:
            with h5py.File(tmp, "w", libver=LIBVER, userblock_size=USERBLOCK) as f:
                yield f
            sigint.check()
        with open(tmp, "r+b") as fh:
            h = hashlib.sha256()
            fh.seek(USERBLOCK)
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
            fh.seek(0)
            fh.write(MAGIC + h.hexdigest().encode() + b"\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise storage_error(exc, shown) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def verified_bytes(path: Path, what: str = "file") -> bytes:
    """The bytes of an HDF5 file piezoctl wrote, its checksum verified.

    A file without the user block (written by another program, or by piezoctl
    before the checksum) is returned as it is.

    Raises
    ------
    DataError
        The file cannot be read, or its checksum fails (``what`` names it).
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    if raw.startswith(MAGIC):
        stored = raw[len(MAGIC):len(MAGIC) + 64]
        if hashlib.sha256(memoryview(raw)[USERBLOCK:]).hexdigest().encode() != stored:
            raise DataError(f"{path}: damaged {what} (checksum mismatch: the file changed after "
                            "piezoctl wrote it)")
    return raw


def open_verified(path: Path, what: str = "file") -> h5py.File:
    """Open an HDF5 file for reading (from memory) after :func:`verified_bytes`."""
    return h5py.File(io.BytesIO(verified_bytes(path, what)), "r")

