"""Warm numba's on-disk cache: load, or compile once, every kernel a simulation runs.

The kernels are compiled with ``cache=True``, so the first process after an
install (or after a kernel's source changed) compiles them (~10 s) and every
later one loads them (~0.3 s).  :func:`warm` pays that first compile at a
chosen moment: ``piezoctl warm-up``, which ``make install`` runs, and the
parent of a process pool when :func:`cache_is_cold` says the workers would
otherwise all compile the same kernels at once.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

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


def cache_is_cold() -> bool:
    """Whether some kernel has no cache index beside its source, or one older than the source.

    A cheap file check (no numba import).  True also when numba keeps its
    cache elsewhere (a read-only install); then a warm-up in the parent is one
    extra cache load, never a compile per worker.
    """
    for kernel in _kernels():
        src = Path(kernel.py_func.__code__.co_filename)
        index = _index_files(kernel)
        if not index or max(p.stat().st_mtime for p in index) < src.stat().st_mtime:
            return True
    return False


def warm(cfg: Config | None = None) -> dict[str, float]:
    """Run every simulation kernel once on a short run; returns seconds per step.

    A 20-ms run of each controller kind of ``cfg`` (default: the embedded
    paper set-up; the fused loop holds the PID's kernel too), one open-loop
    drive and one sample of the step objects, so each kernel sees the
    argument types real runs give it.
    """
    from piezoctl.controllers.composite import make_controller
    from piezoctl.models.stage import VirtualStage, build_stage_physics
    from piezoctl.sim.tracking import run_tracking

    cfg = cfg or Config(gains=default_gains())
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    kinds = {"pid" if g.controller == "pid" else "composite": name for name, g in cfg.gains.items()}
    omega = cfg.reference.omega_rad_s[0]
    for name in kinds.values():
        run_tracking(cfg, name, omega, None, duration_s=0.02)
        ctrl = make_controller(cfg.gains[name], cfg.model, cfg.dt_s, 1.0)
        ctrl.step(0.0, 0.0, 0.0, 0.0, 0.0)
    times["closed_loop_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    stage = VirtualStage(build_stage_physics(cfg.stage, cfg.dt_s), seed=cfg.stage.seed)
    stage.run_open_loop(np.zeros(10))
    stage.write_v(stage.read_v())
    times["stage_s"] = time.perf_counter() - t0
    return times


def kernels_loaded() -> bool:
    """Whether every simulation kernel is a numba dispatcher already (this process warmed)."""
    return not any(isinstance(k, LazyKernel) and k.dispatcher is None for k in _kernels())
