"""Outputs that are only ever absent, old or complete under their final name.

Every file piezoctl writes goes through this module:

* :func:`atomic_write` writes bytes (or text) to a hidden temporary name beside
  the destination (``.<name>.tmp-<pid>``), fsyncs it and renames it over the
  destination (``os.replace`` is atomic on one file system), then fsyncs the
  folder.  With ``durable=False`` it skips both fsyncs: the file is still only
  ever absent or whole under its name for every reader and after ``kill -9``,
  and a writer of many small files (a compare's parts) makes them durable in
  groups with :func:`sync_filesystem`.
* :func:`staged_dir` yields a hidden staging folder (``.<name>.partial-<pid>``,
  marked as ours by a small ``.piezoctl-stage`` file) that is renamed into place
  when the block succeeds; on any error, Ctrl-C included, it is removed and
  nothing that existed before is touched.  ``rename(2)`` replaces only a missing
  or empty folder, so of two runs racing for one ``--out`` the loser gets one
  line, not a half-merged folder.
* :func:`sweep_stale` removes what a killed piezoctl left: staging folders and
  temporary files whose writer is no longer alive (or, written on another
  host, older than :data:`STALE_AFTER_S`).  It removes only names of our
  pattern, and of staging folders only those carrying our marker, or, from
  versions before the marker, holding only the files of a run folder.

An ``OSError`` while writing (a full or read-only disk, a path under a file)
becomes a :class:`~piezoctl.errors.StorageError`, one line naming the path and
the cause, which the command line prints without a traceback.
"""

from __future__ import annotations

import errno
import functools
import json
import os
import re
import shutil
import signal
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from piezoctl.errors import ConfigError, StorageError

TMP_TAG = ".tmp-"
STAGE_TAG = ".partial-"
MARKER = ".piezoctl-stage"
#: Largest piece handed to one write(2).  A large write makes the kernel (6.18, ext4) put the data in
#: large page-cache folios, and allocating those stalled on this project's VM: 30 MB written in 1 MiB
#: pieces took 0.5-0.7 s in most tries (256 KiB: up to 0.38 s), in 64 KiB pieces 0.010-0.019 s in 5 of 5.
WRITE_CHUNK_BYTES = 64 << 10
#: A staging folder or temporary file from another host is swept when older than this, s.
STALE_AFTER_S = 24 * 3600.0
#: What a run folder of an earlier version could hold (a staging folder without marker is swept
#: only if it holds nothing else).
_RUN_FILES = re.compile(r"(config\.yaml|traces\.h5|hysteresis\.h5|frf\.h5|model\.yaml|tune\.json|"
                        r"gains-\w+\.yaml|\..*\.tmp-\d+)")
_TMP_RE = re.compile(r"^\..+\.tmp-(\d+)$")
_STAGE_RE = re.compile(r"^\..+\.partial-(\d+)$")


def storage_error(exc: OSError, path: Path | str, doing: str = "write") -> StorageError:
    """One line for an ``OSError``: what could not be done to which path, and why.

    ``doing`` is the verb (``write``, ``create folder``, ...).  The result keeps
    ``errno`` so callers may still test for ``ENOSPC``.
    """
    if isinstance(exc, StorageError):
        return exc
    cause = exc.strerror or str(exc) or type(exc).__name__
    code = errno.errorcode.get(exc.errno or -1)
    out = StorageError(f"cannot {doing} {path}: {cause}" + (f" ({code})" if code else "")
                       + "; earlier data is left as it was")
    out.errno = exc.errno
    return out


def fsync_dir(path: Path) -> None:
    """Make a rename in folder ``path`` durable (ignored where folders cannot be fsynced)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def sync_filesystem(path: Path) -> None:
    """Make everything written so far to the file system holding ``path`` durable.

    One ``syncfs(2)`` (Linux) instead of an fsync per file and per rename: a
    compare's thousand part files cost one call a second, not two thousand
    fsyncs.  Where libc has no ``syncfs``, ``sync(2)`` does the same for every
    file system.

    Raises
    ------
    StorageError
        The kernel reports a write-back error (a failing or full disk).
    """
    fn = _syncfs()
    if fn is None:
        os.sync()
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        if fn(fd) != 0:
            import ctypes

            code = ctypes.get_errno()
            raise storage_error(OSError(code, os.strerror(code)), path, "sync")
    finally:
        os.close(fd)


@functools.cache
def _syncfs():
    """libc's ``syncfs`` (loaded once), or None where there is none."""
    try:
        import ctypes

        fn = ctypes.CDLL(None, use_errno=True).syncfs
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int]
    return fn


