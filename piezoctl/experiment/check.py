"""Pre-flight checks of a config: is each gain set stable, can the reference be driven?

Before a simulation or a hardware session, :func:`check_config` evaluates a
config without running anything:

* for each gain set, at the config's ΔT, the spectral radius of the linearised
  per-sample closed loop (learning memory's delayed term held, its gain on r
  included; :func:`piezoctl.controllers.analysis.spectral_radius`) on the
  nominal model and on the stage's true plant, and the steady error to the
  stage's constant drift;
* for each ω of the reference, the amplifier input the nominal model's
  inverse needs, against the amplifier's input range.

It computes and returns dataclasses; printing them is the CLI's job.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from piezoctl.config.loader import gain_set
from piezoctl.config.schema import Config
from piezoctl.controllers.analysis import spectral_radius, steady_drift_error_v
from piezoctl.reference import PeriodicReference
from piezoctl.units import UM_PER_V

#: Samples per reference period at least, for the envelope (finer than ΔT at high ω).
ENVELOPE_SAMPLES_PER_PERIOD = 2000


@dataclass(frozen=True)
class GainCheck:
    """Linear stability and drift rejection of one gain set at the config's ΔT.

    Attributes
    ----------
    controller : str
        Name of the gain set.
    spectral_radius : float
        Spectral radius of the per-sample closed loop on the nominal model,
        dimensionless; the loop is stable iff it is below 1.
    spectral_radius_true_plant : float
        The same, with the loop closed around the stage's true plant
        (``cfg.stage.model``).
    stable : bool
        ``spectral_radius < 1``.
    margin : float
        ``1 - spectral_radius``; negative when unstable.
    steady_drift_error_um : float
        Steady tracking error to the stage's constant drift offset, µm, on the
        stage's plant; NaN when the loop on that plant is unstable (no steady
        state).
    """

    controller: str
    spectral_radius: float
    spectral_radius_true_plant: float
    stable: bool
    margin: float
    steady_drift_error_um: float

    @property
    def stable_true_plant(self) -> bool:
        """Whether the loop around the stage's true plant is stable too."""
        return self.spectral_radius_true_plant < 1.0

    @property
    def ok(self) -> bool:
        """Stable on the nominal model and on the stage's plant."""
        return self.stable and self.stable_true_plant


@dataclass(frozen=True)
class EnvelopeCheck:
    """The amplifier input one reference needs, against the amplifier's range.

    ``u(t) = (ẍ_d + a1 ẋ_d + a2 x_d - d0) / b`` on the nominal model (sensor V
    units), with d0 the drift offset, over one period; without the hysteresis
    feedforward, which needs a calibration.

    Attributes
    ----------
    omega_rad_s : float
        Reference angular velocity, rad/s.
    u_min_v, u_max_v : float
        Range of u over one period, V.
    headroom_v : float
        Smallest distance from that range to the ends of the amplifier's input
        range, V; negative when u leaves it (the reference cannot be reached).
    ok : bool
        ``headroom_v >= 0``.
    """

    omega_rad_s: float
    u_min_v: float
    u_max_v: float
    headroom_v: float
    ok: bool


@dataclass(frozen=True)
class CheckReport:
    """Everything :func:`check_config` found.

    Attributes
    ----------
    dt_s : float
        Sampling period the gain sets were evaluated at, s.
    drift_v_s2 : float
        Constant drift offset used, sensor V/s^2.
    amplifier_input_v : tuple of float
        The amplifier's input range, V.
    gains : tuple of GainCheck
        One per checked gain set, in config order.
    envelope : tuple of EnvelopeCheck
        One per ω of the reference.
    """

    dt_s: float
    drift_v_s2: float
    amplifier_input_v: tuple[float, float]
    gains: tuple[GainCheck, ...]
    envelope: tuple[EnvelopeCheck, ...]

    @property
    def ok(self) -> bool:
        """Every checked gain set is stable and every ω fits the amplifier."""
        return all(g.ok for g in self.gains) and all(e.ok for e in self.envelope)


