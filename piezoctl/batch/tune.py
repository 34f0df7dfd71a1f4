"""Gain tuning: search a gain set's space for the lowest MAE on the virtual stage.

The search is scipy's differential evolution over the logarithms of the
gains (they span decades), minimising the mean MAE over the config's ω
values.  A candidate that fails :func:`~piezoctl.experiment.check.check_gain_set`
(spectral radius ≥ 1 on the nominal model or on the stage's plant), needs u
beyond the amplifier envelope, or diverges is given a penalty instead of a
MAE, so the result passes ``check`` by construction.  Evaluations go through
any ``map``-like callable — a local process pool or a Dask client — which
differential evolution accepts as ``workers``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import differential_evolution

from piezoctl.config.loader import gain_set
from piezoctl.config.schema import Config, GainSet
from piezoctl.errors import ConfigError, PiezoctlError
from piezoctl.experiment.check import check_gain_set
from piezoctl.models.static import StaticHysteresis
from piezoctl.sim.tracking import run_tracking

#: Tuned parameters and their search bounds per controller (GainSet field, lo, hi), searched in log10.
SPACES: dict[str, tuple[tuple[str, float, float], ...]] = {
    "emk": (("lam", 10.0, 3000.0), ("alpha", 300.0, 30000.0)),
    "observer": (("lam", 10.0, 3000.0), ("alpha", 300.0, 30000.0), ("k1", 30.0, 10000.0)),
    "proposed": (("lam", 10.0, 3000.0), ("alpha", 300.0, 30000.0), ("k1", 30.0, 10000.0),
                 ("kp", 300.0, 100000.0), ("kq", 1.0, 100.0)),
    "pid": (("tau_c_s", 1.0e-4, 1.0e-2), ("d_filter_ratio", 2.0, 50.0)),
}
#: Objective value of a candidate that is unstable, leaves the envelope or diverges, µm.
PENALTY_UM = 1.0e3


@dataclass(frozen=True)
class Objective:
    """Mean MAE (µm) over ω of a gain set given by its log10 parameters; picklable for workers.

    Attributes
    ----------
    cfg : Config
    base : GainSet
        The gain set whose fields ``names`` are replaced.
    names : tuple of str
        GainSet fields searched.
    table : StaticHysteresis or None
        Feedforward table shared by all evaluations.
    omegas : tuple of float
        Angular velocities, rad/s.
    duration_s : float
        Run length, s.
    """

    cfg: Config
    base: GainSet
    names: tuple[str, ...]
    table: StaticHysteresis | None
    omegas: tuple[float, ...]
    duration_s: float

    def gains(self, log_x: Iterable[float]) -> GainSet:
        """The gain set at log10 parameters ``log_x``."""
        values: dict[str, Any] = {n: float(10.0 ** v) for n, v in zip(self.names, log_x, strict=True)}
        return dataclasses.replace(self.base, **values)

    def evaluate(self, gains: GainSet) -> tuple[float, list[float], str]:
        """(objective µm, MAE per ω µm, reason it was penalised or '')."""
        cfg = dataclasses.replace(self.cfg, gains={**self.cfg.gains, gains.controller: gains})
        chk = check_gain_set(cfg, gains.controller)
        if not chk.ok:
            radius = max(chk.spectral_radius, chk.spectral_radius_true_plant)
            return PENALTY_UM, [], f"unstable (spectral radius {radius:.4f})"
        lo, hi = cfg.stage.amplifier_input_v
        maes: list[float] = []
        for w in self.omegas:
            try:
                m = run_tracking(cfg, gains.controller, w, self.table, self.duration_s).metrics
            except PiezoctlError as exc:
                return PENALTY_UM, maes, str(exc)
            if not (lo < m.u_min_v and m.u_max_v < hi):
                return PENALTY_UM, maes, f"u leaves the amplifier input at {w:g} rad/s"
            maes.append(m.mae_um)
        return float(np.mean(maes)), maes, ""

    def __call__(self, log_x) -> float:
        value = self.evaluate(self.gains(log_x))[0]
        return value if math.isfinite(value) else PENALTY_UM


@dataclass
class TuneResult:
    """Outcome of :func:`tune`.

    Attributes
    ----------
    controller : str
    before, after : GainSet
        The config's gain set and the tuned one.
    mae_before_um, mae_after_um : list of float
        MAE per ω (µm) of each.
    omegas : tuple of float
    evaluations : int
        Objective evaluations spent (each runs one tracking run per ω).
    """

    controller: str
    before: GainSet
    after: GainSet
    mae_before_um: list[float]
    mae_after_um: list[float]
    omegas: tuple[float, ...]
    evaluations: int


def tune(cfg: Config, controller: str, table: StaticHysteresis | None, *, budget: int = 300,
         omegas: Iterable[float] | None = None, duration_s: float | None = None, seed: int = 0,
         workers: Callable | int = 1) -> TuneResult:
    """Search ``controller``'s gains for the lowest mean MAE over ω.

    Parameters
    ----------
    cfg : Config
    controller : str
        emk, observer, proposed or pid.
    table : StaticHysteresis or None
        Feedforward table (from calibration).
    budget : int
        Objective evaluations to spend, roughly (≥ 20).
    omegas : iterable of float, optional
        Default: the config's.
    duration_s : float, optional
        Run length; default the config's.
    seed : int
        Seed of the search (the runs themselves are deterministic).
    workers : int or map-like callable
        Passed to :func:`scipy.optimize.differential_evolution`: 1 (serial) or
        e.g. ``executor.map``.

    Returns
    -------
    TuneResult
        ``after`` is the config's gain set if nothing better was found.
    """
    if controller not in SPACES:
        raise ConfigError(f"--controller = {controller!r} cannot be tuned; allowed: {', '.join(SPACES)}")
    if budget < 20:
        raise ConfigError(f"--budget = {budget} runs too small; allowed: budget >= 20")
    base = gain_set(cfg, controller)
    space = SPACES[controller]
    names = tuple(n for n, _, _ in space)
    omegas = tuple(cfg.reference.omega_rad_s if omegas is None else omegas)
    duration = cfg.reference.duration_s if duration_s is None else float(duration_s)
    objective = Objective(cfg, base, names, table, omegas, duration)
    bounds = [(math.log10(lo), math.log10(hi)) for _, lo, hi in space]
    popsize = max(5, min(15, budget // (10 * len(names)) or 5))
    per_gen = popsize * len(names)
    maxiter = max(1, budget // per_gen - 1)
    start = np.array([math.log10(min(max(getattr(base, n), 10 ** b[0]), 10 ** b[1]))
                      for n, b in zip(names, bounds, strict=True)])
    # Evaluate the starting set here first: it compiles the kernels before a forked pool copies us.
    before_val, before_maes, _ = objective.evaluate(base)
    res = differential_evolution(objective, bounds, maxiter=maxiter, popsize=popsize, seed=seed, x0=start,
                                 tol=1e-3, polish=False, updating="deferred", workers=workers)
    after = objective.gains(res.x)
    after_val, after_maes, _ = objective.evaluate(after)
    if not after_val < before_val:
        after, after_maes = base, before_maes
    return TuneResult(controller, base, after, before_maes, after_maes, omegas, int(res.nfev))
