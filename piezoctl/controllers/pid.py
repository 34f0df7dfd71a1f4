"""The PID baseline labs actually run: PID on the error, static-gain feedforward, optional notch.

Per sample, with e = x_d - x (sensor V):

* P: ``kp·e``;
* I: ``ki·∫e``, forward Euler, with anti-windup by conditional integration
  (the integrator holds while u is beyond the amplifier envelope and e would
  push it further);
* D: ``kd·s/(Tf s + 1)`` on e, discretised by backward Euler, Tf = τc/N;
* an optional notch (bilinear, pre-warped) at ``notch_hz`` on the feedback;
* plus the inverse static-gain feedforward ``u_ff = x_d · a2/b``.

Default gains come from the IMC rule on the identified second-order model
``G = b/(s² + a1 s + a2)`` with a first-order target ``1/(τc s + 1)``:
``C = (s² + a1 s + a2)/(b τc s)``, i.e. ``kp = a1/(b τc)``, ``ki = a2/(b τc)``,
``kd = 1/(b τc)`` — the controller cancels the model's poles and leaves a
loop of bandwidth 1/τc.  τc defaults to 10 ΔT (1 ms at 10 kHz).
"""

from __future__ import annotations

import numpy as np

from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers.law import I_DHAT, I_FHAT, I_R, I_U1, I_U2, I_U3, PARTS
from piezoctl.controllers.protocol import KERNEL_PID
from piezoctl.errors import ConfigError
from piezoctl.jit import njit
from piezoctl.models.static import StaticHysteresis
from piezoctl.units import AMPLIFIER_INPUT_V

# Parameter vector.
Q_KP, Q_KI, Q_KD, Q_TF, Q_DT, Q_FF, Q_UMIN, Q_UMAX, Q_B0, Q_B1, Q_B2, Q_A1, Q_A2, Q_NOTCH = range(14)
N_PID_PARAMS = 14
# State vector.
T_EPREV, T_I, T_D, T_X1, T_X2, T_Y1, T_Y2, T_K = range(8)
N_PID_STATE = 8


@njit(cache=True, inline="always")
def pid_step(p, s, mem, table, x, xd, dxd, ddxd, phase, parts):
    """One sample of the PID baseline; same signature as ``composite_step``.

    ``mem``, ``table``, ``dxd``, ``ddxd`` and ``phase`` are unused (a PID has
    no learning memory and no hysteresis model).  Returns u, amplifier V.
    """
    u, parts[I_U1], parts[I_U2], parts[I_U3], parts[I_DHAT], parts[I_FHAT], parts[I_R] = pid_law(p, s, x, xd)
    return u


@njit(cache=True, inline="always")
def pid_law(p, s, x, xd):
    """:func:`pid_step` returning ``(u, u1, u2, u3, d̂, f̂, r)`` as values (see ``law.composite_law``)."""
    dt = p[Q_DT]
    e = xd - x
    k = int(s[T_K])
    de = 0.0 if k == 0 else e - s[T_EPREV]
    tf = p[Q_TF]
    s[T_D] = (tf * s[T_D] + p[Q_KD] * de) / (tf + dt)
    fb = p[Q_KP] * e + s[T_I] + s[T_D]
    if p[Q_NOTCH] > 0.0:
        y = p[Q_B0] * fb + p[Q_B1] * s[T_X1] + p[Q_B2] * s[T_X2] - p[Q_A1] * s[T_Y1] - p[Q_A2] * s[T_Y2]
        s[T_X2] = s[T_X1]
        s[T_X1] = fb
        s[T_Y2] = s[T_Y1]
        s[T_Y1] = y
        fb = y
    ff = p[Q_FF] * xd
    u = fb + ff
    # Conditional integration: hold the integrator when u is past a limit and e pushes further.
    if not ((u >= p[Q_UMAX] and e > 0.0) or (u <= p[Q_UMIN] and e < 0.0)):
        s[T_I] += dt * p[Q_KI] * e
    s[T_EPREV] = e
    s[T_K] = k + 1
    return u, fb, ff, 0.0, 0.0, 0.0, e


def imc_gains(model: ModelParams, tau_c_s: float) -> tuple[float, float, float]:
    """IMC PID gains (kp V/V, ki V/(V·s), kd V·s/V) for ``b/(s² + a1 s + a2)`` and target τc."""
    return model.a1 / (model.b * tau_c_s), model.a2 / (model.b * tau_c_s), 1.0 / (model.b * tau_c_s)


