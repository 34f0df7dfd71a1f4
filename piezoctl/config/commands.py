"""The config sections of one command each: ``device:`` (track), ``identification:``, ``compare:``.

Declared like the paper's sections in :mod:`piezoctl.config.schema` (which
re-exports them); split off to keep each module one screenful of ideas.
"""

from dataclasses import dataclass, field
from typing import Annotated, Any

from piezoctl.config.fields import Boolean, String, choice, choices, integer, number, pair, pattern, sweep_values
from piezoctl.config.limits import CONTROLLERS, DURATION_MAX_S, STRICT, UM_MAX, VOLTS, VOLTS_MAX
from piezoctl.units import AMPLIFIER_INPUT_V, UM_PER_V

DEVICE_AREFS = ("ground", "common", "diff", "other")
COMPARE_EXECUTORS = ("processes", "serial", "local")

_INDEX = {"ge": 0, "le": 64}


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
    grace_s : float
        Start-up grace during which late cycles are counted but not held against the policy, s.
    pace : bool
        Pace the loop in real time; ``false`` (mock and sim only) runs as fast as it can.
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
        Longest a sample may wait before the loop picks it up, ms; null: the
        device kind's default (hardware one ΔT, simulated 50 ms).
    max_consecutive_missed : int or None
        Most outputs missed in a row; null: the kind's default (hardware 0, simulated 500).
    max_missed_fraction : float or None
        Largest share of missed outputs over the session, 0..1; null: the kind's
        default (hardware 0, simulated 0.2).
    """

    __pydantic_config__ = STRICT

    ai_subdevice: Annotated[int, integer(**_INDEX)] = 0
    ai_channel: Annotated[int, integer(**_INDEX)] = 0
    ai_range: Annotated[int, integer(**_INDEX)] = 0
    ai_range_v: Annotated[tuple[float, float], pair(**VOLTS)] = (-10.0, 10.0)
    ai_bits: Annotated[int, integer(ge=8, le=24)] = 16
    ao_subdevice: Annotated[int, integer(**_INDEX)] = 1
    ao_channel: Annotated[int, integer(**_INDEX)] = 0
    ao_range: Annotated[int, integer(**_INDEX)] = 0
    ao_range_v: Annotated[tuple[float, float], pair(**VOLTS)] = (-10.0, 10.0)
    ao_bits: Annotated[int, integer(ge=8, le=24)] = 16
    aref: Annotated[str, choice(*DEVICE_AREFS)] = "ground"
    sensor_um_per_v: Annotated[float, number(gt=0.0, le=1.0e4)] = UM_PER_V
    sensor_offset_v: Annotated[float, number(**VOLTS)] = 0.0
    amplifier_gain: Annotated[float, number(gt=0.0, le=1.0e3)] = 10.0
    amplifier_input_v: Annotated[tuple[float, float], pair(**VOLTS)] = AMPLIFIER_INPUT_V
    amplifier_output_v: Annotated[tuple[float, float], pair(**VOLTS)] = (-30.0, 130.0)
    envelope_v: Annotated[tuple[float, float], pair(**VOLTS)] = (-2.0, 10.0)
    safe_v: Annotated[float, number(**VOLTS)] = 0.0
    slew_v_per_s: Annotated[float, number(gt=0.0, le=1.0e8)] = 1.0e4
    ramp_v_per_s: Annotated[float, number(gt=0.0, le=1.0e8)] = 100.0
    settle_s: Annotated[float, number(ge=0.0, le=60.0)] = 0.02
    travel_margin_um: Annotated[float, number(ge=0.0, le=UM_MAX)] = 0.0
    following_error_um: Annotated[float, number(gt=0.0, le=UM_MAX)] = 10.0
    following_error_s: Annotated[float, number(ge=0.0, le=60.0)] = 0.01
    saturation_s: Annotated[float, number(ge=0.0, le=60.0)] = 0.05
    stuck_samples: Annotated[int, integer(ge=2, le=10**9)] = 500
    stuck_du_v: Annotated[float, number(gt=0.0, le=VOLTS_MAX)] = 0.5
    read_timeout_s: Annotated[float, number(gt=0.0, le=60.0)] = 0.01
    grace_s: Annotated[float, number(ge=0.0, le=60.0)] = 0.05
    pace: Boolean = True
    latency_samples: Annotated[int, integer(ge=0, le=100)] = 1
    realtime: Boolean = True
    rt_priority: Annotated[int, integer(ge=1, le=99)] = 80
    cpu: Annotated[int, integer(ge=-1, le=4096)] = -1
    fault_latch: String = ""
    max_stall_ms: Annotated[float | None, number(ge=0.0, le=1.0e4, null=True)] = None
    max_consecutive_missed: Annotated[int | None, integer(ge=0, le=10**9, null=True)] = None
    max_missed_fraction: Annotated[float | None, number(ge=0.0, le=1.0, null=True)] = None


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

    __pydantic_config__ = STRICT

    amplitude_v: Annotated[float, number(gt=0.0, le=VOLTS_MAX)] = 0.1
    offset_v: Annotated[float, number(**VOLTS)] = 4.0
    band_hz: Annotated[tuple[float, float], pair(gt=0.0, le=1.0e6)] = (1.0, 2000.0)
    duration_s: Annotated[float, number(gt=0.0, le=DURATION_MAX_S)] = 20.0
    settle_s: Annotated[float, number(ge=0.0, le=60.0)] = 0.5
    segment_s: Annotated[float, number(ge=0.0, le=DURATION_MAX_S)] = 0.0
    order: Annotated[int, integer(ge=1, le=12)] = 2
    zeros: Annotated[int, integer(ge=0, le=11)] = 0
    delay_s: Annotated[float, number(ge=0.0, le=1.0)] = 0.0
    fit_delay: Boolean = False
    min_coherence: Annotated[float, number(ge=0.0, lt=1.0)] = 0.5
    min_coverage: Annotated[float, number(gt=0.0, le=1.0)] = 0.5


_SWEEP_PATH = Annotated[str, pattern(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+", "is not a dotted config path",
                      "a path such as proposed.kp or stage.noise_v")]
_EXECUTOR = Annotated[str, pattern("|".join(COMPARE_EXECUTORS) + r"|(tcp|tls)://\S+", "is not a known executor",
                    ", ".join(COMPARE_EXECUTORS) + " or tcp://HOST:PORT")]
_TRACES = Annotated[str, pattern(r"auto|all|none|first:\d+", "is not a traces policy",
                                 "auto, all, none or first:N (N >= 0 an integer)")]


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

    __pydantic_config__ = STRICT

    controllers: Annotated[tuple[str, ...], choices(*CONTROLLERS)] = ()
    sweep: dict[_SWEEP_PATH, Annotated[tuple[Any, ...], sweep_values()]] = field(default_factory=dict)
    executor: _EXECUTOR = "processes"
    workers: Annotated[int, integer(ge=0, le=1024)] = 0
    thresholds: dict[Annotated[str, choice(*CONTROLLERS)], Annotated[float, number(gt=0.0, le=UM_MAX)]] = field(
        default_factory=dict)
    traces: _TRACES = "auto"
    saturation_frac: Annotated[float, number(gt=0.0, le=1.0)] = 0.05
