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
* :func:`content_digest`: a SHA-256 of every dataset and attribute of a file,
  for small files whose every byte matters (``hysteresis.h5``): stored as the
  root attribute ``content_sha256`` and checked on read.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np

from piezoctl.io.atomic import atomic_write

#: Options of every dataset piezoctl writes.
DATASET_OPTIONS: dict = {"compression": "gzip", "compression_opts": 4, "shuffle": True, "fletcher32": True}
#: File format bounds: HDF5 1.8 (checksummed metadata).
LIBVER = ("v108", "v108")
#: Root attribute holding :func:`content_digest`.
DIGEST_ATTR = "content_sha256"
#: Attributes left out of the digest: object references, which a copy between files rewrites.
_NOT_DIGESTED = {DIGEST_ATTR, "DIMENSION_LIST", "REFERENCE_LIST"}


@contextmanager
def h5_writer(path: Path, *, shown: Path | None = None) -> Iterator[h5py.File]:
    """Yield a new in-memory HDF5 file; when the block succeeds, write it atomically to ``path``.

    Parameters
    ----------
    path : Path
        Destination (replaced atomically; its folder must exist).
    shown : Path, optional
        The path named in an error message.

    Raises
    ------
    StorageError
        The bytes could not be written (``path`` is unchanged).
    """
    buf = io.BytesIO()
    with h5py.File(buf, "w", libver=LIBVER) as f:
        yield f
    atomic_write(Path(path), buf.getbuffer(), shown=shown)


def _canonical(value) -> bytes:
    if isinstance(value, bytes):
        return b"b" + value
    if isinstance(value, str):
        return b"s" + value.encode("utf-8", "surrogatepass")
    arr = np.asarray(value)
    if arr.dtype.kind in "OUS":
        return b"o" + repr(arr.tolist()).encode("utf-8", "surrogatepass")
    return arr.dtype.str.encode() + repr(arr.shape).encode() + np.ascontiguousarray(arr).tobytes()


def content_digest(f: h5py.File) -> str:
    """SHA-256 (hex) of every object's name, attributes and data in ``f``, in name order.

    Raises whatever h5py raises for a damaged file (``OSError``, ``ValueError``, ...).
    """
    h = hashlib.sha256()
    names: list[str] = []
    f.visit(names.append)
    for name in [""] + sorted(names):
        obj = f[name] if name else f
        h.update(b"\0name:" + name.encode())
        for key in sorted(obj.attrs):
            if key not in _NOT_DIGESTED:
                h.update(b"\0attr:" + key.encode() + b"=" + _canonical(obj.attrs[key]))
        if isinstance(obj, h5py.Dataset):
            h.update(b"\0data:" + _canonical(obj[()]))
    return h.hexdigest()