def notch_coefficients(f_hz: float, q: float, dt_s: float) -> tuple[float, ...]:
    """Biquad notch ``(s² + ω0²)/(s² + ω0/Q s + ω0²)`` by the pre-warped bilinear transform.

    Returns (b0, b1, b2, a1, a2) of ``y = b0 x + b1 x1 + b2 x2 - a1 y1 - a2 y2``.
    """
    from scipy.signal import bilinear

    w0 = 2.0 * np.pi * f_hz
    fs = 1.0 / dt_s
    wp = 2.0 * fs * np.tan(w0 / (2.0 * fs))  # pre-warp so the notch sits exactly at f_hz
    bz, az = bilinear([1.0, 0.0, wp * wp], [1.0, wp / q, wp * wp], fs=fs)
    return bz[0], bz[1], bz[2], az[1], az[2]


class PIDController:
    """PID baseline as a pure step object (same interface as CompositeController).

    Parameters
    ----------
    gains : GainSet
        ``controller='pid'``; ``kp``, ``ki``, ``kd`` (0: from the IMC rule with
        ``tau_c_s``), ``d_filter_ratio`` N, ``notch_hz`` (0: off), ``notch_q``.
    model : ModelParams
        Identified/nominal model, for the tuning rule and the feedforward.
    dt_s : float
        Sampling period, s.
    period_s : float
        Reference period, s (unused: a PID has no memory).
    feedforward : StaticHysteresis, optional
        Unused: the lab's PID has no hysteresis model.
    u_limits_v : tuple of float
        Envelope for the anti-windup, V (the E-505 input range by default).
    """

    name = "pid"
    part_names: tuple[str, ...] = ("u1", "u2")
    kernel = staticmethod(pid_step)
    kernel_id = KERNEL_PID

    def __init__(self, gains: GainSet, model: ModelParams, dt_s: float, period_s: float,
                 feedforward: StaticHysteresis | None = None, u_limits_v: tuple[float, float] = AMPLIFIER_INPUT_V):
        if not gains.tau_c_s > 0:
            raise ConfigError(f"gains.pid.tau_c_s = {gains.tau_c_s} s must be > 0 s")
        rule = imc_gains(model, gains.tau_c_s)
        kp, ki, kd = (v if v else r for v, r in zip((gains.kp, gains.ki, gains.kd), rule, strict=True))
        self.gains, self.model, self.dt_s, self.period_s = gains, model, float(dt_s), float(period_s)
        self.kp, self.ki, self.kd = kp, ki, kd
        p = np.zeros(N_PID_PARAMS)
        p[Q_KP], p[Q_KI], p[Q_KD] = kp, ki, kd
        p[Q_TF] = gains.tau_c_s / gains.d_filter_ratio
        p[Q_DT] = dt_s
        p[Q_FF] = model.a2 / model.b
        p[Q_UMIN], p[Q_UMAX] = u_limits_v
        if gains.notch_hz:
            nyquist = 0.5 / dt_s
            if not 0 < gains.notch_hz < nyquist:
                raise ConfigError(f"gains.pid.notch_hz = {gains.notch_hz:g} Hz outside 0 Hz < notch_hz < "
                                  f"{nyquist:g} Hz (Nyquist)")
            p[[Q_B0, Q_B1, Q_B2, Q_A1, Q_A2]] = notch_coefficients(gains.notch_hz, gains.notch_q, dt_s)
            p[Q_NOTCH] = 1.0
        self.params = p
        self.memory = np.zeros(1)
        self.table = np.zeros(1)
        self.parts = np.zeros(len(PARTS))
        #: State entries that are linear dynamic states (for the stability analysis).
        linear = (T_EPREV, T_I, T_D)
        self.probe_indices: tuple[int, ...] = linear + (T_X1, T_X2, T_Y1, T_Y2) if gains.notch_hz else linear
        self.reset()

    def reset(self) -> None:
        """Clear the integrator, the filters and the history."""
        self.state = np.zeros(N_PID_STATE)
        self.parts[:] = 0.0

    def set_steady(self) -> None:
        """Past the first sample (the derivative is live), for linear analysis."""
        self.state[T_K] = 1.0

    def step(self, x_v: float, x_d_v: float, dx_d_v_s: float, ddx_d_v_s2: float, phase_rad: float) -> float:
        """u_k from the measurement and the reference (V, V/s, V/s², rad); see ``CompositeController.step``."""
        return float(pid_step(self.params, self.state, self.memory, self.table, float(x_v), float(x_d_v),
                              float(dx_d_v_s), float(ddx_d_v_s2), float(phase_rad), self.parts))
