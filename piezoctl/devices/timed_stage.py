"""The virtual stage advanced by elapsed time, its input held: exact zero-order hold over any interval.

The mock device needs the stage between arbitrary instants — an AI sample on
the card's schedule, an AO write whenever the loop gets to it, a stall of
any length — not one sample at a time.  Between two such instants the input
``Γ[u]`` is constant, so the state ``s = [x, x']`` of
``x'' + a1 x' + a2 x = b Γ[u] + d(t)`` moves exactly by

    s(t + h) = Φ(h) s(t) + γ(h) w,   Φ(h) = exp(A h),   γ(h) = ∫₀ʰ exp(A τ) dτ B,

with ``A = [[0, 1], [-a2, -a1]]``, ``B = [0, 1]`` and ``w = b Γ[u] + d(t)`` held
(the drift is evaluated at the start of the interval, as the simulation does
at the start of each sample).  Φ and γ come from the matrix exponential of
:func:`piezoctl.models.plant.zoh_discretize` (the simulation's own), cached
per interval; event times are kept to :data:`RESOLUTION_NS` (1 µs, far below
the stage's time constants), so that the intervals inside one sample are
computed once (:meth:`TimedStage.warm`) and a real-time mock never computes
an exponential in its cycle.  An interval of exactly ΔT uses the
simulation's matrices, so a session on the virtual clock repeats its arithmetic.
"""

from __future__ import annotations

import math

import numpy as np

from piezoctl.models.hysteresis import play_step
from piezoctl.models.plant import zoh_discretize
from piezoctl.models.stage import StagePhysics

_NOISE_BLOCK = 4096
#: Time resolution of the stage's events, ns.
RESOLUTION_NS = 1000
_CACHE_MAX = 8192


class TimedStage:
    """The stage's dynamics, hysteresis, drift and sensor noise, advanced to any time.

    Parameters
    ----------
    physics : StagePhysics
        Its converters and amplifier clamp are not used: the mock does those.
    seed : int
        Sensor-noise seed.

    Attributes
    ----------
    t_ns : int
        The stage's time since :meth:`reset`, ns.
    x, v : float
        Position (sensor V) and velocity (sensor V/s); ``xv`` gives both as an array.
    """

    def __init__(self, physics: StagePhysics, seed: int = 0):
        self.p = physics
        self.dt_ns = int(round(physics.dt_s * 1e9))
        phi = physics.kernel_params()  # Φ(ΔT), γ(ΔT) exactly as the simulation has them
        self._cache = {self.dt_ns: tuple(float(c) for c in phi[:6])}
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        """At rest at 0, demagnetised, time 0, input 0, noise reseeded."""
        self.x = self.v = 0.0
        self.play = np.zeros(self.p.hysteresis.n)
        self.t_ns = 0
        self.g = 0.0
        self.rng = np.random.default_rng(self.seed)
        self._noise, self._i_noise = np.zeros(0), 0

    def warm(self) -> None:
        """Compile the hysteresis kernel (numba) and the intervals inside one sample now,
        not in the first real-time cycle."""
        h = self.p.hysteresis
        play_step(h.w0, h.weights, h.thresholds_v, np.zeros(h.n), 0.0)
        for h_ns in range(RESOLUTION_NS, self.dt_ns + 1, RESOLUTION_NS):
            self._zoh(h_ns)

    def _zoh(self, h_ns: int):
        m = self._cache.get(h_ns)
        if m is None:
            z = zoh_discretize(self.p.a1, self.p.a2, h_ns * 1e-9)
            m = (*z.phi.ravel().tolist(), *z.gamma.tolist())
            if len(self._cache) < _CACHE_MAX:
                self._cache[h_ns] = m
        return m

    def advance(self, t_ns: int) -> None:
        """Move the state to time ``t_ns`` (rounded to :data:`RESOLUTION_NS`) with the input held;
        nothing if that is not later than the stage's time."""
        t_ns = (t_ns + RESOLUTION_NS // 2) // RESOLUTION_NS * RESOLUTION_NS
        h_ns = t_ns - self.t_ns
        if h_ns <= 0:
            return
        p = self.p
        t_s = self.t_ns * 1e-9
        w = p.b * self.g + p.drift_offset + p.drift_amplitude * math.sin(p.drift_omega_rad_s * t_s)
        p00, p01, p10, p11, g0, g1 = self._zoh(h_ns)
        x, v = self.x, self.v
        self.x = p00 * x + p01 * v + g0 * w
        self.v = p10 * x + p11 * v + g1 * w
        self.t_ns = t_ns

    @property
    def xv(self) -> np.ndarray:
        """``[x, x']``, sensor V and V/s."""
        return np.array([self.x, self.v])

    def set_input(self, u_v: float) -> None:
        """The amplifier input changes to ``u_v`` (V) now: the hysteresis moves, Γ[u] is held."""
        h = self.p.hysteresis
        self.g = float(play_step(h.w0, h.weights, h.thresholds_v, self.play, float(u_v)))

    def noise(self) -> float:
        """The next sensor-noise sample, sensor V."""
        if self.p.noise_v == 0.0:
            return 0.0
        if self._i_noise >= self._noise.size:
            self._noise = self.rng.standard_normal(_NOISE_BLOCK) * self.p.noise_v
            self._i_noise = 0
        n = self._noise[self._i_noise]
        self._i_noise += 1
        return float(n)
