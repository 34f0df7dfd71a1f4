"""Closed-loop tracking runs on the virtual stage.

:func:`run_tracking` computes; it returns a :class:`TrackingResult` and
writes nothing.  Writing traces is :mod:`piezoctl.io.traces`' job, printing
the CLI's.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezoctl.config.budget import check_run_size
from piezoctl.config.loader import gain_set
from piezoctl.config.schema import Config, GainSet, ReferenceConfig
from piezoctl.controllers.composite import make_controller
from piezoctl.controllers.law import PARTS
from piezoctl.errors import ConfigError, SimulationError
from piezoctl.models.stage import VirtualStage, build_stage_physics
from piezoctl.models.static import StaticHysteresis
from piezoctl.reference import PeriodicReference, ReferenceSamples
from piezoctl.sim.loop import closed_loop
from piezoctl.units import UM_PER_V

#: Units of each trace, as written to HDF5.
TRACE_UNITS = {
    "t": "s", "x_d": "um", "x": "um", "e": "um", "x_true": "um", "u": "V", "u_applied": "V",
    "u1": "V", "u2": "V", "u3": "V", "d_hat": "V/s^2", "f_hat": "V/s",
}


@dataclass(frozen=True)
class TrackingMetrics:
    """Error statistics of one run (µm, V).

    ``mae_um`` and the other error statistics are taken on the ADC reading
    ``x`` (what a hardware session sees: sensor noise and quantisation
    included); ``mae_true_um`` and ``mae_true_last_period_um`` on the true,
    noise-free position, which only the virtual stage knows (None elsewhere).
    """

    mae_um: float
    rmse_um: float
    max_abs_e_um: float
    mae_last_period_um: float
    u_min_v: float
    u_max_v: float
    mae_true_um: float | None = None
    mae_true_last_period_um: float | None = None

    @classmethod
    def compute(cls, e_um: np.ndarray, u_v: np.ndarray, period_samples: float,
                e_true_um: np.ndarray | None = None, scratch: tuple | None = None) -> TrackingMetrics:
        """Statistics of the error ``e_um`` (µm, on the reading), the input ``u_v`` (V) and,
        where known, the true error ``e_true_um`` (µm, true position − x_d), all shape (K,).

        ``scratch``, two float arrays of shape (K,), holds the intermediate |e| and e² instead
        of new arrays (same values); ``e_true_um`` is then overwritten by its magnitude.
        """
        n_last = max(1, min(e_um.size, int(round(period_samples))))
        if scratch is None:
            ae, sq = np.abs(e_um), e_um**2
            at = None if e_true_um is None else np.abs(e_true_um)
        else:
            ae, sq = np.abs(e_um, out=scratch[0]), np.square(e_um, out=scratch[1])
            at = None if e_true_um is None else np.abs(e_true_um, out=e_true_um)
        return cls(
            mae_um=float(ae.mean()),
            rmse_um=float(np.sqrt(np.mean(sq))),
            max_abs_e_um=float(ae.max()),
            mae_last_period_um=float(ae[-n_last:].mean()),
            u_min_v=float(u_v.min()),
            u_max_v=float(u_v.max()),
            mae_true_um=None if at is None else float(at.mean()),
            mae_true_last_period_um=None if at is None else float(at[-n_last:].mean()),
        )


@dataclass
class TrackingResult:
    """The traces and metrics of one tracking run.

    Attributes
    ----------
    controller : str
    omega_rad_s : float
    traces : dict of str to ndarray, each shape (K,)
        ``t`` (s), ``x_d``, ``x``, ``e`` (µm), ``u``, ``u_applied`` (V) and the
        controller's parts (``u1``, ``u2``, ``u3`` in V, ``d_hat`` in V/s^2,
        ``f_hat`` in V/s) where it has them.  ``x`` is the ADC reading,
        ``x_true`` (µm) the true, noise-free position it was taken of.
    metrics : TrackingMetrics
    attrs : dict
        Run attributes for provenance (gains, dt, seed, ...).
    """

    controller: str
    omega_rad_s: float
    traces: dict[str, np.ndarray]
    metrics: TrackingMetrics
    attrs: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        """Group name of this run in traces.h5."""
        return f"{self.controller}_w{self.omega_rad_s:g}"


#: Sampled references kept for reuse, most recent last (a sweep runs a few ω many times).
_SAMPLES: OrderedDict = OrderedDict()
_SAMPLES_KEPT = 8
_SAMPLES_LOCK = threading.Lock()


def sampled_reference(cfg: ReferenceConfig, ref: PeriodicReference, n: int, dt_s: float) -> ReferenceSamples:
    """``ref.sample(n, dt_s)``, remembered for the next run of the same reference (same arrays, same values).

    Sampling a 5-s reference costs about as much as a quarter of the run; a sweep
    repeats a handful of references hundreds of times.  Only the shapes computed
    from the config alone are kept (a ``file`` shape is read again each time).
    The arrays returned are shared: the fused loop only reads them, and callers
    must not write to them (:func:`run_tracking` copies the one it hands out).
    """
    if cfg.shape not in ("sine", "triangle"):
        return ref.sample(n, dt_s)
    key = (cfg.shape, cfg.smoothing_frac if cfg.shape == "triangle" else None, ref.lo_v, ref.trip_v,
           ref.omega_rad_s, int(n), float(dt_s))
    with _SAMPLES_LOCK:
        rs = _SAMPLES.get(key)
        if rs is not None:
            _SAMPLES.move_to_end(key)
            return rs
    rs = ref.sample(n, dt_s)
    with _SAMPLES_LOCK:
        _SAMPLES[key] = rs
        while len(_SAMPLES) > _SAMPLES_KEPT:
            _SAMPLES.popitem(last=False)
    return rs


def run_closed_loop(stage: VirtualStage, ctrl, rs: ReferenceSamples, x_true: np.ndarray | None = None):
    """Run a controller against the virtual stage over a sampled reference.

    Both are used from their current state (call ``reset()`` first for a
    fresh run).  Noise comes from the stage's generator.  ``x_true``, if
    given (shape (K,)), receives the true position in sensor V at each reading.

    Returns
    -------
    x_v, u_v, u_applied_v : ndarray, shape (K,)
        ADC readings (sensor V), controller outputs and amplifier inputs (V).
    parts : ndarray, shape (6, K)
        The controller parts in :data:`~piezoctl.controllers.law.PARTS` order.
    done : int
        Samples completed; less than K if the loop diverged.
    """
    n = rs.x_d.size
    # Not zeroed first: the loop writes every sample it completes (only a diverged run's tail is cleared).
    x, u, ua = np.empty(n), np.empty(n), np.empty(n)
    parts = np.empty((len(PARTS), n))
    xt = np.empty(n) if x_true is None else x_true
    done = _fused(stage, ctrl, rs, x, u, ua, parts, xt)
    if done < n:
        for a in (x, u, ua, parts.T) + ((xt,) if x_true is None else ()):
            a[done:] = 0.0
    return x, u, ua, parts, done


def _fused(stage: VirtualStage, ctrl, rs: ReferenceSamples, x, u, ua, parts, xt) -> int:
    """The fused loop over ``rs`` into the given output arrays; advances the stage's clock; samples done."""
    h = stage.physics.hysteresis
    noise = stage.noise(rs.x_d.size, shared=True)  # only read by the loop: no copy of a kept draw
    done = int(closed_loop(ctrl.kernel_id, stage.params, h.weights, h.thresholds_v, stage.xv, stage.play, noise,
                           ctrl.params, ctrl.state, ctrl.memory, ctrl.table,
                           rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad, x, u, ua, parts, xt))
    stage.k += done
    return done


