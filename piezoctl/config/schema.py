"""Typed configuration objects.

These frozen dataclasses are what the rest of piezoctl consumes; they are
produced only by :func:`piezoctl.config.load_config`, which validates a YAML
file against them.  Defaults reproduce the paper's set-up (Section 5 and 6.1),
so a config may omit whole sections (``stage:``, ``calibration:``) and get the
embedded virtual stage.

Units are part of every field name or docstring: positions the user writes are
in µm, voltages in V, times in s, angular velocities in rad/s.  Model
coefficients are in sensor-volt units (1 V = 10 µm, eq 4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

CONTROLLERS = ("emk", "observer", "proposed", "pid")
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

    a1: float = 1.65e3
    a2: float = 5.19e5
    b: float = 5.53e5
    source: str | None = None

    @property
    def static_gain(self) -> float:
        """DC gain ``b / a2`` in sensor V per amplifier-input V."""
        return self.b / self.a2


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

    controller: str
    lam: float
    alpha: float
    k1: float = 0.0
    kp: float = 0.0
    kq: float = 0.0
    rho: float = 1.0e5
    learning_law: str = "continuous"
    q_filter_hz: float = 0.0
    ki: float = 0.0
    kd: float = 0.0
    tau_c_s: float = 1.0e-3
    d_filter_ratio: float = 10.0
    notch_hz: float = 0.0
    notch_q: float = 1.0
    source: str | None = None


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

    shape: str = "sine"
    trip_um: float = 90.0
    offset_um: float = 0.0
    omega_rad_s: tuple[float, ...] = (10.0, 30.0, 50.0)
    duration_s: float = 5.0
    smoothing_frac: float = 0.05
    file: str | None = None


@dataclass(frozen=True)
class DriftConfig:
    """Thermal drift ``d(t) = offset + amplitude · sin(omega · t)``, sensor V/s^2."""

    offset: float = 1.0e5
    amplitude: float = 3.0e3
    omega_rad_s: float = 1.0e-3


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

    operators: int = 12
    loop_width_frac: float = 0.13
    max_threshold_frac: float = 0.9
    design_trip_um: float = 90.0


@dataclass(frozen=True)
class StageConfig:
    """The embedded virtual stage: physics, sensor and amplifier chain.

    Attributes
    ----------
    model : ModelParams
        True plant; differs from the nominal model in a1 (Section 5).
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

    model: ModelParams = field(default_factory=lambda: ModelParams(a1=650.0))
    drift: DriftConfig = field(default_factory=DriftConfig)
    hysteresis: HysteresisConfig = field(default_factory=HysteresisConfig)
    noise_v: float = 1.0e-3
    seed: int = 0
    adc_bits: int = 16
    adc_range_v: tuple[float, float] = (-10.0, 10.0)
    dac_bits: int = 16
    dac_range_v: tuple[float, float] = (-10.0, 10.0)
    amplifier_input_v: tuple[float, float] = (-2.0, 12.0)
    travel_um: tuple[float, float] = (0.0, 100.0)


@dataclass(frozen=True)
class CalibrationConfig:
    """Static-hysteresis calibration (eq 5-7).

    Attributes
    ----------
    omega_rad_s : float
        Angular velocity of the open-loop sinusoid, rad/s (the paper: 1).
    periods : int
        Periods run; the first is discarded (virgin curve), the rest averaged.
    include_drift : bool
        Whether the stage's drift acts during calibration.  Off by default:
        the paper's d(t) is the drift step of the tracking session, and a
        drift present in calibration is absorbed into h1, so that the
        feedforward would silently cancel it.
    tolerance_um : float
        How closely the output must span the reference's trip, µm.
    """

    omega_rad_s: float = 1.0
    periods: int = 2
    include_drift: bool = False
    tolerance_um: float = 0.05


