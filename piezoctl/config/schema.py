"""Typed configuration objects: every config field, declared once.

These frozen dataclasses are what the rest of piezoctl consumes, and each
field's annotation is also its rule: :mod:`piezoctl.config.fields` types carry
the bounds, choices and shapes, pydantic validates a YAML file against them
(:func:`piezoctl.config.load_config`), ``piezoctl schema`` prints their JSON
Schema and :func:`piezoctl.config.dump_config` writes them back.  The allowed
keys of a section are its fields (``lambda`` is the YAML name of ``lam``);
a default is the value an omitted key takes (the sections of one command each,
``device``, ``identification`` and ``compare``, are in :mod:`piezoctl.config.commands`
and re-exported here).  Defaults reproduce the paper's
set-up (Section 5 and 6.1), so a config may omit whole sections (``stage:``,
``calibration:``) and get the embedded virtual stage.

The bounds are what is physically and numerically meaningful for a 90 µm
stage sampled at 1 Hz..1 MHz, so that no accepted value can overflow a
computation or ask for an absurd allocation (what a run will allocate is
checked as a whole by :func:`piezoctl.config.budget.check_run_size`).

Units are part of every field name or docstring: positions the user writes are
in µm, voltages in V, times in s, angular velocities in rad/s.  Model
coefficients are in sensor-volt units (1 V = 10 µm, eq 4).
"""

# No `from __future__ import annotations`: the annotations are the rules, evaluated once here
# rather than from strings each time pydantic or the dump reads them.
from dataclasses import dataclass, field
from typing import Annotated, Any

from pydantic import Field

from piezoctl.config.commands import (  # noqa: F401  (part of this module's API)
    COMPARE_EXECUTORS,
    DEVICE_AREFS,
    CompareConfig,
    DeviceConfig,
    IdentificationConfig,
)
from piezoctl.config.fields import (
    Bits,
    Boolean,
    Feedforward,
    FileRef,
    Required,
    String,
    Uses,
    choice,
    integer,
    number,
    numbers,
    pair,
)
from piezoctl.config.limits import (  # noqa: F401  (part of this module's API)
    CONTROLLERS,
    DURATION_MAX_S,
    GAIN_MAX,
    OMEGA_MAX,
    STRICT,
    UM_MAX,
    VOLTS,
)
from piezoctl.units import AMPLIFIER_INPUT_V

LEARNING_LAWS = ("continuous", "literal")
REFERENCE_SHAPES = ("sine", "triangle", "file")


@dataclass(frozen=True)
class ModelParams:
    """Second-order model ``x'' + a1 x' + a2 x = b u`` (eq 3-4), sensor volts.

    Attributes
    ----------
    a1 : float
        Damping coefficient, 1/s.
    a2 : float
        Stiffness coefficient, 1/s^2.
    b : float
        Input coefficient, sensor V / (amplifier-input V · s^2).
    source : str or None
        File the model was read from, for provenance.
    """

    __pydantic_config__ = STRICT

    a1: Annotated[float, number(ge=0.0, le=1.0e7), Required()] = 1.65e3
    a2: Annotated[float, number(ge=1.0, le=1.0e12), Required()] = 5.19e5
    b: Annotated[float, number(ge=1.0e-6, le=1.0e15), Required()] = 5.53e5
    source: str | None = field(default=None, metadata={"provenance": True})

    @property
    def static_gain(self) -> float:
        """DC gain ``b / a2`` in sensor V per amplifier-input V."""
        return self.b / self.a2


@dataclass(frozen=True)
class ModelFileInfo:
    """What a model file (the ``model.yaml`` of ``piezoctl identify``) carries besides a1, a2, b.

    Provenance and uncertainty: read and checked, not used by the controllers.
    ``order`` and ``zeros`` must describe eq 4's model (2 poles, no zero).
    """

    __pydantic_config__ = STRICT

    a1_se: Annotated[float, number(ge=0.0)] = 0.0
    a2_se: Annotated[float, number(ge=0.0)] = 0.0
    b_se: Annotated[float, number(ge=0.0)] = 0.0
    delay_s: Annotated[float, number(ge=0.0, le=1.0)] = 0.0
    delay_se_s: Annotated[float, number(ge=0.0)] = 0.0
    order: Annotated[int, integer(ge=1, le=12)] = 2
    zeros: Annotated[int, integer(ge=0, le=11)] = 0
    num: Annotated[tuple[float, ...], numbers()] = (0.0,)
    den: Annotated[tuple[float, ...], numbers()] = (0.0,)
    num_se: Annotated[tuple[float, ...], numbers()] = (0.0,)
    den_se: Annotated[tuple[float, ...], numbers()] = (0.0,)
    fit_percent: Annotated[float, number(le=100.0)] = 0.0
    frf_fit_percent: Annotated[float, number(le=100.0)] = 0.0
    worst_coherence: Annotated[float, number(ge=0.0, le=1.0)] = 0.0
    band_hz: Annotated[tuple[float, float], pair(ge=0.0, le=1.0e6)] = (1.0, 2.0)
    dt_s: Annotated[float, number(gt=0.0, le=1.0)] = 1.0e-4
    data: Any = None
    device: Any = None
    identified_utc: Any = None
    piezoctl_version: Any = None


