"""Periodic reference trajectories with analytic derivatives.

The controllers need x_d, δx_d and δ²x_d at each sample; a controller cannot
see the future, but the reference is known, so its derivatives are analytic.
Every reference is written as ``x_d(t) = lo + trip · s(θ)`` with a periodic
shape ``s`` in [0, 1] of the phase ``θ = ω t``; the static-hysteresis
calibration drives the stage with the same shape at 1 rad/s, so that its
table h1(θ) lines up with the reference phase by phase (eq 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezoctl.config.schema import ReferenceConfig
from piezoctl.errors import LimitError
from piezoctl.units import um_to_v

TWO_PI = 2.0 * np.pi


def sine_shape(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shape ``s(θ) = (1 - cos θ)/2`` and its first two θ-derivatives."""
    c = np.cos(theta)
    return 0.5 * (1.0 - c), 0.5 * np.sin(theta), 0.5 * c


SHAPES = {"sine": sine_shape}


@dataclass(frozen=True)
class ReferenceSamples:
    """A reference sampled on a time grid (sensor volts).

    Attributes
    ----------
    t_s : ndarray, shape (K,)
        Sample times, s.
    x_d, dx_d, ddx_d : ndarray, shape (K,)
        Position (V), velocity (V/s) and acceleration (V/s^2).
    phase_rad : ndarray, shape (K,)
        Phase ``ω t`` wrapped to [0, 2π), rad.
    """

    t_s: np.ndarray
    x_d: np.ndarray
    dx_d: np.ndarray
    ddx_d: np.ndarray
    phase_rad: np.ndarray


@dataclass(frozen=True)
class PeriodicReference:
    """``x_d(t) = lo_v + trip_v · s(ω t)``.

    Parameters
    ----------
    shape : str
        Key of :data:`SHAPES`.
    lo_v, trip_v : float
        Lowest point and peak-to-peak trip, sensor V.
    omega_rad_s : float
        Angular velocity, rad/s.
    """

    shape: str
    lo_v: float
    trip_v: float
    omega_rad_s: float

    @classmethod
    def from_config(cls, cfg: ReferenceConfig, omega_rad_s: float) -> "PeriodicReference":
        """The configured reference at one angular velocity."""
        return cls(cfg.shape, um_to_v(cfg.offset_um), um_to_v(cfg.trip_um), float(omega_rad_s))

    @property
    def period_s(self) -> float:
        """Period 2π/ω, s."""
        return TWO_PI / self.omega_rad_s

    def check_travel(self, travel_um: tuple[float, float], margin_um: float = 0.0) -> None:
        """Refuse a reference outside the stage's travel (plus margin), µm."""
        lo_um, hi_um = 10.0 * self.lo_v, 10.0 * (self.lo_v + self.trip_v)
        if lo_um < travel_um[0] - margin_um or hi_um > travel_um[1] + margin_um:
            raise LimitError(
                f"reference spans {lo_um:.2f}..{hi_um:.2f} µm, outside stage travel "
                f"{travel_um[0]:.2f} µm <= x <= {travel_um[1]:.2f} µm"
            )

    def sample(self, n: int, dt_s: float, omega_rad_s: float | None = None) -> ReferenceSamples:
        """Sample ``n`` points at ``t_k = k·dt_s``; ``omega_rad_s`` overrides ω."""
        w = self.omega_rad_s if omega_rad_s is None else omega_rad_s
        t = np.arange(n) * dt_s
        theta = np.mod(w * t, TWO_PI)
        s, ds, dds = SHAPES[self.shape](theta)
        return ReferenceSamples(
            t_s=t,
            x_d=self.lo_v + self.trip_v * s,
            dx_d=self.trip_v * w * ds,
            ddx_d=self.trip_v * w * w * dds,
            phase_rad=theta,
        )
