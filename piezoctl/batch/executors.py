"""Where a compare's runs execute: in this process, a local process pool, or a Dask cluster.

Workers only compute.  :func:`run_chunk` runs a list of
:class:`~piezoctl.batch.sweep.RunSpec` and returns one :class:`Outcome`
each: a summary (metrics, status) and, for a run that keeps its traces, the
bytes of a small HDF5 file holding its ``/runs/<group>`` (compressed in the
worker, so the parent only writes bytes).  The parent writes every part file,
so a Dask cluster needs no file system shared with it.

Runs are deterministic (the noise seed is part of the config), so an outcome
does not depend on the executor that computed it, bit for bit.

A run fails without stopping the sweep when it diverges
(:class:`~piezoctl.errors.SimulationError`), when its config is refused by the
simulator, or when it saturates: its u sits at the amplifier rail (the
narrower of the DAC range and the amplifier's input range) for more than
``RunSpec.saturation_frac`` of its samples (default 5 %).
"""

from __future__ import annotations

import contextlib
import io
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass

import numpy as np

from piezoctl.errors import ConfigError, PiezoctlError, SimulationError

#: How long to try to reach a Dask scheduler, s.
CONNECT_TIMEOUT_S = 10.0
#: Origin of a table that could not be made; its runs fail with the reason that follows.
FAILED = "failed:"


class ExecutorError(PiezoctlError, RuntimeError):
    """An executor cannot be started or reached (a bad scheduler address, no dask)."""

    exit_code = 2


@dataclass
class Outcome:
    """What a worker returns for one run.

    Attributes
    ----------
    summary : dict
        ``key``, ``controller``, ``omega_rad_s``, ``status`` (``ok``,
        ``diverged``, ``saturated`` or ``error``), ``reason``, the metrics
        (µm, V; None after a divergence), ``saturated_frac`` and provenance
        (``compute_s``, ``host``, ``pid``).
    h5 : bytes or None
        A traces file holding ``/runs/<group>``, when the run keeps its traces.
    """

    summary: dict
    h5: bytes | None = None


def amplifier_rails(stage) -> tuple[float, float]:
    """The voltages u cannot pass: the narrower of the DAC range and the amplifier input, V."""
    return (max(stage.dac_range_v[0], stage.amplifier_input_v[0]),
            min(stage.dac_range_v[1], stage.amplifier_input_v[1]))


def feedforward_attr(origin: str) -> str:
    """A table's origin without how it was obtained this time (``cache:K`` -> ``calibration:K``)."""
    for prefix in ("cache:", "calibrated:"):
        if origin.startswith(prefix):
            return "calibration:" + origin[len(prefix):]
    return origin


def run_one(spec, table, origin: str = "") -> Outcome:
    """Run one spec on the virtual stage and summarise it (never raises for a failed run)."""
    from piezoctl.sim.tracking import TRACE_UNITS, run_summary, run_tracking

    t0 = time.perf_counter()
    summary = {"key": spec.key, "index": spec.index, "controller": spec.controller,
               "omega_rad_s": spec.omega_rad_s, "duration_s": spec.duration_s,
               "point": [list(p) for p in spec.point], "group": spec.group,
               "status": "ok", "reason": "", "mae_um": None, "rmse_um": None, "max_abs_e_um": None,
               "mae_last_period_um": None, "u_min_v": None, "u_max_v": None,
               "saturated_frac": None, "traces": False}
    h5 = None
    try:
        if origin.startswith(FAILED):
            raise PiezoctlError(f"no feedforward table: {origin[len(FAILED):]}")
        lo, hi = amplifier_rails(spec.config.stage)
        args = (spec.config, spec.controller, spec.omega_rad_s, table, spec.duration_s)
        if spec.keep_traces:
            result = run_tracking(*args)
            u = result.traces["u"]
            metrics, frac = result.metrics, float(np.count_nonzero((u <= lo) | (u >= hi))) / max(1, u.size)
        else:  # the same metrics, without allocating traces that would be dropped
            brief = run_summary(*args, rails_v=(lo, hi))
            metrics, frac = brief.metrics, brief.rail_frac
    except SimulationError as exc:
        summary.update(status="diverged", reason=str(exc))
    except PiezoctlError as exc:
        summary.update(status="error", reason=" ".join(str(exc).split()))
    else:
        summary.update(asdict(metrics), saturated_frac=frac)
        if frac > spec.saturation_frac:
            summary.update(status="saturated",
                           reason=f"u at the amplifier rail ({lo:g} or {hi:g} V) for {100 * frac:.1f} % "
                                  f"of the run (limit {100 * spec.saturation_frac:g} %)")
        if spec.keep_traces:
            h5 = _h5_image(spec, result, summary, TRACE_UNITS, origin)
            summary["traces"] = True
    summary.update(compute_s=time.perf_counter() - t0, host=socket.gethostname(), pid=os.getpid())
    return Outcome(summary, h5)


