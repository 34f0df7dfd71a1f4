"""What a run will allocate, estimated from its config before anything is allocated.

A run holds a handful of float64 arrays of one value per sample (the sampled
reference, the noise, the traces and the controller's parts), so its memory
is ``samples × arrays × 8`` bytes.  A config whose run would need more than
:func:`max_run_bytes` is refused when it is loaded, with the estimate, instead
of failing (or swapping) half-way: ``dt_s: 1e-6`` with ``duration_s: 3600``
asks for 3.6e9 samples, about 920 GB.

Callers that change a duration after loading (``simulate --duration``,
``compare --duration``, a sweep) call :func:`check_run_size` again with it.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

from piezoctl.errors import ConfigError

if TYPE_CHECKING:
    from piezoctl.config.schema import Config
    from piezoctl.config.yamlio import Found, Lines

#: float64 arrays of one value per sample that a tracking run holds at its peak: the
#: reference (t, θ, shape and its two derivatives, x_d, ẋ_d, ẍ_d), the noise, x, u, u_applied,
#: six controller parts, and the traces in µm and V written from them (t, x_d, x, e, u, u_applied, parts).
TRACKING_ARRAYS = 32
#: The same for an open-loop calibration or identification run (drive, reading, grid, phase, ...).
OPEN_LOOP_ARRAYS = 16
BYTES_PER_VALUE = 8
_TWO_PI = 2.0 * math.pi


def max_run_bytes() -> int:
    """Largest allocation a run may ask for, bytes.

    ``$PIEZOCTL_MAX_RUN_BYTES`` if set, else half the machine's memory, at
    most 16 GiB.
    """
    env = os.environ.get("PIEZOCTL_MAX_RUN_BYTES")
    if env:
        try:
            return int(float(env))
        except ValueError:
            pass
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        ram = 8 << 30
    return int(min(16 << 30, ram // 2))


def samples(duration_s: float, dt_s: float) -> int:
    """Samples of a run of ``duration_s`` at ``dt_s`` (one more than the intervals)."""
    return int(math.ceil(duration_s / dt_s)) + 1


def run_bytes(duration_s: float, dt_s: float, arrays: int = TRACKING_ARRAYS) -> int:
    """Estimated peak allocation of a run, bytes: samples × arrays × 8."""
    return samples(duration_s, dt_s) * arrays * BYTES_PER_VALUE


def _gib(n: float) -> str:
    return f"{n / (1 << 30):.3g} GiB"


def runs(cfg: Config, duration_s: float | None = None) -> list[tuple[tuple[str, ...], str, float, int]]:
    """The runs a config asks for: (field path, what, duration s, arrays) of each."""
    cal = cfg.calibration
    ident = cfg.identification
    return [
        (("reference", "duration_s"), "a tracking run", cfg.reference.duration_s if duration_s is None
         else duration_s, TRACKING_ARRAYS),
        (("calibration", "periods"), "the calibration", cal.periods * _TWO_PI / cal.omega_rad_s, OPEN_LOOP_ARRAYS),
        (("identification", "duration_s"), "the identification sweep", ident.duration_s + ident.settle_s,
         OPEN_LOOP_ARRAYS),
    ]


def _message(path: tuple[str, ...], what: str, duration: float, arrays: int, dt_s: float, limit: int) -> str | None:
    need = run_bytes(duration, dt_s, arrays)
    if need <= limit:
        return None
    return (f"{'.'.join(path)}: {what} of {duration:g} s at dt_s = {dt_s:g} s is {samples(duration, dt_s):.3g} "
            f"samples, about {_gib(need)} ({arrays} arrays x 8 bytes a sample); allowed: at most {_gib(limit)} "
            "(a shorter run, a larger dt_s, or $PIEZOCTL_MAX_RUN_BYTES)")


def budget_problems(cfg: Config, lines: Lines) -> list[Found]:
    """One problem per run of ``cfg`` that would allocate more than :func:`max_run_bytes` (loader's check)."""
    from piezoctl.config.yamlio import Found

    limit = max_run_bytes()
    found = []
    for path, what, duration, arrays in runs(cfg):
        text = _message(path, what, duration, arrays, cfg.dt_s, limit)
        if text is not None:
            given = path if path in lines.key else ("dt_s",)
            source, line = lines.of_key(given)
            found.append(Found(source, line, path, text))
    return found


def check_run_size(cfg: Config, duration_s: float | None = None) -> None:
    """Refuse, before allocating, a tracking run of ``duration_s`` (default the config's) that is too large.

    Raises
    ------
    ConfigError
        With the estimate and the limit.
    """
    path, what, duration, arrays = runs(cfg, duration_s)[0]
    text = _message(path, what, duration, arrays, cfg.dt_s, max_run_bytes())
    if text is not None:
        raise ConfigError(text)