@dataclass(frozen=True)
class _Run:
    """One run set up: its sampled reference, stage and controller (see :func:`_set_up`)."""

    n: int
    dt_s: float
    gains: GainSet
    ref: PeriodicReference
    rs: ReferenceSamples
    stage: VirtualStage
    ctrl: Any  # a controller with the fused loop's fields (kernel_id, params, state, memory, table)


def _set_up(cfg: Config, controller: str, omega_rad_s: float, hysteresis: StaticHysteresis | None,
            duration_s: float | None) -> _Run:
    """Check a run's request and build what it runs on (raises ConfigError as run_tracking says)."""
    gains = gain_set(cfg, controller)
    duration = cfg.reference.duration_s if duration_s is None else float(duration_s)
    if not duration > 0:
        raise ConfigError(f"duration = {duration} s must be > 0 s")
    check_run_size(cfg, duration)  # refuse, with the estimate, before allocating
    dt = cfg.dt_s
    ref = PeriodicReference.from_config(cfg.reference, omega_rad_s)
    ref.check_travel(cfg.stage.travel_um)
    n = int(round(duration / dt))
    rs = sampled_reference(cfg.reference, ref, n, dt)
    stage = VirtualStage(build_stage_physics(cfg.stage, dt), seed=cfg.stage.seed)
    ctrl = make_controller(gains, cfg.model, dt, ref.period_s, hysteresis, cfg.stage.amplifier_input_v)
    return _Run(n, dt, gains, ref, rs, stage, ctrl)


def _check_done(run: _Run, done: int, controller: str, omega_rad_s: float) -> None:
    if done < run.n:
        raise SimulationError(
            f"{controller} at {omega_rad_s:g} rad/s diverged at t = {done * run.dt_s:.4f} s "
            f"(sample {done} of {run.n}); check the gain set"
        )