_GAIN = {"gt": 0.0, "le": GAIN_MAX}
_LAWS = ("emk", "observer", "proposed")


@dataclass(frozen=True)
class GainSet:
    """Control gains of one controller (Table 1).

    ``controller`` names the law: ``emk`` (eq 61) uses lam and alpha;
    ``observer`` (eq 62, 22-23) adds k1; ``proposed`` (eq 17-23, 34-35) adds
    kp, kq, rho and learning_law.  Unused gains are zero.

    Attributes
    ----------
    lam : float
        λ, feedback gain on the filtered error r, 1/s.
    alpha : float
        α, filter gain of r = δe + α e (eq 14), 1/s.
    k1 : float
        Observer gain of eq 22-23, 1/s.
    kp : float
        Learning gain of eq 34.  With ``learning_law='continuous'`` (default)
        it is a continuous-time gain and the update is
        ``f̂_k = Sat_ρ(f̂_{k-N}) - kp·ΔT·r_k``; with ``'literal'`` the paper's
        ``f̂_k = Sat_ρ(f̂_{k-N}) - kp·r_k`` (unstable at ΔT = 1e-4 s for Table 1).
    kq : float
        Learning output gain of eq 17/21, dimensionless.
    rho : float
        Saturation level ρ of eq 35 on the learnt f̂ (not given in the paper;
        any ρ ≥ 1e4 behaves the same over 5 s), sensor V/s.
    learning_law : str
        ``'continuous'`` or ``'literal'``, see ``kp``.
    q_filter_hz : float
        Cut-off (Hz) of a zero-phase low-pass Q-filter applied to the
        learning memory before it is reused, ``f̂_k = Sat_ρ(Q[f̂](t_k - T)) - ...``;
        0 (default) is the paper's law without a filter.
    ki, kd : float
        ``pid`` only: integral (V/(V·s)) and derivative (V·s/V) gains; with
        ``kp`` (V/V) the PID gains.  0 takes the IMC rule's value.
    tau_c_s : float
        ``pid`` only: closed-loop time constant of the IMC tuning rule, s.
    d_filter_ratio : float
        ``pid`` only: N of the derivative filter, Tf = tau_c_s / N.
    notch_hz, notch_q : float
        ``pid`` only: notch on the feedback at notch_hz (0: off), quality Q.
    source : str or None
        File the gain set was read from.
    """

    __pydantic_config__ = STRICT

    controller: str
    lam: Annotated[float, number(**_GAIN), Field(alias="lambda"), Uses(_LAWS, required=_LAWS)] = 0.0
    alpha: Annotated[float, number(**_GAIN), Uses(_LAWS, required=_LAWS)] = 0.0
    k1: Annotated[float, number(**_GAIN), Uses(("observer", "proposed"), required=("observer", "proposed"))] = 0.0
    kp: Annotated[float, number(ge=0.0, le=GAIN_MAX), Uses(("proposed", "pid"), required=("proposed",))] = 0.0
    kq: Annotated[float, number(ge=0.0, le=GAIN_MAX), Uses(("proposed",), required=("proposed",))] = 0.0
    rho: Annotated[float, number(**_GAIN), Uses(("proposed",))] = 1.0e5
    learning_law: Annotated[str, choice(*LEARNING_LAWS), Uses(("proposed",))] = "continuous"
    q_filter_hz: Annotated[float, number(ge=0.0, le=1.0e6), Uses(("proposed",))] = 0.0
    ki: Annotated[float, number(ge=0.0, le=GAIN_MAX), Uses(("pid",))] = 0.0
    kd: Annotated[float, number(ge=0.0, le=GAIN_MAX), Uses(("pid",))] = 0.0
    tau_c_s: Annotated[float, number(gt=0.0, le=10.0), Uses(("pid",))] = 1.0e-3
    d_filter_ratio: Annotated[float, number(gt=0.0, le=1.0e6), Uses(("pid",))] = 10.0
    notch_hz: Annotated[float, number(ge=0.0, le=1.0e6), Uses(("pid",))] = 0.0
    notch_q: Annotated[float, number(gt=0.0, le=1.0e6), Uses(("pid",))] = 1.0
    source: str | None = field(default=None, metadata={"provenance": True})


