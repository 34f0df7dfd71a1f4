"""Pre-flight checks of a config: is each gain set stable, can the reference be driven?

Before a simulation or a hardware session, :func:`check_config` evaluates a
config without running anything:

* for each gain set, at the config's ΔT, the spectral radius of the linearised
  per-sample closed loop (learning memory's delayed term held, its gain on r
  included; :func:`piezoctl.controllers.analysis.spectral_radius`) on the
  nominal model and on the stage's true plant, and the steady error to the
  stage's constant drift;
* the same radius on the stage's plant with its small-signal gain: the
  virtual stage's hysteresis passes only its linear weight w0 to a signal
  that does not move the play operators, so near the turning points (and in
  ``identify``'s 0.1 V sweep) the stage's b is w0·b, not b;
* for the proposed set, the largest learning gain on r within one sample
  (κ_p·kq) the per-sample loop tolerates on each of those plants, against its own;
* for the proposed set at each ω, the period-to-period (lifted) analysis of
  the learning memory (:func:`piezoctl.controllers.analysis.period_growth`):
  its growth factor per period over frequency, with and without a Q-filter.
  A set can be stable per sample and still let the memory grow slowly, period
  by period (a whole-sample period without a Q-filter);
* for each ω of the reference, the amplifier input the nominal model's
  inverse needs, against the amplifier's input range.

It computes and returns dataclasses; printing them is the CLI's job.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from piezoctl.config.loader import gain_set
from piezoctl.config.schema import Config, ModelParams
from piezoctl.controllers.analysis import literal_gain_bound, period_growth, spectral_radius, steady_drift_error_v
from piezoctl.models.stage import build_stage_physics
from piezoctl.reference import PeriodicReference
from piezoctl.units import UM_PER_V

#: Samples per reference period at least, for the envelope (finer than ΔT at high ω).
ENVELOPE_SAMPLES_PER_PERIOD = 2000
#: The Q-filter cut-off recommended for long sessions (README, "Long sessions"), Hz.
RECOMMENDED_Q_FILTER_HZ = 500.0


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
    spectral_radius_small_signal : float
        The radius on the stage's plant with its small-signal gain w0·b
        (``b_small``); equal to ``spectral_radius_true_plant`` on a stage
        without hysteresis.
    b_small : float
        The stage's small-signal b = w0·b, sensor V/s² per V.
    kpkq : float
        ``proposed`` only (else NaN): the learning's gain on r within one
        sample, κ_p·kq (κ_p = kp, or kp·ΔT for ``learning_law: continuous``).
    kpkq_bound : tuple of float
        ``proposed`` only (else empty): the largest κ_p·kq with a stable
        per-sample loop on the nominal model, the stage's plant, and the stage's
        plant with b_small.
    """

    controller: str
    spectral_radius: float
    spectral_radius_true_plant: float
    stable: bool
    margin: float
    steady_drift_error_um: float
    spectral_radius_small_signal: float = math.nan
    b_small: float = math.nan
    kpkq: float = math.nan
    kpkq_bound: tuple[float, ...] = ()

    @property
    def stable_true_plant(self) -> bool:
        """Whether the loop around the stage's true plant is stable too (large- and small-signal b)."""
        small = self.spectral_radius_small_signal
        return self.spectral_radius_true_plant < 1.0 and (math.isnan(small) or small < 1.0)

    @property
    def ok(self) -> bool:
        """Stable on the nominal model and on the stage's plant."""
        return self.stable and self.stable_true_plant


