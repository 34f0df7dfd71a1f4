"""A resumable compare folder: one part file per finished run, rebuilt into traces.h5.

Layout of a compare folder::

    DIR/compare.json          what the folder computes (its identity), written first
    DIR/config.yaml           the resolved config
    DIR/parts/<key>.json      one finished run: its summary (metrics, status, ...)
    DIR/parts/<key>.h5        its traces as /runs/<group>, when the run keeps them
    DIR/traces.h5, mae.*      rebuilt from the parts at the end of every compare

Every file is written atomically: to a hidden temporary name, then renamed
over its final name (:func:`atomic_write`); part files by a background
thread, so that waiting for the disk overlaps the runs.  A run is complete
when its ``.json`` exists; it is written after its ``.h5``.  So a compare
killed at any instant (``kill -9``) leaves only whole files and temporary
names, and the next compare into the folder skips the runs that finished.  A
folder is locked (``flock``) while a compare writes to it.

Part files are made durable in groups: one ``syncfs`` at most every
:data:`SYNC_EVERY_S` and once more before :meth:`PartStore.flush` returns,
instead of two fsyncs per part (a 1 000-run sweep spent ~1 s of its 4 s on
them).  A power cut therefore loses at most the last second's parts, or
leaves them empty or without their ``.h5``: the checksums below catch each
case and those runs are computed again.  The folder's other files
(``compare.json``, ``traces.h5``, the tables) are fsynced one by one.

What is written is checksummed: a summary carries the SHA-256 of its own
JSON (``summary_sha256``) and of its ``.h5`` (``h5_sha256``).  A part that is
truncated, empty, bit-flipped or not a JSON object counts as not finished:
it is set aside (:attr:`PartStore.damaged` says which) and the run computed
again, so a rebuilt ``traces.h5`` never holds a damaged group.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import queue
import threading
import time
from collections.abc import Iterable
from datetime import datetime, timezone
from pathlib import Path

import h5py

from piezoctl import __version__
from piezoctl.errors import ConfigError, DataError
from piezoctl.io.atomic import TMP_TAG, atomic_write, fsync_dir, make_dirs, storage_error, sync_filesystem
from piezoctl.io.hdf5 import h5_writer
from piezoctl.io.traces import stamp_provenance

IDENTITY_FILE = "compare.json"
_TMP_TAG = TMP_TAG
#: Summary field holding the SHA-256 of the summary itself (the JSON without this field).
SUMMARY_DIGEST = "summary_sha256"
#: Summary field holding the SHA-256 of the run's part .h5 file.
H5_DIGEST = "h5_sha256"
#: Part files written are made durable (one ``syncfs``) at least this often while a compare runs, s.
SYNC_EVERY_S = 1.0
#: Queued to the writer thread: make the parts written so far durable.
_SYNC = object()
#: Queued to the writer thread by close(): sync, then end the thread.
_STOP = object()
__all__ = ["IDENTITY_FILE", "PartStore", "atomic_write", "differences", "json_text"]


def json_text(data) -> str:
    """JSON as piezoctl writes it: sorted keys where mappings are, NaN/inf as null."""
    return json.dumps(_finite(data), indent=1, ensure_ascii=False) + "\n"


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


class PartStore:
    """The part files of one compare folder.

    Parameters
    ----------
    root : Path
        The compare folder.
    identity : dict
        What this compare computes; a folder made for another identity is refused.

    Raises
    ------
    ConfigError
        ``root`` is a non-empty folder of something else, holds a compare of a
        different config, or another compare is writing to it.
    """

    def __init__(self, root: Path, identity: dict) -> None:
        self.root = Path(root)
        self.parts = self.root / "parts"
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._unsynced = False
        #: Summaries this store wrote, as read back from their text: :meth:`done` need not read the files.
        self._written: dict[str, dict] = {}
        ident_path = self.root / IDENTITY_FILE
        #: Part files found damaged by :meth:`done` (and removed), with why.
        self.damaged: list[str] = []
        for parent in self.root.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise ConfigError(f"--out = {self.root}: {parent} is a file, not a folder; "
                                      "allowed: a new, empty or compare folder")
                break
        if self.root.exists() and not self.root.is_dir():
            raise ConfigError(f"--out = {self.root} is a file; allowed: a new, empty or compare folder")
        fresh = not self.root.exists() or not any(self.root.iterdir())
        if not fresh and not ident_path.exists():
            raise ConfigError(f"--out = {self.root} already exists and is not empty; allowed: a new or "
                              "empty folder, or the folder of an earlier compare to resume")
        make_dirs(self.root)
        try:
            self._lock = open(self.root / ".lock", "w")  # noqa: SIM115  (held until close())
        except OSError as exc:
            raise storage_error(exc, self.root / ".lock") from None
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.close()
            raise ConfigError(f"--out = {self.root}: another compare is writing to it; "
                              "allowed: one compare per folder at a time") from None
        wanted = json.loads(json_text(identity))
        if ident_path.exists():
            try:
                stored = json.loads(ident_path.read_text())
            except (OSError, ValueError) as exc:
                self.close()
                raise DataError(f"{ident_path}: unreadable ({exc}); remove the folder or choose another "
                                "--out") from None
            if stored != wanted:
                diff = ", ".join(differences(stored, wanted)[:4])
                self.close()
                raise ConfigError(f"--out = {self.root} holds a compare of a different config (differs in "
                                  f"{diff}); allowed: the same config and options to resume it, or a new "
                                  "or empty folder")
        try:
            make_dirs(self.parts)
            for tmp in list(self.root.glob(f".*{_TMP_TAG}*")) + list(self.parts.glob(f".*{_TMP_TAG}*")):
                tmp.unlink(missing_ok=True)  # left by a compare that was killed (we hold the lock)
            if not ident_path.exists():
                atomic_write(ident_path, json_text(wanted))
                fsync_dir(self.root)
        except OSError as exc:
            self.close()
            raise storage_error(exc, self.parts) from None

    def close(self) -> None:
        """Write the parts still queued and make them durable, end the writer, release the folder's lock."""
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None
        if not self._lock.closed:
            self._lock.close()

    def __enter__(self) -> PartStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def done(self, keys: Iterable[str]) -> dict[str, dict]:
        """The summaries of the finished runs among ``keys``.

        A damaged part (see the module doc) counts as not finished: its files
        are removed, so the run is computed again, and :attr:`damaged` names it.
        Parts this store wrote (after :meth:`flush`) are returned as written,
        without reading them back.
        """
        out = {}
        for key in keys:
            if key in self._written:
                out[key] = self._written[key]
                continue
            path = self.parts / f"{key}.json"
            if not path.exists():
                continue
            why, summary = self._check(key, path)
            if why:
                self.damaged.append(f"{path}: {why}")
                for p in (path, self.parts / f"{key}.h5"):
                    p.unlink(missing_ok=True)
                continue
            out[key] = summary
        return out

    def _check(self, key: str, path: Path) -> tuple[str, dict]:
        """``(why, summary)``: why the part ``key`` is damaged ('' when it is whole) and its summary as read."""
        try:
            summary = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            return f"unreadable ({type(exc).__name__})", {}
        if not isinstance(summary, dict):
            return f"not a JSON object (a {type(summary).__name__})", {}
        if summary.get("key") != key:
            return f"holds key {str(summary.get('key'))[:40]!r}, not {key!r}", summary
        if summary.get(SUMMARY_DIGEST) != _summary_digest(summary):
            return "summary checksum mismatch", summary
        if summary.get("traces"):
            h5 = self.parts / f"{key}.h5"
            try:
                digest = hashlib.sha256(h5.read_bytes()).hexdigest()
            except OSError as exc:
                return f"its traces {h5.name} are unreadable ({exc.strerror or exc})", summary
            if digest != summary.get(H5_DIGEST):
                return f"its traces {h5.name} fail their checksum", summary
        return "", summary

    def write(self, summary: dict, h5: bytes | None) -> None:
        """Record one finished run: its traces first (if any), then its summary.

        The files are written by a background thread, so that waiting for
        fsync overlaps the computation; :meth:`flush` waits for them.
        """
        if self._error is not None:
            raise self._error
        if self._thread is None:
            self._thread = threading.Thread(target=self._writer, name="piezoctl-parts", daemon=True)
            self._thread.start()
        record = dict(summary, computed_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                      piezoctl_version=__version__)
        self._queue.put((record, h5))

    def _writer(self) -> None:
        synced = time.monotonic()
        while True:
            item = self._queue.get()
            try:
                if self._error is None:
                    if item is _SYNC or item is _STOP:
                        self._sync()
                    else:
                        self._write_part(*item)
                        if time.monotonic() - synced >= SYNC_EVERY_S:
                            self._sync()
                            synced = time.monotonic()
            except BaseException as exc:  # noqa: BLE001  (raised again by flush)
                self._error = exc
            finally:
                self._queue.task_done()
            if item is _STOP:
                return

    def _write_part(self, record: dict, h5: bytes | None) -> None:
        key = record["key"]
        if h5 is not None:
            atomic_write(self.parts / f"{key}.h5", h5, durable=False)
            record[H5_DIGEST] = hashlib.sha256(h5).hexdigest()
        text = _with_digest(record)
        atomic_write(self.parts / f"{key}.json", text, durable=False)
        self._unsynced = True
        self._written[key] = json.loads(text)  # what done() would read back: NaN as None, lists

    def _sync(self) -> None:
        if self._unsynced:
            self._unsynced = False
            sync_filesystem(self.parts)

    def flush(self) -> None:
        """Wait until every part handed to :meth:`write` is on disk.

        Raises
        ------
        StorageError
            A part could not be written (one line: the path and the cause).
        """
        if self._thread is not None:
            self._queue.put(_SYNC)
        self._queue.join()
        if self._error is not None:
            raise self._error

    def write_traces(self, path: Path, summaries: Iterable[dict], *, config_yaml: str,
                     attrs: dict | None = None) -> int:
        """Rebuild ``traces.h5`` atomically from the parts with traces; returns the groups written.

        The groups are copied from the part files as they are (no
        recompression); the root attributes are those of ``simulate``'s
        traces.h5 with ``kind='compare'``.
        """
        summaries = [s for s in summaries if s.get("traces")]
        size = sum((self.parts / f"{s['key']}.h5").stat().st_size + 65536 for s in summaries)
        n = 0
        with h5_writer(Path(path), size_hint=size) as f:
            stamp_provenance(f, config_yaml=config_yaml, kind="compare", **(attrs or {}))
            runs = f.create_group("runs")
            for s in summaries:
                with h5py.File(self.parts / f"{s['key']}.h5", "r") as src:
                    src.copy(src["runs"][s["group"]], runs, name=s["group"])
                _reattach_scale(runs[s["group"]])
                n += 1
        return n


