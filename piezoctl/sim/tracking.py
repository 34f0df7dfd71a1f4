"""Closed-loop tracking runs on the virtual stage.

:func:`run_tracking` computes; it returns a :class:`TrackingResult` and
writes nothing.  Writing traces is :mod:`piezoctl.io.traces`' job, printing
the CLI's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezoctl.config.budget import check_run_size
from piezoctl.config.loader import gain_set
from piezoctl.config.schema import Config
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
                e_true_um: np.ndarray | None = None) -> TrackingMetrics:
        """Statistics of the error ``e_um`` (µm, on the reading), the input ``u_v`` (V) and,
        where known, the true error ``e_true_um`` (µm, true position − x_d), all shape (K,)."""
        n_last = max(1, min(e_um.size, int(round(period_samples))))
        ae = np.abs(e_um)
        at = None if e_true_um is None else np.abs(e_true_um)
        return cls(
            mae_um=float(ae.mean()),
            rmse_um=float(np.sqrt(np.mean(e_um**2))),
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
    h = stage.physics.hysteresis
    x, u, ua = np.zeros(n), np.zeros(n), np.zeros(n)
    parts = np.zeros((len(PARTS), n))
    xt = np.zeros(n) if x_true is None else x_true
    done = closed_loop(ctrl.kernel_id, stage.params, h.weights, h.thresholds_v, stage.xv, stage.play, stage.noise(n),
                       ctrl.params, ctrl.state, ctrl.memory, ctrl.table,
                       rs.x_d, rs.dx_d, rs.ddx_d, rs.phase_rad, x, u, ua, parts, xt)
    stage.k += done
    return x, u, ua, parts, int(done)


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
    gains = gain_set(cfg, controller)
    duration = cfg.reference.duration_s if duration_s is None else float(duration_s)
    if not duration > 0:
        raise ConfigError(f"duration = {duration} s must be > 0 s")
    check_run_size(cfg, duration)  # refuse, with the estimate, before allocating
    dt = cfg.dt_s
    ref = PeriodicReference.from_config(cfg.reference, omega_rad_s)
    ref.check_travel(cfg.stage.travel_um)
    n = int(round(duration / dt))
    rs = ref.sample(n, dt)

    stage = VirtualStage(build_stage_physics(cfg.stage, dt), seed=cfg.stage.seed)
    ctrl = make_controller(gains, cfg.model, dt, ref.period_s, hysteresis, cfg.stage.amplifier_input_v)
    x_true = np.zeros(n)
    x, u, ua, parts, done = run_closed_loop(stage, ctrl, rs, x_true)
    if done < n:
        raise SimulationError(
            f"{controller} at {omega_rad_s:g} rad/s diverged at t = {done * dt:.4f} s "
            f"(sample {done} of {n}); check the gain set"
        )
    x_um = x * UM_PER_V
    xd_um = rs.x_d * UM_PER_V
    e_um = x_um - xd_um
    xt_um = x_true * UM_PER_V
    traces = {"t": rs.t_s, "x_d": xd_um, "x": x_um, "e": e_um, "x_true": xt_um, "u": u, "u_applied": ua}
    for name in ctrl.part_names:
        traces[name] = parts[PARTS.index(name)]
    g = gains
    attrs = {
        "controller": controller,
        "omega_rad_s": float(omega_rad_s),
        "duration_s": n * dt,
        "dt_s": dt,
        "period_s": ref.period_s,
        "learning_law": g.learning_law if controller == "proposed" else "none",
        "stage_seed": cfg.stage.seed,
        "feedforward": "none" if hysteresis is None else str(hysteresis.meta.get("key", "calibrated")),
    }
    metrics = TrackingMetrics.compute(e_um, u, ref.period_s / dt, e_true_um=xt_um - xd_um)
    return TrackingResult(controller, float(omega_rad_s), traces, metrics, attrs)
