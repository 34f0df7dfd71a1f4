"""Run folders that are never left half-written under their final name.

A run is written into a hidden staging folder beside its destination and
renamed into place only when everything in it is complete (``os.rename`` of a
folder is atomic on one file system).  If the run fails, the staging folder
is removed and nothing that existed before is touched.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

from piezoctl.errors import ConfigError

DEFAULT_RUNS_ROOT = Path("runs")


def default_run_dir(config_path: str | None, *parts: str, root: Path = DEFAULT_RUNS_ROOT) -> Path:
    """``runs/<YYYYmmdd-HHMMSS>-<config stem>-<parts...>``, made unique with a counter."""
    stem = Path(config_path).stem if config_path else "default"
    label = "-".join([datetime.now().strftime("%Y%m%d-%H%M%S"), stem, *parts])
    label = re.sub(r"[^A-Za-z0-9_.+-]", "_", label)
    candidate = root / label
    i = 2
    while candidate.exists():
        candidate = root / f"{label}-{i}"
        i += 1
    return candidate


@contextmanager
def staged_run_dir(final: Path) -> Iterator[Path]:
    """Yield a staging folder that becomes ``final`` when the block succeeds.

    Raises
    ------
    ConfigError
        ``final`` exists and is not an empty folder.
    """
    final = Path(final)
    if final.exists() and (not final.is_dir() or any(final.iterdir())):
        raise ConfigError(f"--out = {final} already exists and is not empty; allowed: a new or empty folder")
    final.parent.mkdir(parents=True, exist_ok=True)
    stage = final.parent / f".{final.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        yield stage
        for f in stage.rglob("*"):
            if f.is_file():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
        if final.exists():
            final.rmdir()
        os.rename(stage, final)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