def _h5_image(spec, result, summary, units, origin: str) -> bytes:
    """An in-memory HDF5 file holding the run as ``/runs/<group>`` (the layout of traces.h5)."""
    import h5py

    from piezoctl.io.traces import write_run_group

    attrs = {**result.attrs, **asdict(result.metrics), "feedforward": feedforward_attr(origin),
             "run_key": spec.key, "status": summary["status"], "reason": summary["reason"],
             "saturated_frac": summary["saturated_frac"]}
    for name, value in spec.point:
        attrs[f"sweep:{name}"] = value if isinstance(value, (int, float, str)) else str(value)
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        write_run_group(f.create_group("runs"), spec.group, result.traces, units, attrs)
    return buf.getvalue()


def run_chunk(specs: list, tables: dict) -> list[Outcome]:
    """Run specs in order; ``tables`` maps ``RunSpec.table_key`` to ``(table, origin)``."""
    return [run_one(s, *tables[s.table_key]) for s in specs]


def calibrate_one(key: str, cfg):
    """``(key, load_or_calibrate(cfg))``: a stage's static hysteresis, cached on the worker's disk."""
    from piezoctl.experiment.calibrate import load_or_calibrate

    try:
        return key, load_or_calibrate(cfg)
    except PiezoctlError as exc:  # the runs on this stage fail, the others go on
        return key, (None, FAILED + "calibration failed: " + " ".join(str(exc).split()))


#: Serial compute (s) below which a local pool costs more than it saves: forking, each
#: worker's numba cache load (~0.5 s, once per worker) and moving the traces back.
INLINE_BELOW_S = 1.0
#: Cost of one simulated sample in the fused loop with its trace image, s (a conservative
#: figure; `make bench` measures ~0.15 µs for the loop alone).
STEP_COST_S = 0.3e-6


def estimated_compute_s(specs: Iterable) -> float:
    """Serial compute time a list of runs needs, s: samples x :data:`STEP_COST_S` + 2 ms a run."""
    return sum(s.duration_s / s.config.dt_s * STEP_COST_S + 2e-3 for s in specs)


def runs_inline(executor_name: str, workers: int, specs: list) -> bool:
    """Whether a compare is better run in this process than on the pool it names.

    Only the default local pool with its default size is replaced (an explicit
    ``--workers`` or a Dask scheduler is obeyed): when the runs need less than
    :data:`INLINE_BELOW_S` of compute, starting workers costs more than the
    second core saves.  The outcomes are the same bit for bit.
    """
    return executor_name == "processes" and workers == 0 and estimated_compute_s(specs) < INLINE_BELOW_S


# -- executors ------------------------------------------------------------


class SerialExecutor:
    """Runs tasks one after the other in this process."""

    name = "serial"
    workers = 1

    def map_unordered(self, fn: Callable, tasks: Iterable[tuple]) -> Iterator:
        """Yield ``fn(*task)`` for each task, here in order."""
        return (fn(*task) for task in tasks)

    def close(self) -> None:
        """Nothing to release."""


def _watch_parent(parent_pid: int) -> None:
    """In a worker: exit when the parent is gone (``kill -9`` leaves no orphans computing)."""

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _init_worker(parent_pid: int, warm: bool) -> None:
    """Once per worker, before its first task: the parent watch, then the kernels loaded.

    A forked worker whose parent loaded the fused loop has it already; otherwise
    it loads it here (its compiled copy, else numba's cache), once, in parallel
    with the others.
    """
    _watch_parent(parent_pid)
    if warm:
        from piezoctl.sim import warmup

        if not warmup.kernels_loaded():
            warmup.prepare()