def default_gains() -> dict[str, GainSet]:
    """The three gain sets of Table 1, used when a config has no ``gains:``.

    Returns
    -------
    dict of str to GainSet
        ``emk``, ``observer`` and ``proposed``.
    """
    return {
        "emk": GainSet("emk", lam=90.0, alpha=4130.0),
        "observer": GainSet("observer", lam=90.0, alpha=4130.0, k1=530.0),
        "proposed": GainSet("proposed", lam=90.0, alpha=4130.0, k1=530.0, kp=6000.0, kq=19.0),
    }


@dataclass(frozen=True)
class ReferenceConfig:
    """Periodic reference ``x_d(t) = offset + trip · s(ωt)``, s in [0, 1].

    ``sine``: s = (1 - cos ωt)/2, starting at its lowest point with zero
    velocity, where the stage rests.  ``triangle``: the raster-scan triangle
    with parabolic turnarounds.  ``file``: one period read from ``file``.

    Attributes
    ----------
    shape : str
        ``'sine'``, ``'triangle'`` or ``'file'``.
    trip_um : float
        Peak-to-peak travel, µm.
    offset_um : float
        Lowest point of the trip, µm.
    omega_rad_s : tuple of float
        Angular velocities to run, rad/s.
    duration_s : float
        Length of one tracking run, s.
    smoothing_frac : float
        ``triangle`` only: fraction of the period spent in the two parabolic
        turnarounds, in (0, 1].
    file : str or None
        ``file`` only: CSV (column ``x_um``) or HDF5 (dataset ``x_um``) with one
        period of positions, µm, evenly spaced; resolved relative to the config.
    """

    __pydantic_config__ = STRICT

    shape: Annotated[str, choice(*REFERENCE_SHAPES)] = "sine"
    trip_um: Annotated[float, number(gt=0.0, le=UM_MAX)] = 90.0
    offset_um: Annotated[float, number(ge=-UM_MAX, le=UM_MAX)] = 0.0
    omega_rad_s: Annotated[tuple[float, ...], numbers(gt=0.0, le=OMEGA_MAX)] = (10.0, 30.0, 50.0)
    duration_s: Annotated[float, number(gt=0.0, le=DURATION_MAX_S)] = 5.0
    smoothing_frac: Annotated[float, number(gt=0.0, le=1.0)] = 0.05
    file: Annotated[String | None, Field(json_schema_extra={"format": "path"})] = None


@dataclass(frozen=True)
class DriftConfig:
    """Thermal drift ``d(t) = offset + amplitude · sin(omega · t)``, sensor V/s^2."""

    __pydantic_config__ = STRICT

    offset: Annotated[float, number(ge=-1.0e9, le=1.0e9)] = 1.0e5
    amplitude: Annotated[float, number(ge=-1.0e9, le=1.0e9)] = 3.0e3
    omega_rad_s: Annotated[float, number(ge=0.0, le=OMEGA_MAX)] = 1.0e-3


@dataclass(frozen=True)
class HysteresisConfig:
    """Prandtl-Ishlinskii input hysteresis of the virtual stage.

    The play-operator weights are designed so that the open-loop
    ``calibration.omega_rad_s`` loop over the reference's trip is
    ``loop_width_frac`` of the output range wide (widest vertical gap between
    the branches) and its large-signal gain |Aout/Ain| equals b/a2.

    Attributes
    ----------
    operators : int
        Number of play operators besides the linear term.
    loop_width_frac : float
        Loop width as a fraction of the output range, 0 disables hysteresis.
    max_threshold_frac : float
        Largest play threshold as a fraction of the input half-span.
    design_trip_um : float
        Output trip (µm) at which the loop has that width and gain; smaller
        trips see narrower loops, as on a real stack.
    """

    __pydantic_config__ = STRICT

    operators: Annotated[int, integer(ge=1, le=200)] = 12
    loop_width_frac: Annotated[float, number(ge=0.0, lt=0.5)] = 0.13
    max_threshold_frac: Annotated[float, number(gt=0.0, lt=1.0)] = 0.9
    design_trip_um: Annotated[float, number(gt=0.0, le=UM_MAX)] = 90.0