@dataclass(frozen=True)
class Config:
    """A whole, validated experiment configuration.

    Attributes
    ----------
    dt_s : float
        Sampling period ΔT, s.
    model : ModelParams
        Nominal model the controllers use (eq 4).
    gains : dict of str to GainSet
        Gain sets keyed by controller name.
    reference, stage, calibration, device, identification, compare
        See their classes.
    source : str or None
        Path of the YAML file.
    text : str
        The YAML text as read, for provenance.
    """

    dt_s: float = 1.0e-4
    model: ModelParams = field(default_factory=ModelParams)
    gains: dict[str, GainSet] = field(default_factory=dict)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    stage: StageConfig = field(default_factory=StageConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    device: DeviceConfig = field(default_factory=lambda: DeviceConfig())
    identification: IdentificationConfig = field(default_factory=lambda: IdentificationConfig())
    compare: CompareConfig = field(default_factory=lambda: CompareConfig())
    source: str | None = None
    text: str = ""


DEVICE_AREFS = ("ground", "common", "diff", "other")


@dataclass(frozen=True)
class DeviceConfig:
    """The real chain PCI-1716 → E-505 → P-517.3CD, and the safety of a session on it.

    Used by the ``mock`` and ``comedi`` devices and by ``piezoctl track``; the
    ``sim`` device ignores the converter fields (it uses ``stage:``).

    Attributes
    ----------
    ai_subdevice, ai_channel, ai_range : int
        Comedi analog-input subdevice, channel and range index (PCI-1716: 0, 0, 0 = ±10 V).
    ai_range_v : tuple of float
        The AI range the card must report for ``ai_range``, V; the mock's ADC range.
    ai_bits : int
        The mock ADC's resolution, bits (the card's comes from ``comedi_get_maxdata``).
    ao_subdevice, ao_channel, ao_range : int
        Comedi analog-output subdevice, channel and range index (PCI-1716: 1, 0, 0).
    ao_range_v : tuple of float
        The AO range the card must report for ``ao_range``, V; the mock's DAC range.
    ao_bits : int
        The mock DAC's resolution, bits.
    aref : str
        Analog reference of the AI channel: ``ground``, ``common``, ``diff`` or ``other``.
    sensor_um_per_v : float
        Sensor scaling, µm per sensor V (E-505 sensor module: 10).
    sensor_offset_v : float
        Sensor reading at zero displacement, V; subtracted from every reading.
    amplifier_gain : float
        E-505 voltage gain, output V per input V (10).
    amplifier_input_v, amplifier_output_v : tuple of float
        E-505 input range (−2..12 V) and output range (−30..130 V).
    envelope_v : tuple of float
        What the output guard lets out, V; must lie inside the amplifier's
        input range and the card's AO range.
    safe_v : float
        Output a session starts and ends at, V; inside the envelope.
    slew_v_per_s : float
        Largest |Δu|/ΔT the guard lets out, V/s (1e4 V/s = 1 V a sample at 10 kHz).
    ramp_v_per_s : float
        Rate of the start-up and shutdown ramps, V/s; at most ``slew_v_per_s``.
    settle_s : float
        Hold at the reference's start before the controller starts, s.
    travel_margin_um : float
        How far the reference may reach beyond ``stage.travel_um``, µm.
    following_error_um, following_error_s : float
        Abort when |x − x_d| exceeds ``following_error_um`` for longer than
        ``following_error_s`` (µm, s).
    saturation_s : float
        Abort when u is held at an envelope limit for longer than this, s.
    stuck_samples : int
        Abort when the sensor returns the same value this many samples in a
        row while u moves by more than ``stuck_du_v`` (V).
    stuck_du_v : float
        See ``stuck_samples``, V.
    read_timeout_s : float
        Longest a sensor read may take before the session aborts, s.
    overrun_budget : int
        Superseded by the late-cycle policy (``max_stall_ms``,
        ``max_consecutive_missed``, ``max_missed_fraction``); no longer read.
    grace_s : float
        Start-up grace during which late cycles are counted but not held against the policy, s.
    pace : bool
        Pace a device without a timed acquisition on the session's clock; ``false`` (simulated
        devices only) runs it as fast as it can.  ``mock`` is paced by its own acquisition.
    latency_samples : int
        Mock only: samples between an AO write and the amplifier seeing it.
    realtime : bool
        Ask for SCHED_FIFO, CPU affinity, mlockall and a frozen, disabled GC.
    rt_priority : int
        SCHED_FIFO priority, 1..99.
    cpu : int
        CPU the loop is pinned to; −1: the last CPU allowed.
    fault_latch : str
        File holding the latched faults (one per device); empty: ``$PIEZOCTL_STATE_DIR/fault.latch``,
        else ``~/.local/state/piezoctl/fault.latch``.
    max_stall_ms : float or None
        Longest a sample may wait before the loop picks it up, ms; None: the
        device kind's default (hardware one ΔT, simulated 50 ms).
    max_consecutive_missed : int or None
        Most outputs missed in a row; None: the kind's default (hardware 0, simulated 500).
    max_missed_fraction : float or None
        Largest share of missed outputs over the session, 0..1; None: the kind's
        default (hardware 0, simulated 0.2).
    """

    ai_subdevice: int = 0
    ai_channel: int = 0
    ai_range: int = 0
    ai_range_v: tuple[float, float] = (-10.0, 10.0)
    ai_bits: int = 16
    ao_subdevice: int = 1
    ao_channel: int = 0
    ao_range: int = 0
    ao_range_v: tuple[float, float] = (-10.0, 10.0)
    ao_bits: int = 16
    aref: str = "ground"
    sensor_um_per_v: float = 10.0
    sensor_offset_v: float = 0.0
    amplifier_gain: float = 10.0
    amplifier_input_v: tuple[float, float] = (-2.0, 12.0)
    amplifier_output_v: tuple[float, float] = (-30.0, 130.0)
    envelope_v: tuple[float, float] = (-2.0, 10.0)
    safe_v: float = 0.0
    slew_v_per_s: float = 1.0e4
    ramp_v_per_s: float = 100.0
    settle_s: float = 0.02
    travel_margin_um: float = 0.0
    following_error_um: float = 10.0
    following_error_s: float = 0.01
    saturation_s: float = 0.05
    stuck_samples: int = 500
    stuck_du_v: float = 0.5
    read_timeout_s: float = 0.01
    overrun_budget: int = 0
    grace_s: float = 0.05
    pace: bool = True
    latency_samples: int = 1
    realtime: bool = True
    rt_priority: int = 80
    cpu: int = -1
    fault_latch: str = ""
    max_stall_ms: float | None = None
    max_consecutive_missed: int | None = None
    max_missed_fraction: float | None = None


@dataclass(frozen=True)
class IdentificationConfig:
    """The swept-sine identification of ``piezoctl identify`` (Section 2.1).

    The device is brought to ``offset_v`` (overshooting by ``amplitude_v`` so
    that rate-independent hysteresis memory is set at the top of the swing),
    held ``settle_s``, then driven with a logarithmic chirp
    ``offset_v + amplitude_v · sin(φ(t))`` sweeping ``band_hz`` in
    ``duration_s``.  H1 and its coherence are estimated over ``band_hz`` and
    the model ``G(s) = N(s)/D(s) · exp(-s delay)`` is fitted.

    Attributes
    ----------
    amplitude_v : float
        Peak amplitude of the swept sine, amplifier-input V (0.1 V: 0.2 V
        peak-to-peak, the paper's 0.1 V signal read as an amplitude).
    offset_v : float
        Operating point the sweep is centred on, amplifier-input V.
    band_hz : tuple of float
        Sweep and analysis band (lo, hi), Hz.
    duration_s : float
        Length of the sweep, s.
    settle_s : float
        Hold at the operating point before the sweep, s (not recorded).
    segment_s : float
        Welch segment length, s; 0: automatic (three periods of band_hz[0],
        rounded up to a power of two samples).
    order : int
        Number of poles n (2: eq 4).
    zeros : int
        Number of zeros m, 0 <= m < n.
    delay_s : float
        Input delay, s: fixed, or the start value when ``fit_delay``.
    fit_delay : bool
        Estimate the delay too.
    min_coherence : float
        Frequency points with γ² below it are left out of the fit.
    min_coverage : float
        Fraction of the band (on a log-frequency scale) that must reach
        ``min_coherence`` for the fit to be trusted, in (0, 1].
    """

    amplitude_v: float = 0.1
    offset_v: float = 4.0
    band_hz: tuple[float, float] = (1.0, 2000.0)
    duration_s: float = 20.0
    settle_s: float = 0.5
    segment_s: float = 0.0
    order: int = 2
    zeros: int = 0
    delay_s: float = 0.0
    fit_delay: bool = False
    min_coherence: float = 0.5
    min_coverage: float = 0.5


COMPARE_EXECUTORS = ("processes", "serial", "local")


@dataclass(frozen=True)
class CompareConfig:
    """Settings of ``piezoctl compare`` (the ``compare:`` section).

    Attributes
    ----------
    controllers : tuple of str
        Gain sets to compare; empty (default): every gain set in ``gains``.
    sweep : dict of str to tuple
        Dotted config path -> values to sweep, e.g. ``{'proposed.kp': (3000, 6000)}``
        (a path starting with a controller is short for ``gains.<controller>...``).
        Expanded into the cartesian product with ω and the controllers.
    executor : str
        ``processes`` (a local process pool, default), ``serial`` (in this
        process), ``local`` (a Dask LocalCluster) or ``tcp://HOST:PORT`` (an
        existing Dask scheduler).
    workers : int
        Worker processes for ``processes`` and ``local``; 0: one per core.
    thresholds : dict of str to float
        Largest acceptable MAE per controller, µm; a run above it fails the compare.
    traces : str
        Which runs keep their traces: ``auto`` (all without a sweep, none with
        one), ``all``, ``none`` or ``first:N``.
    saturation_frac : float
        A run whose u sits at the amplifier rail for more than this fraction
        of its samples fails as saturated.
    """

    controllers: tuple[str, ...] = ()
    sweep: dict[str, tuple] = field(default_factory=dict)
    executor: str = "processes"
    workers: int = 0
    thresholds: dict[str, float] = field(default_factory=dict)
    traces: str = "auto"
    saturation_frac: float = 0.05