class ProcessExecutor:
    """A local pool of worker processes (:class:`concurrent.futures.ProcessPoolExecutor`).

    Each worker is initialised once (:func:`_init_worker`): it loads the
    simulation kernels from numba's cache before its first task, so no run pays
    for it.  On Linux the workers are forked: when the parent compiled the
    kernels first (a cold cache, see :func:`piezoctl.sim.warmup.cache_is_cold`),
    they inherit them instead of each compiling the same code.

    Parameters
    ----------
    workers : int
        Worker processes; 0: one per core.
    warm : bool
        Load the simulation kernels in each worker at its start.
    """

    name = "processes"

    def __init__(self, workers: int = 0, warm: bool = True) -> None:
        import multiprocessing as mp

        self.workers = workers or os.cpu_count() or 1
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context(method),
                                         initializer=_init_worker, initargs=(os.getpid(), warm))

    def map_unordered(self, fn: Callable, tasks: Iterable[tuple]) -> Iterator:
        """Submit every task now; the iterator yields ``fn(*task)`` as tasks complete."""
        return self._results({self._pool.submit(fn, *task) for task in tasks})

    @staticmethod
    def _results(pending: set) -> Iterator:
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        finally:
            for f in pending:
                f.cancel()

    def close(self) -> None:
        """Stop the workers (pending tasks are cancelled)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Tasks on a Dask distributed cluster: an existing scheduler, or a LocalCluster.

    Parameters
    ----------
    address : str or None
        ``tcp://HOST:PORT`` of a running scheduler; None starts a LocalCluster
        of ``workers`` worker processes with one thread each.
    workers : int
        LocalCluster size; 0: one per core.
    """

    name = "dask"

    def __init__(self, address: str | None = None, workers: int = 0, timeout_s: float | None = None) -> None:
        try:
            import logging

            from distributed import Client, LocalCluster
        except ImportError:
            raise ExecutorError("--scheduler needs Dask: pip install 'dask[distributed]' "
                                "(or piezoctl[dask]); allowed without it: processes, serial") from None
        self._cluster = None
        try:
            if address is None:
                self._cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                                             processes=True, dashboard_address=None,
                                             silence_logs=logging.ERROR)
                self._client = Client(self._cluster)
            else:
                self._client = Client(address, timeout=timeout_s or CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            self.close()
            raise ExecutorError(f"--scheduler = {address or 'local'}: cannot start or reach the Dask "
                                f"cluster ({exc}); allowed: a running scheduler's tcp://HOST:PORT, "
                                "local, processes or serial") from None
        info = self._client.scheduler_info()
        self.workers = max(1, sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()))
        self.name = f"dask {address or 'LocalCluster'}"

    def scatter(self, data):
        """Send ``data`` to every worker once; returns a future to pass in tasks."""
        return self._client.scatter(data, broadcast=True)

    def map_unordered(self, fn: Callable, tasks: Iterable[tuple]) -> Iterator:
        """Submit every task now; the iterator yields ``fn(*task)`` as tasks complete."""
        return self._results([self._client.submit(fn, *task, pure=False) for task in tasks])

    def _results(self, futures: list) -> Iterator:
        from distributed import as_completed

        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            self._client.cancel([f for f in futures if not f.done()])

    def close(self) -> None:
        """Disconnect, and stop the LocalCluster if this executor started it."""
        for thing in (getattr(self, "_client", None), self._cluster):
            if thing is not None:
                with contextlib.suppress(Exception):  # closing must not hide the real error
                    thing.close()


#: The executors a config may name: they run on this machine only.
LOCAL_EXECUTORS = ("processes", "serial", "local")


def check_executor(name: str, remote_ok: bool, origin: str = "compare.executor") -> None:
    """Refuse a remote Dask scheduler unless it came from the command line.

    A Dask scheduler exchanges pickles: a config from someone else naming
    ``tcp://their-host`` would make piezoctl unpickle what that host sends.
    So a config may name only the local executors; a remote scheduler is
    taken from ``--scheduler`` alone (``remote_ok``).

    Raises
    ------
    ConfigError
        ``name`` is remote and ``remote_ok`` is false (one line naming ``origin``).
    """
    if name not in LOCAL_EXECUTORS and not remote_ok:
        raise ConfigError(f"{origin} = {name!r}: a remote Dask scheduler is never taken from a config "
                          f"(it would send pickles to unpickle); allowed in a config: "
                          f"{', '.join(LOCAL_EXECUTORS)}; a remote one only on the command line: "
                          f"--scheduler {name}")


def make_executor(name: str, workers: int = 0, *, remote_ok: bool = False):
    """The executor for a ``compare.executor`` / ``--scheduler`` value.

    Parameters
    ----------
    name : str
        ``processes``, ``serial``, ``local`` or ``tcp://HOST:PORT``.
    workers : int
        Worker processes (``processes``, ``local``); 0: one per core.
    remote_ok : bool
        True only when ``name`` came from the command line (``--scheduler``):
        a remote scheduler is refused otherwise (:func:`check_executor`).
    """
    check_executor(name, remote_ok)
    if name == "serial":
        return SerialExecutor()
    if name == "processes":
        return ProcessExecutor(workers)
    if name == "local":
        return DaskExecutor(None, workers)
    return DaskExecutor(name, workers)


def _indexed_call(fn: Callable, index: int, arg):
    return index, fn(arg)


def ordered_map(executor) -> Callable:
    """A ``map(fn, iterable) -> list`` over ``executor``, results in input order.

    For callers that want the builtin ``map`` contract, e.g. the ``workers``
    argument of :func:`scipy.optimize.differential_evolution`.
    """

    def _map(fn: Callable, iterable: Iterable) -> list:
        args = list(iterable)
        out = [None] * len(args)
        for index, value in executor.map_unordered(_indexed_call, [(fn, i, a) for i, a in enumerate(args)]):
            out[index] = value
        return out

    return _map
