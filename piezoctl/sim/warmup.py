"""Warm the kernels: build the fused loop ahead of time, fill numba's cache, or load them.

Three moments, three functions:

- :func:`warm` (``piezoctl warm-up``, run by ``make install``): compile every
  kernel into numba's on-disk cache (the first time ~10 s, then ~0.3 s to
  load), then build the ahead-of-time compiled copies of the entry kernels
  (the fused loop, the open-loop drive, eq 6's lookup; :mod:`piezoctl.jit.aot`, ~6 s each,
  once per source), so that later commands start without numba at all.
- :func:`prepare`: what a process needs before its runs: the fused loop
  loaded (its compiled copy, else numba's).  Each pool worker calls it once.
- :func:`cache_is_cold`: a cheap file check, without importing numba, for a
  pool's parent: true when the workers would otherwise each compile the same
  kernels at once (then the parent calls :func:`warm` before forking).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezoctl import jit
from piezoctl.config import Config, default_gains
from piezoctl.jit import LazyKernel


def _kernels() -> list:
    """The kernels :func:`warm` calls from Python (so numba caches each), lazy or compiled.

    The PID's step kernel is compiled inside :func:`~piezoctl.sim.loop.closed_loop`; its
    own entry is cached when a session first steps a PID.
    """
    from piezoctl.controllers import law
    from piezoctl.models import stage
    from piezoctl.sim import loop

    return [loop.closed_loop, law.composite_step, stage.stage_measure, stage.stage_apply, stage.run_open_loop]


def _index_files(kernel) -> list[Path]:
    func = kernel.py_func
    src = Path(func.__code__.co_filename)
    return sorted((src.parent / "__pycache__").glob(f"{src.stem}.{func.__qualname__}-*.nbi"))


def _aot_ready() -> bool:
    """Whether the fused loop has an up-to-date ahead-of-time compiled copy (and may load it)."""
    from piezoctl.jit import aot
    from piezoctl.sim import loop

    k = loop.closed_loop
    return (isinstance(k, LazyKernel) and k.aot_signature is not None and aot.enabled()
            and aot.find(k.py_func, k.aot_signature) is not None)


def cache_is_cold() -> bool:
    """Whether a run would compile: no up-to-date compiled fused loop, and some kernel's numba cache is stale.

    A cheap file check (no numba import): numba's cache index beside each
    kernel's source, older than the source or missing.  True also when numba
    keeps its cache elsewhere (a read-only install); then a warm-up in the
    parent is one extra cache load, never a compile per worker.
    """
    if _aot_ready():
        return False
    for kernel in _kernels():
        src = Path(kernel.py_func.__code__.co_filename)
        index = _index_files(kernel)
        if not index or max(p.stat().st_mtime for p in index) < src.stat().st_mtime:
            return True
    return False


def prepare(cfg: Config | None = None) -> None:
    """Load the fused loop into this process (a 2-ms run per controller kind of ``cfg``)."""
    from piezoctl.sim.tracking import run_tracking

    cfg = cfg or Config(gains=default_gains())
    kinds = {"pid" if g.controller == "pid" else "composite": name for name, g in cfg.gains.items()}
    for name in kinds.values():
        run_tracking(cfg, name, cfg.reference.omega_rad_s[0], None, duration_s=0.002)


@dataclass(frozen=True)
class WarmUp:
    """What :func:`warm` did, and how long it took.

    Attributes
    ----------
    jit_s : float
        Filling (or loading) numba's cache with every simulation kernel, s.
    aot_s : float
        Building the entry kernels' ahead-of-time copies, s (0 when not asked).
    aot_error : str or None
        Why a copy could not be built (one line; the JIT then serves), else None.
    """

    jit_s: float
    aot_s: float = 0.0
    aot_error: str | None = None


def warm(cfg: Config | None = None, ahead: bool = True) -> WarmUp:
    """Fill numba's cache with every simulation kernel, then build the ahead-of-time copies.

    A 20-ms run of each controller kind of ``cfg`` (default: the embedded
    paper set-up; the fused loop holds the PID's kernel too), one open-loop
    drive and one sample of the step objects, so each kernel sees the
    argument types real runs give it; all through numba's JIT
    (:func:`piezoctl.jit.jit_only`), so its cache serves where no compiled copy
    loads.  Then, with ``ahead``, each entry kernel is compiled ahead of time
    (seconds, once per source; a failure, e.g. no C compiler, is reported in
    the result's ``aot_error`` and leaves the JIT in use).
    """
    from piezoctl.controllers.composite import make_controller
    from piezoctl.models.stage import VirtualStage, build_stage_physics
    from piezoctl.models.static import StaticHysteresis
    from piezoctl.sim.tracking import run_tracking

    cfg = cfg or Config(gains=default_gains())
    t0 = time.perf_counter()
    kinds = {"pid" if g.controller == "pid" else "composite": name for name, g in cfg.gains.items()}
    omega = cfg.reference.omega_rad_s[0]
    with jit.jit_only():
        for name in kinds.values():
            run_tracking(cfg, name, omega, None, duration_s=0.02)
            ctrl = make_controller(cfg.gains[name], cfg.model, cfg.dt_s, 1.0)
            ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0)
        stage = VirtualStage(build_stage_physics(cfg.stage, cfg.dt_s), seed=cfg.stage.seed)
        stage.run_open_loop(np.zeros(10))
        stage.write_v(stage.read_v())
        StaticHysteresis(np.zeros(8), 1.0, 1.0).H(np.zeros(3))  # eq 6's table lookup (reports, calibrate)
    jit_s = time.perf_counter() - t0
    if not ahead:
        return WarmUp(jit_s)
    t0, error = time.perf_counter(), None
    for kernel in jit.entry_kernels():
        try:
            kernel.build_ahead()
        except Exception as exc:  # no compiler, no numba.pycc, ...: the JIT serves, slower to start
            error = f"{kernel.__name__}: {type(exc).__name__}: {exc}".splitlines()[0]
    return WarmUp(jit_s, time.perf_counter() - t0, error)


def kernels_loaded() -> bool:
    """Whether this process has its fused loop loaded already (a compiled copy or numba's)."""
    from piezoctl.sim import loop

    k = loop.closed_loop
    return not isinstance(k, LazyKernel) or k.dispatcher is not None
