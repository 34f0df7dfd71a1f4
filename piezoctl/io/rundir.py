"""Run folders: their default names, and writing them whole (see :mod:`piezoctl.io.atomic`).

A run is written into a hidden staging folder beside its destination and
renamed into place only when everything in it is complete (``os.rename`` of a
folder is atomic on one file system).  If the run fails or is interrupted, the
staging folder is removed and nothing that existed before is touched; staging
folders left by a killed run are swept by the next run into the same parent.
"""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path

from piezoctl.io.atomic import check_new_dir, staged_dir

DEFAULT_RUNS_ROOT = Path("runs")
#: ``staged_run_dir(final)``: yield a staging folder that becomes ``final`` (see :func:`staged_dir`).
staged_run_dir = staged_dir
__all__ = ["DEFAULT_RUNS_ROOT", "check_new_dir", "default_run_dir", "staged_run_dir"]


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

