"""The embedded virtual stage: the default plant of every command.

Signal chain per sample k (positions in sensor volts, 1 V = 10 µm):

1. the ADC reads ``x_k + n_k`` (Gaussian sensor noise), clipped to its range
   and quantised to its resolution;
2. the controller computes ``u_k``; the DAC quantises and clips it, the E-505
   input clamps it to its range;
3. the input passes the Prandtl-Ishlinskii hysteresis Γ;
4. the second-order dynamics ``x'' + a1 x' + a2 x = b Γ[u] + d(t)`` (eq 3,
   with a0 = 1 of eq 1; b Γ[u] plays b u + h(x, t)) advance one sample exactly
   (zero-order hold, matrix exponential; eq 8 is the forward-difference form of
   the same step), with the thermal drift ``d(t) = d0 + d1 sin(ω_d t)`` of
   eq 60 (d_1(t) of eq 2) held over the sample.

All physics is passed in (:class:`StagePhysics`); :func:`build_stage_physics`
makes it from a config.  The per-sample kernels are numba functions so that
the closed loop of :mod:`piezoctl.sim.loop` compiles as a whole.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from piezoctl.config.schema import StageConfig
from piezoctl.jit import njit
from piezoctl.models.hysteresis import PlayHysteresis, design_play_hysteresis, play_step
from piezoctl.models.plant import zoh_discretize
from piezoctl.units import um_to_v

# Layout of the stage parameter vector used by the numba kernels.
P_PHI00, P_PHI01, P_PHI10, P_PHI11, P_G0, P_G1 = range(6)
P_B, P_W0, P_D0, P_D1, P_DW = range(6, 11)
P_ADC_LSB, P_ADC_LO, P_ADC_HI = range(11, 14)
P_DAC_LSB, P_DAC_LO, P_DAC_HI = range(14, 17)
P_AMP_LO, P_AMP_HI, P_DT = range(17, 20)
N_STAGE_PARAMS = 20


@dataclass(frozen=True)
class Converter:
    """An ADC or DAC: range in V and resolution in bits (0: ideal, clip only)."""

    lo_v: float
    hi_v: float
    bits: int

    @property
    def lsb_v(self) -> float:
        """Size of one code in V (0 for an ideal converter)."""
        return 0.0 if self.bits == 0 else (self.hi_v - self.lo_v) / (2**self.bits - 1)


@dataclass(frozen=True)
class StagePhysics:
    """Everything the virtual stage simulates, in SI and sensor-volt units.

    Attributes
    ----------
    a1, a2, b : float
        True plant coefficients (1/s, 1/s^2, 1/s^2 per V).
    dt_s : float
        Sampling period, s.
    hysteresis : PlayHysteresis
        Input-side hysteresis.
    drift_offset, drift_amplitude : float
        d0 and d1 of the drift, sensor V/s^2.
    drift_omega_rad_s : float
        ω_d of the drift, rad/s.
    noise_v : float
        Sensor noise, V rms.
    adc, dac : Converter
        Converters.
    amplifier_input_v : tuple of float
        E-505 input clamp, V.
    """

    a1: float
    a2: float
    b: float
    dt_s: float
    hysteresis: PlayHysteresis
    drift_offset: float = 0.0
    drift_amplitude: float = 0.0
    drift_omega_rad_s: float = 0.0
    noise_v: float = 0.0
    adc: Converter = Converter(-10.0, 10.0, 0)
    dac: Converter = Converter(-10.0, 10.0, 0)
    amplifier_input_v: tuple[float, float] = (-2.0, 12.0)

    def kernel_params(self) -> np.ndarray:
        """Pack the scalar physics into the float64 vector the kernels read."""
        zoh = zoh_discretize(self.a1, self.a2, self.dt_s)
        p = np.zeros(N_STAGE_PARAMS)
        p[[P_PHI00, P_PHI01, P_PHI10, P_PHI11]] = zoh.phi.ravel()
        p[[P_G0, P_G1]] = zoh.gamma
        p[P_B], p[P_W0] = self.b, self.hysteresis.w0
        p[P_D0], p[P_D1], p[P_DW] = self.drift_offset, self.drift_amplitude, self.drift_omega_rad_s
        p[P_ADC_LSB], p[P_ADC_LO], p[P_ADC_HI] = self.adc.lsb_v, self.adc.lo_v, self.adc.hi_v
        p[P_DAC_LSB], p[P_DAC_LO], p[P_DAC_HI] = self.dac.lsb_v, self.dac.lo_v, self.dac.hi_v
        p[P_AMP_LO], p[P_AMP_HI] = self.amplifier_input_v
        p[P_DT] = self.dt_s
        return p


def build_stage_physics(cfg: StageConfig, dt_s: float, *, drift: bool = True, noise: bool = True) -> StagePhysics:
    """Make the virtual stage's physics from its config.

    The hysteresis is designed at ``cfg.hysteresis.design_trip_um``: the input
    half-span that gives that trip through the static gain b/a2.

    Parameters
    ----------
    cfg : StageConfig
    dt_s : float
        Sampling period, s.
    drift, noise : bool
        Switch the drift or the sensor noise off (e.g. for calibration).
    """
    m = cfg.model
    h = cfg.hysteresis
    half_span_v = um_to_v(h.design_trip_um) / 2.0 / (m.b / m.a2)
    hyst = design_play_hysteresis(half_span_v, h.loop_width_frac, h.operators, h.max_threshold_frac)
    return StagePhysics(
        a1=m.a1,
        a2=m.a2,
        b=m.b,
        dt_s=dt_s,
        hysteresis=hyst,
        drift_offset=cfg.drift.offset if drift else 0.0,
        drift_amplitude=cfg.drift.amplitude if drift else 0.0,
        drift_omega_rad_s=cfg.drift.omega_rad_s,
        noise_v=cfg.noise_v if noise else 0.0,
        adc=Converter(*cfg.adc_range_v, cfg.adc_bits),
        dac=Converter(*cfg.dac_range_v, cfg.dac_bits),
        amplifier_input_v=(cfg.amplifier_input_v[0], cfg.amplifier_input_v[1]),
    )


@njit(cache=True, inline="always")
def quantize(v, lsb, lo, hi):
    """Clip ``v`` to [lo, hi] and round it to the nearest code of size ``lsb``."""
    if v < lo:
        v = lo
    elif v > hi:
        v = hi
    if lsb > 0.0:
        # The code floor((v - lo)/lsb + 0.5), with the division (on the loop's critical path) replaced by a
        # product where that cannot change the code: the two quotients differ by < 1e-8 codes for up to
        # 2^26 codes, so a rounded value farther than 1e-6 from a code boundary floors the same.
        t = (v - lo) * (1.0 / lsb) + 0.5
        c = np.floor(t)
        if t - c < 1e-6 or t - c > 1.0 - 1e-6 or t > 6.7e7:
            c = np.floor((v - lo) / lsb + 0.5)  # near a boundary: the exact quotient decides
        v = lo + c * lsb
        if v > hi:
            v = hi
    return v


@njit(cache=True, inline="always")
def stage_measure(p, xv, noise):
    """ADC reading of the position ``xv[0]`` plus ``noise`` (V)."""
    return measure(p, xv[0], noise)


@njit(cache=True, inline="always")
def measure(p, x, noise):
    """ADC reading of the position ``x`` (sensor V) plus ``noise`` (V)."""
    # The sensor's volts, as eq 4 maps them (1 V = 10 µm).
    return quantize(x + noise, p[P_ADC_LSB], p[P_ADC_LO], p[P_ADC_HI])


@njit(cache=True, inline="always")
def stage_apply(p, xv, play, weights, thresholds, u_cmd, t):
    """Apply ``u_cmd`` (V) over one sample from time ``t`` (s).

    Updates the state ``xv = [x, x']`` and the play outputs in place and
    returns the voltage that reached the amplifier input after the DAC and
    the clamp.
    """
    return stage_apply_drift(p, xv, play, weights, thresholds, u_cmd, drift_term(p, t))


@njit(cache=True, inline="always")
def drift_term(p, t):
    """The varying part ``d1 sin(ω_d t)`` of the drift d(t) of eq 60 at time ``t`` (s), sensor V/s^2."""
    return p[P_D1] * np.sin(p[P_DW] * t)


@njit(cache=True, inline="always")
def stage_apply_drift(p, xv, play, weights, thresholds, u_cmd, drift):
    """:func:`stage_apply` with the drift's varying part already evaluated: ``drift`` = :func:`drift_term`.

    It depends on time alone, so the fused loop evaluates it for every sample
    in a pass of its own (same values), off the per-sample chain.
    """
    u, xv[0], xv[1] = stage_advance(p, xv[0], xv[1], play, weights, thresholds, u_cmd, drift)
    return u


@njit(cache=True, inline="always")
def stage_advance(p, x, v, play, weights, thresholds, u_cmd, drift):
    """:func:`stage_apply_drift` with the state ``[x, x']`` as values: ``(u applied, x_next, x'_next)``.

    The play outputs ``play`` are still updated in place.  The fused loop keeps
    x and x' in registers instead of storing and reloading them every sample.
    """
    u = quantize(u_cmd, p[P_DAC_LSB], p[P_DAC_LO], p[P_DAC_HI])
    if u < p[P_AMP_LO]:
        u = p[P_AMP_LO]
    elif u > p[P_AMP_HI]:
        u = p[P_AMP_HI]
    g = play_step(p[P_W0], weights, thresholds, play, u)  # Γ[u]: b Γ[u] = b u + h(x, t) of eq 3
    w = p[P_B] * g + p[P_D0] + drift  # eq 3's right side; d(t) = d0 + d1 sin(ω_d t) of eq 60
    # eq 3 over one sample, w held: [x, x']_{k+1} = Φ [x, x']_k + Γ w (exact ZOH of eq 3; cf. eq 8).
    return (u, p[P_PHI00] * x + p[P_PHI01] * v + p[P_G0] * w,
            p[P_PHI10] * x + p[P_PHI11] * v + p[P_G1] * w)


#: The open-loop drive's signature, for its ahead-of-time compiled copy (:mod:`piezoctl.jit.aot`).
RUN_OPEN_LOOP_SIGNATURE = "void(" + ", ".join(["f8[::1]"] * 7) + ", f8, f8[::1], f8[::1])"


@njit(cache=True, aot=RUN_OPEN_LOOP_SIGNATURE)
def run_open_loop(p, weights, thresholds, xv, play, u_cmd, noise, t0, y_out, u_out):
    """Drive the stage open loop with a command sequence.

    ``y_out[k]`` is the ADC reading at sample k, taken before ``u_cmd[k]`` is
    applied; ``u_out[k]`` is the voltage that reached the amplifier.
    """
    dt = p[P_DT]
    for k in range(u_cmd.size):
        y_out[k] = stage_measure(p, xv, noise[k])
        u_out[k] = stage_apply(p, xv, play, weights, thresholds, u_cmd[k], t0 + k * dt)


#: First noise draws after seeding, ``(seed, n, noise_v) -> (noise V, generator state after)``, most recent
#: last; only draws of at least _FIRST_NOISE_MIN samples (whole runs), so a few MB at most.
_FIRST_NOISE: OrderedDict = OrderedDict()
_FIRST_NOISE_KEPT = 4
_FIRST_NOISE_MIN = 1000
_FIRST_NOISE_LOCK = threading.Lock()


class VirtualStage:
    """A stateful virtual stage with a sample-by-sample interface.

    Parameters
    ----------
    physics : StagePhysics
    seed : int
        Seed of the sensor-noise generator.
    x0_v : float
        Initial position, sensor V (at rest).

    Notes
    -----
    ``read_v`` returns the ADC reading at the current sample; ``write_v``
    applies a command for one sample and advances time.  The fused loops in
    :mod:`piezoctl.sim.loop` use the same kernels without the Python
    overhead.
    """

    def __init__(self, physics: StagePhysics, seed: int = 0, x0_v: float = 0.0):
        self.physics = physics
        self.params = physics.kernel_params()
        self.seed = int(seed)
        self.x0_v = float(x0_v)
        self.reset()

    def reset(self) -> None:
        """Return to rest at ``x0_v``, demagnetised, time zero, noise reseeded."""
        self.xv = np.array([self.x0_v, 0.0])
        self.play = np.zeros(self.physics.hysteresis.n)
        self.k = 0
        self.rng = np.random.default_rng(self.seed)
        self._fresh_rng = True  # nothing drawn since seeding: the first draw may come from _FIRST_NOISE

    @property
    def t_s(self) -> float:
        """Time of the current sample, s."""
        return self.k * self.physics.dt_s

    def noise(self, n: int, shared: bool = False) -> np.ndarray:
        """Draw the next ``n`` sensor-noise samples (V) from this stage's generator.

        ``shared=True`` may return an array kept for later stages of the same seed
        (the first draw after seeding), which the caller must only read.
        """
        if self.physics.noise_v == 0.0:
            return np.zeros(n)
        if not self._fresh_rng or n < _FIRST_NOISE_MIN:
            self._fresh_rng = False
            return self.rng.standard_normal(n) * self.physics.noise_v
        # The first draw after seeding depends on (seed, n, noise_v) alone: a sweep draws the same one for
        # every run.  Keep it with the generator's state after it, and hand out a copy.
        self._fresh_rng = False
        key = (self.seed, int(n), float(self.physics.noise_v))
        with _FIRST_NOISE_LOCK:
            hit = _FIRST_NOISE.get(key)
            if hit is not None:
                _FIRST_NOISE.move_to_end(key)
        if hit is None:
            drawn = self.rng.standard_normal(n) * self.physics.noise_v
            hit = (drawn, self.rng.bit_generator.state)
            with _FIRST_NOISE_LOCK:
                _FIRST_NOISE[key] = hit
                while len(_FIRST_NOISE) > _FIRST_NOISE_KEPT:
                    _FIRST_NOISE.popitem(last=False)
        else:
            self.rng.bit_generator.state = hit[1]
        return hit[0] if shared else hit[0].copy()

    def read_v(self) -> float:
        """ADC reading of the position now, sensor V."""
        return float(stage_measure(self.params, self.xv, self.noise(1)[0]))

    def write_v(self, u_v: float) -> float:
        """Apply ``u_v`` for one sample; return the voltage the amplifier got."""
        h = self.physics.hysteresis
        u = stage_apply(self.params, self.xv, self.play, h.weights, h.thresholds_v, float(u_v), self.t_s)
        self.k += 1
        return float(u)

    def run_open_loop(self, u_cmd_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drive the stage with a whole command sequence.

        Returns
        -------
        y_v : ndarray, shape (K,)
            ADC readings, sensor V, ``y_v[k]`` taken before ``u_cmd_v[k]``.
        u_v : ndarray, shape (K,)
            Voltages that reached the amplifier, V.
        """
        u_cmd = np.ascontiguousarray(u_cmd_v, dtype=float)
        y = np.empty_like(u_cmd)
        u = np.empty_like(u_cmd)
        h = self.physics.hysteresis
        run_open_loop(self.params, h.weights, h.thresholds_v, self.xv, self.play, u_cmd,
                      self.noise(u_cmd.size), self.t_s, y, u)
        self.k += u_cmd.size
        return y, u
