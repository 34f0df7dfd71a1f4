"""How piezoctl writes HDF5: one set of dataset options, files built in memory, content checksums.

* :data:`DATASET_OPTIONS`: gzip (level 4) with the shuffle filter, and HDF5's
  ``fletcher32`` checksum on every chunk, so that a flipped bit in a dataset is
  an error on read, not a silently different number.
* :data:`LIBVER`: the HDF5 1.8 file format, whose superblock and object headers
  (where attributes live) carry checksums too; read by HDF5 >= 1.8 (MATLAB's
  ``h5read`` since R2011, h5netcdf, xarray).
* :func:`h5_writer`: the file is built in memory and its bytes written by
  :func:`~piezoctl.io.atomic.atomic_write`.  The HDF5 library never sees the
  disk, so a full or read-only disk is an ordinary ``OSError`` (one line), never
  a crash inside the library, and the destination is either old or complete.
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
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py

from piezoctl.errors import DataError
from piezoctl.io.atomic import DeferredSigint, atomic_write

#: Options of every dataset piezoctl writes.
DATASET_OPTIONS: dict = {"compression": "gzip", "compression_opts": 4, "shuffle": True, "fletcher32": True}
#: File format bounds: HDF5 1.8 (checksummed metadata).
LIBVER = ("v108", "v108")
#: Size of the user block that holds the checksum, bytes.
USERBLOCK = 512
#: How the user block starts.
MAGIC = b"piezoctl sha256 "


@contextmanager
def h5_writer(path: Path, *, shown: Path | None = None) -> Iterator[h5py.File]:
    """Yield a new in-memory HDF5 file; when the block succeeds, write it atomically to ``path``.

    Parameters
    ----------
    path : Path
        Destination (replaced atomically; its folder must exist).
    shown : Path, optional
        The path named in an error message.

    Ctrl-C while the file is built is held back until the build is done, then
    raised before anything is written.

    Raises
    ------
    StorageError
        The bytes could not be written (``path`` is unchanged).
    KeyboardInterrupt
        Ctrl-C arrived while the file was built (``path`` is unchanged).
    """
    buf = io.BytesIO()
    with DeferredSigint() as sigint, h5py.File(buf, "w", libver=LIBVER, userblock_size=USERBLOCK) as f:
        yield f
    sigint.check()  # Ctrl-C while building: stop before anything reaches the disk
    view = buf.getbuffer()
    header = MAGIC + hashlib.sha256(view[USERBLOCK:]).hexdigest().encode() + b"\n"
    view[:len(header)] = header
    atomic_write(Path(path), view, shown=shown)
    del view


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