def tmp_name(path: Path) -> Path:
    """The hidden temporary name :func:`atomic_write` uses for ``path``."""
    return path.parent / f".{path.name}{TMP_TAG}{os.getpid()}"


def atomic_write(path: Path, data: bytes | bytearray | memoryview | str, *, shown: Path | None = None,
                 durable: bool = True) -> None:
    """Write ``data`` to ``path`` so that ``path`` is always either old or complete.

    Parameters
    ----------
    path : Path
        Destination (its folder must exist).
    data : bytes-like or str
        Text is written as UTF-8.
    shown : Path, optional
        The path named in an error message (default ``path``).
    durable : bool
        fsync the file and its folder before returning (default).  False: the
        caller makes it durable later (:func:`sync_filesystem`); until then a
        power cut may lose it or leave it empty, never a crash of this process.

    Raises
    ------
    StorageError
        The file could not be written; ``path`` is unchanged and no temporary file is left.
    """
    path = Path(path)
    tmp = tmp_name(path)
    raw = data.encode() if isinstance(data, str) else data
    try:
        with open(tmp, "wb") as fh:
            view = memoryview(raw).cast("B")
            for start in range(0, len(view), WRITE_CHUNK_BYTES):
                fh.write(view[start:start + WRITE_CHUNK_BYTES])
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        _unlink_quietly(tmp)
        raise storage_error(exc, shown or path) from None
    except BaseException:
        _unlink_quietly(tmp)
        raise
    if durable:
        fsync_dir(path.parent)


def _unlink_quietly(path: Path) -> None:
    with suppress(OSError):
        path.unlink(missing_ok=True)