def run_tracking(
    cfg: Config,
    controller: str,
    omega_rad_s: float,
    hysteresis: StaticHysteresis | None,
    duration_s: float | None = None,
) -> TrackingResult:
    """Run one closed-loop tracking experiment on the virtual stage.

    Parameters
    ----------
    cfg : Config
        Validated configuration.
    controller : str
        Name of a gain set in ``cfg.gains``.
    omega_rad_s : float
        Reference angular velocity, rad/s.
    hysteresis : StaticHysteresis or None
        Calibrated static hysteresis for the feedforward (None: no feedforward).
    duration_s : float, optional
        Overrides ``cfg.reference.duration_s``.

    Returns
    -------
    TrackingResult

    Raises
    ------
    ConfigError
        Unknown controller, or a reference outside the stage's travel.
    SimulationError
        The loop diverged.
    """
    run = _set_up(cfg, controller, omega_rad_s, hysteresis, duration_s)
    n, dt, rs, ctrl = run.n, run.dt_s, run.rs, run.ctrl
    x_true = np.empty(n)
    x, u, ua, parts, done = run_closed_loop(run.stage, ctrl, rs, x_true)
    _check_done(run, done, controller, omega_rad_s)
    x_um = x * UM_PER_V
    xd_um = rs.x_d * UM_PER_V
    e_um = x_um - xd_um
    xt_um = x_true * UM_PER_V
    traces = {"t": rs.t_s.copy(), "x_d": xd_um, "x": x_um, "e": e_um, "x_true": xt_um, "u": u, "u_applied": ua}
    for name in ctrl.part_names:
        traces[name] = parts[PARTS.index(name)]
    g = run.gains
    attrs = {
        "controller": controller,
        "omega_rad_s": float(omega_rad_s),
        "duration_s": n * dt,
        "dt_s": dt,
        "period_s": run.ref.period_s,
        "learning_law": g.learning_law if controller == "proposed" else "none",
        "stage_seed": cfg.stage.seed,
        "feedforward": "none" if hysteresis is None else str(hysteresis.meta.get("key", "calibrated")),
    }
    metrics = TrackingMetrics.compute(e_um, u, run.ref.period_s / dt, e_true_um=xt_um - xd_um)
    return TrackingResult(controller, float(omega_rad_s), traces, metrics, attrs)


@dataclass(frozen=True)
class TrackingSummary:
    """What a run that keeps no traces reports: its metrics and how long u sat at a rail.

    Attributes
    ----------
    metrics : TrackingMetrics
    rail_frac : float
        Fraction of the samples with u at or beyond ``rails_v`` (see :func:`run_summary`).
    """

    metrics: TrackingMetrics
    rail_frac: float


class _Workspace(threading.local):
    """Per-thread arrays of a summary run, kept for the next run of the same length."""

    n = -1
    arrays: tuple = ()

    def get(self, n: int) -> tuple:
        if n != self.n:
            self.arrays = (np.empty(n), np.empty(n), np.empty(n), np.empty((len(PARTS), n)), np.empty(n),
                           np.empty(n), np.empty(n), np.empty(n))
            self.n = n
        return self.arrays


_WORKSPACE = _Workspace()


def run_summary(cfg: Config, controller: str, omega_rad_s: float, hysteresis: StaticHysteresis | None,
                duration_s: float | None = None,
                rails_v: tuple[float, float] = (-np.inf, np.inf)) -> TrackingSummary:
    """:func:`run_tracking` for a run whose traces are not kept: the same metrics, bit for bit.

    The loop writes into arrays this thread keeps from run to run, and the
    metrics are computed in place: a sweep's thousands of runs allocate no new
    trace arrays (each fresh array costs a page fault per 4 KiB on first touch,
    a measurable share of a 5-s run).

    Parameters
    ----------
    cfg, controller, omega_rad_s, hysteresis, duration_s
        As for :func:`run_tracking`.
    rails_v : tuple of float
        u at or beyond these (V) counts in :attr:`TrackingSummary.rail_frac`.

    Raises
    ------
    ConfigError, SimulationError
        As :func:`run_tracking`.
    """
    run = _set_up(cfg, controller, omega_rad_s, hysteresis, duration_s)
    n, rs, ctrl, stage = run.n, run.rs, run.ctrl, run.stage
    x, u, ua, parts, xt, e, et, tmp = _WORKSPACE.get(n)
    _check_done(run, _fused(stage, ctrl, rs, x, u, ua, parts, xt), controller, omega_rad_s)
    # The arithmetic of run_tracking, in place: e = x·UM - x_d·UM, e_true = x_true·UM - x_d·UM (µm).
    np.multiply(rs.x_d, UM_PER_V, out=tmp)
    np.subtract(np.multiply(x, UM_PER_V, out=e), tmp, out=e)
    np.subtract(np.multiply(xt, UM_PER_V, out=et), tmp, out=et)
    metrics = TrackingMetrics.compute(e, u, run.ref.period_s / run.dt_s, e_true_um=et, scratch=(tmp, x))
    lo, hi = rails_v
    return TrackingSummary(metrics, float(np.count_nonzero((u <= lo) | (u >= hi))) / max(1, u.size))
