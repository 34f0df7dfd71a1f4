"""Controller step objects: EMK (eq 61), observer-based (eq 62), proposed (eq 17).

Each controller is a pure step object: ``reset()`` and
``step(x, x_d, dx_d, ddx_d, phase) -> u``.  It knows nothing of devices, so
the same object drives a simulation and a hardware session.  All three share
:func:`piezoctl.controllers.law.composite_step`; they differ only in which
gains are active.
"""

from __future__ import annotations

import numpy as np

from piezoctl.config.schema import GainSet, ModelParams
from piezoctl.controllers.law import (
    C_A1,
    C_A2,
    C_ALPHA,
    C_B,
    C_DT,
    C_K1,
    C_KAPPA,
    C_KP,
    C_KQ,
    C_LAM,
    C_N,
    C_QM,
    C_RHO,
    N_CTRL_PARAMS,
    N_CTRL_STATE,
    PARTS,
    S_K,
    S_XPREV,
    S_Z,
    composite_step,
    memory_length,
)
from piezoctl.controllers.protocol import KERNEL_COMPOSITE, Controller
from piezoctl.errors import ConfigError
from piezoctl.models.static import StaticHysteresis
from piezoctl.units import AMPLIFIER_INPUT_V


class CompositeController:
    """The discrete composite law, configured as one of the paper's controllers.

    Parameters
    ----------
    gains : GainSet
        ``gains.controller`` selects the law: ``emk``, ``observer`` or ``proposed``.
    model : ModelParams
        Nominal model (a1, a2, b) in sensor-volt units.
    dt_s : float
        Sampling period ΔT, s.
    period_s : float
        Period T of the reference, s (the learning memory's delay).
    feedforward : StaticHysteresis, optional
        Calibrated static hysteresis; without it H ≡ 0.

    Attributes
    ----------
    name : str
        Controller name.
    parts : ndarray, shape (6,)
        After each step: u1, u2, u3 (V), d̂ (V/s^2), f̂ (V/s), r (V/s).
    part_names : tuple of str
        Names of the parts this controller has (EMK has no d̂, f̂, u3).
    kernel : numba function
        The per-sample kernel, for the fused loop.
    probe_indices : tuple of int
        Entries of ``state`` that are linear dynamic states (for the analysis).
    """

    kernel = staticmethod(composite_step)
    kernel_id = KERNEL_COMPOSITE

    def __init__(
        self,
        gains: GainSet,
        model: ModelParams,
        dt_s: float,
        period_s: float,
        feedforward: StaticHysteresis | None = None,
    ):
        ff = feedforward if feedforward is not None else StaticHysteresis.none()
        if gains.controller not in ("emk", "observer", "proposed"):
            raise ConfigError(f"controller = {gains.controller!r} is not a composite law; allowed: emk, observer, "
                              f"proposed (use make_controller for pid)")
        if not period_s > 0:
            raise ConfigError(f"reference period = {period_s} s must be > 0 s")
        self.name = gains.controller
        self.gains = gains
        self.model = model
        self.dt_s = float(dt_s)
        self.period_s = float(period_s)
        self.feedforward = ff
        learning = gains.controller == "proposed"
        taps = q_filter_taps(gains.q_filter_hz, dt_s) if learning else np.zeros(0)
        p = np.zeros(N_CTRL_PARAMS + taps.size)
        p[C_A1], p[C_A2], p[C_B] = model.a1, model.a2, model.b
        p[C_ALPHA], p[C_LAM] = gains.alpha, gains.lam
        p[C_K1] = gains.k1 if gains.controller != "emk" else 0.0
        p[C_KQ] = gains.kq if learning else 0.0
        p[C_KP] = (gains.kp * dt_s if gains.learning_law == "continuous" else gains.kp) if learning else 0.0
        p[C_RHO] = gains.rho
        p[C_DT] = dt_s
        p[C_N] = period_s / dt_s if learning else 0.0
        p[C_KAPPA] = ff.kappa
        if learning and taps.size // 2 >= self.period_s / dt_s - 1:
            raise ConfigError(
                f"q_filter_hz = {gains.q_filter_hz:g} Hz reaches {taps.size // 2} samples, more than the "
                f"reference period of {self.period_s / dt_s:.1f} samples; allowed: a higher cut-off")
        p[C_QM] = taps.size // 2
        p[N_CTRL_PARAMS:] = taps
        self.params = p
        self.table = np.ascontiguousarray(ff.h1_v, dtype=float)
        self.part_names: tuple[str, ...] = {
            "emk": ("u1", "u2"),
            "observer": ("u1", "u2", "d_hat"),
            "proposed": ("u1", "u2", "u3", "d_hat", "f_hat"),
        }[self.name]
        self.parts = np.zeros(len(PARTS))
        self.probe_indices: tuple[int, ...] = (S_XPREV,) if self.name == "emk" else (S_XPREV, S_Z)
        self.reset()

    def set_steady(self) -> None:
        """Past the first period (full learning gain, live derivative), for linear analysis."""
        self.state[S_K] = float(np.floor(self.period_samples) + 10)

    @property
    def period_samples(self) -> float:
        """Learning delay N = T/ΔT in samples (non-integer in general)."""
        return self.period_s / self.dt_s

    def reset(self) -> None:
        """Clear the observer, the learning memory and the derivative history."""
        self.state = np.zeros(N_CTRL_STATE)
        self.memory = np.zeros(memory_length(self.params[C_N], int(self.params[C_QM])))
        self.parts[:] = 0.0

    def step(self, x_v: float, x_d_v: float, dx_d_v_s: float, ddx_d_v_s2: float, phase_rad: float) -> float:
        """Compute u_k from the measurement and the reference at sample k.

        Parameters
        ----------
        x_v : float
            Measured position, sensor V.
        x_d_v, dx_d_v_s, ddx_d_v_s2 : float
            Reference and its analytic derivatives (V, V/s, V/s^2).
        phase_rad : float
            Reference phase ω t_k, rad (for H of eq 6).

        Returns
        -------
        float
            Amplifier input u_k, V (not clamped: the device guards it).
        """
        return float(composite_step(self.params, self.state, self.memory, self.table,
                                    float(x_v), float(x_d_v), float(dx_d_v_s), float(ddx_d_v_s2),
                                    float(phase_rad), self.parts))


