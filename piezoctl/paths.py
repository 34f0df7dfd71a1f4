"""Where piezoctl keeps its per-user files, and which source it runs from.

- :func:`cache_dir`: what can be recomputed (calibration tables):
  ``$PIEZOCTL_CACHE_DIR``, else ``$XDG_CACHE_HOME/piezoctl``, else ``~/.cache/piezoctl``.
- :func:`state_dir`: what must survive a reboot but is not data (the fault latch):
  ``$PIEZOCTL_STATE_DIR``, else ``$XDG_STATE_HOME/piezoctl``, else ``~/.local/state/piezoctl``.
- :func:`git_commit`: the commit of the checkout piezoctl runs from, for provenance,
  read from ``.git`` without running git (None for an installed wheel).
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path


def _user_dir(own: str, xdg: str, fallback: tuple[str, ...]) -> Path:
    if os.environ.get(own):
        return Path(os.environ[own]).expanduser()
    base = os.environ.get(xdg)
    # The XDG spec: a relative path in $XDG_* is invalid and must be ignored.
    if base and Path(base).is_absolute():
        return Path(base) / "piezoctl"
    return Path.home().joinpath(*fallback, "piezoctl")


def cache_dir() -> Path:
    """Per-user cache folder (may not exist yet)."""
    return _user_dir("PIEZOCTL_CACHE_DIR", "XDG_CACHE_HOME", (".cache",))


def state_dir() -> Path:
    """Per-user state folder (may not exist yet)."""
    return _user_dir("PIEZOCTL_STATE_DIR", "XDG_STATE_HOME", (".local", "state"))


_SHA = re.compile(r"[0-9a-f]{40}([0-9a-f]{24})?")


def _git_dir(root: Path) -> Path | None:
    dot = root / ".git"
    if dot.is_dir():
        return dot
    if dot.is_file():  # a worktree or submodule: "gitdir: <path>"
        text = dot.read_text(encoding="utf-8").strip()
        if text.startswith("gitdir:"):
            path = Path(text.split(":", 1)[1].strip())
            return path if path.is_absolute() else (root / path).resolve()
    return None


def _resolve_ref(git_dir: Path, ref: str) -> str | None:
    common = git_dir
    if (git_dir / "commondir").is_file():  # worktrees keep branches in the main repository
        common = (git_dir / (git_dir / "commondir").read_text(encoding="utf-8").strip()).resolve()
    for base in (git_dir, common):
        loose = base / ref
        if loose.is_file():
            sha = loose.read_text(encoding="utf-8").strip()
            return sha if _SHA.fullmatch(sha) else None
    packed = common / "packed-refs"
    if packed.is_file():
        for line in packed.read_text(encoding="utf-8").splitlines():
            sha, _, name = line.partition(" ")
            if name == ref and _SHA.fullmatch(sha):
                return sha
    return None


@functools.cache
def git_commit(root: str | None = None) -> str | None:
    """The commit (40 hex digits) of the git checkout holding piezoctl, or None.

    ``root``: the checkout's folder (default: the one above the package).  Read
    from the files under ``.git`` (HEAD, loose or packed refs, worktrees), so
    it costs no subprocess; uncommitted changes are not detected.
    """
    top = Path(root) if root is not None else Path(__file__).resolve().parents[1]
    try:
        git_dir = _git_dir(top)
        if git_dir is None:
            return None
        head = (git_dir / "HEAD").read_text(encoding="utf-8").strip()
        if head.startswith("ref:"):
            return _resolve_ref(git_dir, head.split(":", 1)[1].strip())
        return head if _SHA.fullmatch(head) else None
    except (OSError, UnicodeDecodeError):
        return None
