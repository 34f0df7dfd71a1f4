"""Float64 slots in memory shared across ``fork``: a file-backed or an anonymous mapping.

The session's control block (heartbeat, last output, stop flag) and the mock
card's output log are both read by another process while one writes them.
"""

from __future__ import annotations

import mmap
import os

import numpy as np


def shared_floats(n: int, path: str | None = None) -> tuple[mmap.mmap, np.ndarray]:
    """``n`` float64 slots in shared memory, and the mapping that holds them.

    Parameters
    ----------
    n : int
        Number of float64 slots.
    path : str, optional
        File to map (created, or grown to ``8 n`` bytes); default: anonymous
        shared memory, visible to the processes forked after this call.

    Returns
    -------
    mm : mmap.mmap
        The mapping (keep it alive as long as the array is used).
    slots : ndarray, shape (n,)
        The slots, a view of ``mm``.
    """
    size = 8 * n
    if path:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if os.fstat(fd).st_size < size:
                os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size, mmap.MAP_SHARED)
        finally:
            os.close(fd)
    else:
        mm = mmap.mmap(-1, size, mmap.MAP_SHARED)
    return mm, np.frombuffer(mm, dtype=np.float64)