@dataclass(frozen=True)
class LearningCheck:
    """The learning memory of the proposed set at one ω, period to period.

    Attributes
    ----------
    controller : str
        Name of the gain set.
    omega_rad_s : float
        Reference angular velocity, rad/s.
    period_samples : float
        Reference period T/ΔT; a whole number makes the memory a pure delay.
    q_filter_hz : float
        The gain set's Q-filter cut-off, Hz (0: none).
    growth : float
        Largest growth factor per period of any component of the memory, over
        frequency and over the nominal model, the stage's plant and the
        stage's plant with b_small, with the gain set as configured.
    growth_hz : float
        Where that largest factor occurs, Hz.
    growth_plant : str
        On which plant: ``nominal model``, ``stage's plant`` or ``stage's
        plant, small-signal b``.
    other_q_filter_hz : float
        The alternative: :data:`RECOMMENDED_Q_FILTER_HZ` when the set has no
        Q-filter, else 0 (none).
    other_growth : float
        The largest growth factor with that alternative.
    dt_s : float
        Sampling period, s.
    """

    controller: str
    omega_rad_s: float
    period_samples: float
    q_filter_hz: float
    growth: float
    growth_hz: float
    growth_plant: str
    other_q_filter_hz: float
    other_growth: float
    dt_s: float = 1.0e-4

    @property
    def fix(self) -> str:
        """What to change so that the memory stops growing."""
        if self.q_filter_hz == 0.0:
            return f"q_filter_hz: {self.other_q_filter_hz:g} in the gain set"
        return f"a lower q_filter_hz than {self.q_filter_hz:g}"

    @property
    def divergent(self) -> bool:
        """Whether the memory grows from period to period (slowly: the per-sample loop may be stable)."""
        return self.growth > 1.0 + 1e-9

    @property
    def ok(self) -> bool:
        """The memory does not grow."""
        return not self.divergent

    @property
    def whole_sample_period(self) -> bool:
        """Whether T is a whole number of samples (the memory's interpolation is then a pure delay)."""
        return abs(self.period_samples - round(self.period_samples)) < 1e-6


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
    learning : tuple of LearningCheck
        One per ω for each checked set with learning (``proposed``) whose
        per-sample loop is stable.
    """

    dt_s: float
    drift_v_s2: float
    amplifier_input_v: tuple[float, float]
    gains: tuple[GainCheck, ...]
    envelope: tuple[EnvelopeCheck, ...]
    learning: tuple[LearningCheck, ...] = ()

    @property
    def ok(self) -> bool:
        """Every checked gain set is stable, per sample and per period, and every ω fits the amplifier."""
        return (all(g.ok for g in self.gains) and all(e.ok for e in self.envelope)
                and all(c.ok for c in self.learning))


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
    small = small_signal_plant(cfg)
    rho = spectral_radius(g, cfg.model, dt)
    rho_true = spectral_radius(g, cfg.model, dt, plant=plant)
    rho_small = spectral_radius(g, cfg.model, dt, plant=small) if small.b != plant.b else rho_true
    if rho_true < 1.0:
        e_um = steady_drift_error_v(g, cfg.model, dt, cfg.stage.drift.offset, plant=plant) * UM_PER_V
    else:
        e_um = math.nan
    kpkq, bounds = math.nan, tuple[float, ...]()
    if g.controller == "proposed":
        kpkq = (g.kp * dt if g.learning_law == "continuous" else g.kp) * g.kq
        bounds = tuple(literal_gain_bound(g, cfg.model, dt, p) for p in (None, plant, small))
    return GainCheck(controller, rho, rho_true, rho < 1.0, 1.0 - rho, float(e_um), rho_small, small.b,
                     kpkq, bounds)


def small_signal_plant(cfg: Config) -> ModelParams:
    """The stage's plant as a small signal sees it: b·w0, w0 the hysteresis's linear weight."""
    w0 = build_stage_physics(cfg.stage, cfg.dt_s, drift=False, noise=False).hysteresis.w0
    return replace(cfg.stage.model, b=cfg.stage.model.b * w0)


def check_learning(cfg: Config, controller: str, omega_rad_s: float) -> LearningCheck:
    """The period-to-period growth of a learning gain set's memory at one ω.

    Parameters
    ----------
    cfg : Config
        Validated configuration.
    controller : str
        A gain set with learning (``proposed``).
    omega_rad_s : float
        Reference angular velocity, rad/s (sets the period the memory delays by).

    Returns
    -------
    LearningCheck
    """
    g, dt = gain_set(cfg, controller), cfg.dt_s
    period_s = PeriodicReference.from_config(cfg.reference, omega_rad_s).period_s
    plants = {"nominal model": None, "stage's plant": cfg.stage.model,
              "stage's plant, small-signal b": small_signal_plant(cfg)}
    other_q = RECOMMENDED_Q_FILTER_HZ if g.q_filter_hz == 0.0 else 0.0
    growths = {name: period_growth(g, cfg.model, dt, period_s, plant) for name, plant in plants.items()}
    name = max(growths, key=lambda k: growths[k].peak)
    pg = growths[name]
    worst_other = max(period_growth(g, cfg.model, dt, period_s, plant, other_q).peak for plant in plants.values())
    return LearningCheck(controller, float(omega_rad_s), pg.period_samples, g.q_filter_hz, pg.peak,
                         pg.peak_hz, name, other_q, worst_other, dt)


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
    gains = tuple(check_gain_set(cfg, n) for n in names)
    learning = tuple(check_learning(cfg, g.controller, w) for g in gains
                     if gain_set(cfg, g.controller).controller == "proposed" and g.ok
                     for w in cfg.reference.omega_rad_s)
    return CheckReport(
        dt_s=cfg.dt_s,
        drift_v_s2=cfg.stage.drift.offset,
        amplifier_input_v=(cfg.stage.amplifier_input_v[0], cfg.stage.amplifier_input_v[1]),
        gains=gains,
        envelope=tuple(check_envelope(cfg, w) for w in cfg.reference.omega_rad_s),
        learning=learning,
    )
