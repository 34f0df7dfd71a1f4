"""Fault latches, one per device: a fault on one device never blocks another.

A session that ends in a fault latches it under its device's name (``mock``,
``mock:realtime``, ``comedi:/dev/comedi0`` ...); the next session on that
device is refused until ``piezoctl reset`` (or ``track --reset-fault``)
clears it.  All latches live in one small JSON file (``device.fault_latch``,
else ``$PIEZOCTL_STATE_DIR/fault.latch``, else
``~/.local/state/piezoctl/fault.latch``) that carries a format marker: a file
without it is not ours, and is never read further, overwritten or removed.
Writes go to a temporary file renamed into place, so a latch is never half written.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

from piezoctl.errors import ConfigError

FORMAT = "piezoctl-fault-latch"
VERSION = 1
_MAX_BYTES = 1 << 16
#: The key of a latch written before latches were per device: it holds every device until reset.
LEGACY = "any device (latched by an older piezoctl)"
_LEGACY_KEYS = {"reason", "run", "time_utc"}


def latch_path(cfg) -> Path:
    """The latch file of ``cfg``."""
    if cfg.device.fault_latch:
        return Path(cfg.device.fault_latch).expanduser()
    base = os.environ.get("PIEZOCTL_STATE_DIR") or str(Path.home() / ".local" / "state" / "piezoctl")
    return Path(base) / "fault.latch"


def _foreign(p: Path, why: str) -> ConfigError:
    return ConfigError(f"device.fault_latch = {p} is not a piezoctl fault latch ({why}); refusing to read, "
                       "overwrite or remove it; allowed: a file piezoctl creates (a new path), or empty for "
                       "the default")


def read_latches(cfg) -> dict[str, dict]:
    """Every latched fault, by device name (empty when none).

    Raises
    ------
    ConfigError
        The file exists but is not a piezoctl latch file.
    """
    p = latch_path(cfg)
    try:
        if p.stat().st_size > _MAX_BYTES:
            raise _foreign(p, f"{p.stat().st_size} bytes, more than a latch file holds")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as exc:
        raise _foreign(p, f"unreadable: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        doc = json.loads(text)
    except ValueError:
        raise _foreign(p, "not JSON") from None
    if isinstance(doc, dict) and set(doc) == _LEGACY_KEYS and all(isinstance(v, str) for v in doc.values()):
        return {LEGACY: doc}  # written by piezoctl before latches were kept per device
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("latches"), dict):
        raise _foreign(p, f"no {FORMAT!r} format marker")
    return {str(k): v if isinstance(v, dict) else {"reason": str(v)} for k, v in doc["latches"].items()}


def read_latch(cfg, device: str) -> dict | None:
    """The fault latched for ``device`` (or an older piezoctl's latch, which holds every device), or None."""
    latches = read_latches(cfg)
    return latches.get(device) or latches.get(LEGACY)


def _store(p: Path, latches: dict[str, dict]) -> None:
    if not latches:
        p.unlink(missing_ok=True)
        return
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps({"format": FORMAT, "version": VERSION, "latches": latches}, indent=1))
    os.replace(tmp, p)


def write_latch(cfg, device: str, reason: str, run: Path) -> None:
    """Latch a fault of ``device``.

    Raises
    ------
    ConfigError
        The file is not ours (it is left alone).
    OSError
        It cannot be written.
    """
    latches = read_latches(cfg)
    latches[device] = {"reason": reason, "run": str(run),
                       "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    _store(latch_path(cfg), latches)


def reset_faults(cfg, device: str | None = None) -> dict[str, dict]:
    """Clear the latch of ``device`` (None: every device); return what was cleared, by device."""
    latches = read_latches(cfg)
    if device is None:
        cleared, kept = latches, {}
    else:
        cleared = {k: v for k, v in latches.items() if k in (device, LEGACY)}
        kept = {k: v for k, v in latches.items() if k not in cleared}
    if cleared:
        _store(latch_path(cfg), kept)
    return cleared


def describe(device: str, fault: dict) -> str:
    """``mock: <reason> (since <time>, run <run>)``."""
    return (f"{device}: {fault.get('reason', '?')} (since {fault.get('time_utc', '?')}, "
            f"run {fault.get('run', '?')})")
