"""piezoctl: experiment runner for piezo-driven nanopositioning control."""

from __future__ import annotations

import functools


@functools.cache
def _version() -> str:
    # importlib.metadata costs ~30-90 ms to import (it parses e-mail headers): only when asked.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("piezoctl")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0.1.0"


def __getattr__(name: str) -> str:
    """``piezoctl.__version__``, read from the installed metadata on first use."""
    if name == "__version__":
        return _version()
    raise AttributeError(name)