def check_gain_set(cfg: Config, controller: str) -> GainCheck:
    """Stability margins and steady drift error of one gain set at ``cfg.dt_s``.

    Parameters
    ----------
    cfg : Config
        Validated configuration.
    controller : str
        Name of a gain set in ``cfg.gains`` (or ``pid``, see :func:`piezoctl.config.gain_set`).

    Returns
    -------
    GainCheck

    Raises
    ------
    ConfigError
        The config has no such gain set.
    """
    g, dt, plant = gain_set(cfg, controller), cfg.dt_s, cfg.stage.model
    rho = spectral_radius(g, cfg.model, dt)
    rho_true = spectral_radius(g, cfg.model, dt, plant=plant)
    if rho_true < 1.0:
        e_um = steady_drift_error_v(g, cfg.model, dt, cfg.stage.drift.offset, plant=plant) * UM_PER_V
    else:
        e_um = math.nan
    return GainCheck(controller, rho, rho_true, rho < 1.0, 1.0 - rho, float(e_um))


def reference_input_v(cfg: Config, omega_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The nominal-model inverse of the reference over one period.

    Parameters
    ----------
    cfg : Config
        Validated configuration (reference, nominal model, drift offset).
    omega_rad_s : float
        Reference angular velocity, rad/s.

    Returns
    -------
    t_s : ndarray, shape (K,)
        Times over one period, s (step ``min(ΔT, T/2000)``).
    u_v : ndarray, shape (K,)
        ``(ẍ_d + a1 ẋ_d + a2 x_d - d0) / b``, amplifier-input V, without the
        hysteresis feedforward.
    """
    ref = PeriodicReference.from_config(cfg.reference, omega_rad_s)
    h = min(cfg.dt_s, ref.period_s / ENVELOPE_SAMPLES_PER_PERIOD)
    rs = ref.sample(int(math.ceil(ref.period_s / h)) + 1, h)
    m = cfg.model
    u = (rs.ddx_d + m.a1 * rs.dx_d + m.a2 * rs.x_d - cfg.stage.drift.offset) / m.b
    return rs.t_s, u


def check_envelope(cfg: Config, omega_rad_s: float) -> EnvelopeCheck:
    """Whether the reference at one ω fits the amplifier's input range.

    Parameters
    ----------
    cfg : Config
        Validated configuration.
    omega_rad_s : float
        Reference angular velocity, rad/s.

    Returns
    -------
    EnvelopeCheck
    """
    _, u = reference_input_v(cfg, omega_rad_s)
    lo, hi = cfg.stage.amplifier_input_v
    u_min, u_max = float(u.min()), float(u.max())
    headroom = min(u_min - lo, hi - u_max)
    return EnvelopeCheck(float(omega_rad_s), u_min, u_max, headroom, headroom >= 0.0)


def check_config(cfg: Config, controllers: Iterable[str] | None = None) -> CheckReport:
    """Check a config's gain sets and reference before anything runs.

    Parameters
    ----------
    cfg : Config
        Validated configuration.
    controllers : iterable of str, optional
        Gain sets to check (default: all of ``cfg.gains``, in config order).
        The envelope does not depend on them: it is checked for every ω.

    Returns
    -------
    CheckReport

    Raises
    ------
    ConfigError
        A named gain set is not in the config.
    """
    names = list(cfg.gains) if controllers is None else list(controllers)
    for name in names:
        gain_set(cfg, name)  # refuse an unknown set before computing anything
    return CheckReport(
        dt_s=cfg.dt_s,
        drift_v_s2=cfg.stage.drift.offset,
        amplifier_input_v=tuple(cfg.stage.amplifier_input_v),
        gains=tuple(check_gain_set(cfg, n) for n in names),
        envelope=tuple(check_envelope(cfg, w) for w in cfg.reference.omega_rad_s),
    )