@dataclass(frozen=True)
class StageConfig:
    """The embedded virtual stage: physics, sensor and amplifier chain.

    Attributes
    ----------
    model : ModelParams
        True plant: eq 60's a1 = 1650 (eq 4's identified model); the
        controllers' nominal model has the "error parameter" a1 = 650.
    drift : DriftConfig
        Thermal drift acting on x'' (sensor V/s^2).
    hysteresis : HysteresisConfig
        Input-side rate-independent hysteresis.
    noise_v : float
        Sensor noise, V rms (1 mV ≈ 10 nm).
    seed : int
        Seed of the noise generator.
    adc_bits, dac_bits : int
        Converter resolution; 0 disables quantization.
    adc_range_v, dac_range_v : tuple of float
        Converter input/output range, V.
    amplifier_input_v : tuple of float
        E-505 input range, V; the stage clamps its input to it.
    travel_um : tuple of float
        Stage travel, µm; references outside it are refused.
    """

    __pydantic_config__ = STRICT

    model: Annotated[ModelParams, FileRef("model")] = field(default_factory=ModelParams)
    drift: DriftConfig = field(default_factory=DriftConfig)
    hysteresis: HysteresisConfig = field(default_factory=HysteresisConfig)
    noise_v: Annotated[float, number(ge=0.0, le=1.0)] = 1.0e-3
    seed: Annotated[int, integer(ge=0, le=2**63 - 1)] = 0
    adc_bits: Bits = 16
    adc_range_v: Annotated[tuple[float, float], pair(**VOLTS)] = (-10.0, 10.0)
    dac_bits: Bits = 16
    dac_range_v: Annotated[tuple[float, float], pair(**VOLTS)] = (-10.0, 10.0)
    amplifier_input_v: Annotated[tuple[float, float], pair(**VOLTS)] = AMPLIFIER_INPUT_V
    travel_um: Annotated[tuple[float, float], pair(ge=-UM_MAX, le=UM_MAX)] = (0.0, 100.0)


@dataclass(frozen=True)
class CalibrationConfig:
    """Static-hysteresis calibration (eq 5-7).

    Attributes
    ----------
    omega_rad_s : float
        Angular velocity of the open-loop sinusoid, rad/s (the paper: 1).
    periods : int
        Periods run; the first is discarded (virgin curve), every other one
        is averaged phase by phase (default 5: four averaged).
    include_drift : bool
        Whether the stage's drift acts during calibration.  Off by default:
        the paper's d(t) is the drift step of the tracking session, and a
        drift present in calibration is absorbed into h1, so that the
        feedforward would silently cancel it.
    tolerance_um : float
        How closely the output must span the reference's trip, µm.
    feedforward : str
        The static-hysteresis feedforward of eq 5-7: ``calibrated`` (default: calibrated
        from this section), ``off`` (none), or the path of a ``hysteresis.h5`` (relative
        to the config) to use instead.
    """

    __pydantic_config__ = STRICT

    omega_rad_s: Annotated[float, number(ge=1.0e-2, le=1.0e3)] = 1.0
    periods: Annotated[int, integer(ge=2, le=1000)] = 5
    include_drift: Boolean = False
    tolerance_um: Annotated[float, number(gt=0.0, le=100.0)] = 0.05
    feedforward: Feedforward = "calibrated"


@dataclass(frozen=True)
class Config:
    """A whole, validated experiment configuration.

    Attributes
    ----------
    dt_s : float
        Sampling period ΔT, s.
    model : ModelParams
        Nominal model the controllers use: eq 4 with Section 5's error
        parameter a1 = 650 (eq 60) by default.
    gains : dict of str to GainSet
        Gain sets keyed by controller name.
    reference, stage, calibration, device, identification, compare
        See their classes.
    source : str or None
        Path of the YAML file.
    text : str
        The YAML text as read, for provenance.
    """

    __pydantic_config__ = STRICT

    dt_s: Annotated[float, number(ge=1.0e-6, le=1.0e-2)] = 1.0e-4
    model: Annotated[ModelParams, FileRef("model")] = field(default_factory=lambda: ModelParams(a1=650.0))
    gains: Annotated[dict[str, GainSet], FileRef("gain set")] = field(default_factory=default_gains)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    stage: StageConfig = field(default_factory=StageConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)
    compare: CompareConfig = field(default_factory=CompareConfig)
    source: str | None = field(default=None, metadata={"provenance": True})
    text: str = field(default="", metadata={"provenance": True})