def _with_digest(record: dict) -> str:
    """``json_text`` of ``record`` with :data:`SUMMARY_DIGEST` added last, the body encoded once.

    The digest is that of the text without it (:func:`_summary_digest`); the field is then
    spliced in before the closing brace, where ``json_text`` of the record with the field
    appended puts it (the encoder is the pure-Python one with ``indent``: once, not twice).
    Sets ``record[SUMMARY_DIGEST]``.
    """
    record.pop(SUMMARY_DIGEST, None)
    body = json_text(record)
    digest = hashlib.sha256(body.encode()).hexdigest()
    record[SUMMARY_DIGEST] = digest
    if not body.endswith("\n}\n"):  # an empty record: no splice point (never a real summary)
        return json_text(record)
    return f'{body[:-3]},\n {json.dumps(SUMMARY_DIGEST)}: "{digest}"\n}}\n'


def _summary_digest(summary: dict) -> str:
    """SHA-256 of a summary as written (its JSON text), without its own digest field."""
    body = {k: v for k, v in summary.items() if k != SUMMARY_DIGEST}
    return hashlib.sha256(json_text(body).encode()).hexdigest()


def _reattach_scale(group: h5py.Group) -> None:
    """Attach ``t`` again as every dataset's dimension scale after a copy between files.

    ``H5Ocopy`` copies the datasets' compressed chunks as they are but not
    the object references that tie them to their scale.
    """
    t = group["t"]
    if "REFERENCE_LIST" in t.attrs:
        del t.attrs["REFERENCE_LIST"]
    for name, ds in group.items():
        if name == "t":
            continue
        if "DIMENSION_LIST" in ds.attrs:
            del ds.attrs["DIMENSION_LIST"]
        ds.dims[0].attach_scale(t)


def differences(a, b, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON-like values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in list(a) + [k for k in b if k not in a]:
            if a.get(k, ...) != b.get(k, ...):
                out += differences(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [prefix or "the whole identity"] if a != b else []