def make_dirs(path: Path, what: str = "--out") -> None:
    """``mkdir -p``; a file in the way, a read-only disk or /proc give one line naming ``what``."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise StorageError(f"{what} = {path}: cannot create the folder: a file of that name is in the way; "
                           "allowed: a new or empty folder") from None
    except OSError as exc:
        raise storage_error(exc, path, "create folder") from None


def check_new_dir(final: Path, what: str = "--out") -> None:
    """Refuse ``final`` unless it is missing or an empty folder (and its parents are folders).

    Raises
    ------
    ConfigError
        ``final`` is a file, a non-empty folder, or lies under a file.
    """
    final = Path(final)
    for parent in final.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{what} = {final}: {parent} is a file, not a folder; "
                                  "allowed: a new or empty folder")
            break
    if final.exists() and (not final.is_dir() or any(final.iterdir())):
        raise ConfigError(f"{what} = {final} already exists and is not empty; allowed: a new or empty folder")


class DeferredSigint:
    """While active (main thread only), Ctrl-C is recorded instead of raised mid-write.

    :meth:`check` raises it (``KeyboardInterrupt``) where stopping is safe.  A
    Python exception raised inside h5py's file-object driver can crash the
    interpreter, so an HDF5 file is never built with Ctrl-C armed.
    """

    def __init__(self) -> None:
        self.hit = False
        self._installed = False
        self._old: object = None

    def __enter__(self) -> DeferredSigint:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._note)
            self._installed = True
        return self

    def _note(self, signum, frame) -> None:
        self.hit = True

    def check(self) -> None:
        """Raise the deferred Ctrl-C now, at a point where stopping leaves nothing half-written."""
        if self.hit:
            raise KeyboardInterrupt

    def __exit__(self, *exc) -> None:
        if self._installed:  # None: a handler set outside Python; SIG_DFL is the closest
            old = signal.SIG_DFL if self._old is None else self._old
            signal.signal(signal.SIGINT, old)  # type: ignore[arg-type]
            self._installed = False


@contextmanager
def staged_dir(final: Path, what: str = "--out") -> Iterator[Path]:
    """Yield a staging folder that becomes ``final`` when the block succeeds.

    Ctrl-C while the block runs is held back until the block's current file is
    complete, then aborts the whole folder (``KeyboardInterrupt`` is raised and
    nothing is left under ``final``).

    Raises
    ------
    ConfigError
        ``final`` is not new or empty, or another run created it meanwhile.
    StorageError
        A file could not be written (disk full, read-only, ...); nothing is left.
    KeyboardInterrupt
        Ctrl-C arrived while the folder was written; nothing is left.
    """
    final = Path(final)
    check_new_dir(final, what)
    make_dirs(final.parent, what)
    sweep_stale(final.parent)
    stage = final.parent / f".{final.name}{STAGE_TAG}{os.getpid()}"
    with DeferredSigint() as sigint:
        try:
            if stage.exists():
                shutil.rmtree(stage)
            stage.mkdir()
            (stage / MARKER).write_text(json.dumps(_identity()))
            yield stage
            sigint.check()
            for f in stage.rglob("*"):
                if f.is_file():
                    with open(f, "rb") as fh:
                        os.fsync(fh.fileno())
            (stage / MARKER).unlink()
            sigint.check()
            _rename_into_place(stage, final, what)
        except OSError as exc:
            shutil.rmtree(stage, ignore_errors=True)
            if not isinstance(exc, StorageError):
                name = Path(exc.filename).name if getattr(exc, "filename", None) else ""
                exc = storage_error(exc, stage / name if name and name != stage.name else stage)
            # name the destination the user asked for, not the (removed) staging folder
            out = StorageError(str(exc).replace(str(stage), str(final)))
            out.errno = exc.errno
            raise out from None
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
    fsync_dir(final.parent)
    sigint.check()  # a Ctrl-C in the last instants: the folder is complete, the command still stops


def _rename_into_place(stage: Path, final: Path, what: str) -> None:
    try:
        os.rename(stage, final)  # replaces a missing or empty folder only, atomically
    except OSError as exc:
        if exc.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
            raise ConfigError(f"{what} = {final}: another run wrote it while this one ran; this run's "
                              "output was not kept; allowed: a new or empty folder") from None
        raise


def _identity() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "start": _start_ticks(os.getpid()),
            "created": time.time()}


def _start_ticks(pid: int) -> str | None:
    """The kernel's start time of process ``pid`` (tells a reused pid apart), where /proc has it."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def _alive(pid: int, start: str | None = None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return True
    return start is None or _start_ticks(pid) in (None, start)


def _stale_stage(path: Path, pid: int) -> bool:
    marker = path / MARKER
    try:
        ident = json.loads(marker.read_text())
        if not isinstance(ident, dict):
            return False
    except FileNotFoundError:
        # a staging folder of an earlier version: ours only if it holds nothing but run files
        try:
            if not all(f.is_file() and _RUN_FILES.fullmatch(f.name) for f in path.iterdir()):
                return False
        except OSError:
            return False
        return not _alive(pid)
    except (OSError, ValueError):
        return False
    if ident.get("pid") != pid:
        return False
    if ident.get("host") != socket.gethostname():
        created = ident.get("created")
        return isinstance(created, (int, float)) and time.time() - created > STALE_AFTER_S
    return not _alive(pid, ident.get("start"))


def sweep_stale(folder: Path) -> list[Path]:
    """Remove the staging folders and temporary files a killed piezoctl left in ``folder``.

    Returns
    -------
    list of Path
        What was removed (errors while removing are ignored: it is only tidying).
    """
    removed: list[Path] = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _STAGE_RE.match(p.name)
        if m and p.is_dir() and not p.is_symlink():
            if _stale_stage(p, int(m.group(1))):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
            continue
        m = _TMP_RE.match(p.name)
        if m and p.is_file() and not p.is_symlink():
            pid = int(m.group(1))
            try:
                old = time.time() - p.stat().st_mtime > STALE_AFTER_S
            except OSError:
                continue
            if pid != os.getpid() and (not _alive(pid) or old):
                _unlink_quietly(p)
                removed.append(p)
    return removed