def q_filter_taps(cutoff_hz: float, dt_s: float) -> np.ndarray:
    """Taps of the zero-phase Q-filter: a Hann-windowed sinc low-pass, unit DC gain.

    Parameters
    ----------
    cutoff_hz : float
        -6 dB cut-off, Hz; 0 means no filter (no taps).
    dt_s : float
        Sampling period, s.

    Returns
    -------
    ndarray, shape (2m+1,)
        Symmetric taps, m = ceil(fs / cutoff) (two cut-off periods each side).
    """
    if cutoff_hz == 0.0:
        return np.zeros(0)
    nyquist = 0.5 / dt_s
    if not 0.0 < cutoff_hz < nyquist:
        raise ConfigError(f"q_filter_hz = {cutoff_hz:g} Hz outside 0 Hz < q_filter_hz < {nyquist:g} Hz (Nyquist)")
    m = int(np.ceil(1.0 / (cutoff_hz * dt_s)))
    # Hann-windowed sinc scaled to unit DC gain: scipy.signal.firwin(2m+1, cutoff, window="hann"),
    # written out so that importing the controllers does not import scipy.signal (~0.5 s).
    fc = 2.0 * cutoff_hz * dt_s  # cut-off as a fraction of Nyquist
    taps = fc * np.sinc(fc * np.arange(-m, m + 1)) * np.hanning(2 * m + 1)
    return taps / taps.sum()


def make_controller(
    gains: GainSet,
    model: ModelParams,
    dt_s: float,
    period_s: float,
    feedforward: StaticHysteresis | None = None,
    u_limits_v: tuple[float, float] = AMPLIFIER_INPUT_V,
) -> Controller:
    """Build the controller named by ``gains.controller``.

    ``u_limits_v`` (V) is the envelope the PID's anti-windup respects; the
    paper's laws do not use it (the device's guard clamps every output).
    """
    if gains.controller == "pid":
        from piezoctl.controllers.pid import PIDController

        return PIDController(gains, model, dt_s, period_s, feedforward, u_limits_v)
    return CompositeController(gains, model, dt_s, period_s, feedforward)
