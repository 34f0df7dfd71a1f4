"""Periodic reference trajectories with analytic derivatives.

The controllers need x_d, δx_d and δ²x_d at each sample; a controller cannot
see the future, but the reference is known, so its derivatives are analytic.
Every reference is written as ``x_d(t) = lo + trip · s(θ)`` with a periodic
shape ``s`` in [0, 1] of the phase ``θ = ω t``; the static-hysteresis
calibration drives the stage with the same shape at 1 rad/s, so that its
table h1(θ) lines up with the reference phase by phase (eq 6), whatever the
shape.

Shapes:

* ``sine``: ``(1 - cos θ)/2``, starting at its lowest point at rest;
* ``triangle``: the raster-scan triangle, rising over half a period and
  falling over the other, with its turnarounds smoothed by constant-
  acceleration (parabolic) blends over ``smoothing_frac`` of the period;
* ``file``: one period of positions (µm) from a CSV or HDF5 file, scaled to
  [0, 1] and interpolated by a periodic cubic spline.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezoctl.config.schema import ReferenceConfig
from piezoctl.errors import DataError, LimitError
from piezoctl.units import UM_PER_V, um_to_v

TWO_PI = 2.0 * np.pi

#: A shape: θ (rad, any real) -> (s, ds/dθ, d²s/dθ²), each like θ.
Shape = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def sine_shape(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shape ``s(θ) = (1 - cos θ)/2`` and its first two θ-derivatives."""
    c = np.cos(theta)
    return 0.5 * (1.0 - c), 0.5 * np.sin(theta), 0.5 * c


def triangle_shape(smoothing_frac: float) -> Shape:
    """Triangle 0 → 1 → 0 over one period with parabolic turnarounds.

    Each of the two turnarounds (bottom at θ = 0, top at θ = π) is a
    constant-acceleration blend of width ``w = smoothing_frac · π`` in θ, so
    the two together take ``smoothing_frac`` of the period.  The ramps'
    slope ``m = 1 / (π - w/2)`` makes the smoothed wave span exactly [0, 1].

    Parameters
    ----------
    smoothing_frac : float
        Fraction of the period spent in turnarounds, in (0, 1].
    """
    w = float(smoothing_frac) * np.pi
    m = 1.0 / (np.pi - w / 2.0)

    def shape(theta):
        th = np.mod(theta, TWO_PI)
        rising = th <= np.pi
        u = np.where(rising, th, TWO_PI - th)  # distance from the bottom, [0, π]
        sign = np.where(rising, 1.0, -1.0)
        v = np.pi - u  # distance from the top
        bottom, top = u < w / 2.0, v < w / 2.0
        s = np.where(bottom, m * u * u / w, np.where(top, 1.0 - m * v * v / w, m * (u - w / 4.0)))
        ds_du = np.where(bottom, 2.0 * m * u / w, np.where(top, 2.0 * m * v / w, m))
        dds = np.where(bottom, 2.0 * m / w, np.where(top, -2.0 * m / w, 0.0))
        return s, sign * ds_du, dds

    return shape


def file_shape(path: str | Path) -> Shape:
    """One period of positions from a file, as a periodic cubic spline in θ.

    CSV: a header row and a column ``x_um`` (or the only column); HDF5: a 1-D
    dataset ``x_um`` (or ``x``) in µm.  Samples are taken as evenly spaced
    over one period, the first at θ = 0; the shape is scaled to [0, 1], the
    config's ``trip_um`` and ``offset_um`` set its size and place.
    """
    from scipy.interpolate import CubicSpline

    x = _read_period(Path(path))
    if x.size < 8:
        raise DataError(f"{path}: {x.size} samples in the period; allowed: at least 8")
    if not np.all(np.isfinite(x)):
        raise DataError(f"{path}: non-finite positions; allowed: finite µm values")
    span = x.max() - x.min()
    if not span > 0:
        raise DataError(f"{path}: the period is constant ({x[0]} µm); allowed: a varying position")
    s = (x - x.min()) / span
    theta = np.linspace(0.0, TWO_PI, s.size + 1)
    spline = CubicSpline(theta, np.append(s, s[0]), bc_type="periodic")
    d1, d2 = spline.derivative(1), spline.derivative(2)

    def shape(th):
        th = np.mod(th, TWO_PI)
        return spline(th), d1(th), d2(th)

    return shape


def _read_period(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"reference file {path} not found")
    if path.suffix.lower() in (".h5", ".hdf5"):
        import h5py

        try:
            with h5py.File(path, "r") as f:
                for key in ("x_um", "x"):
                    if key in f:
                        return np.asarray(f[key][()], dtype=float).ravel()
        except OSError as exc:
            raise DataError(f"{path}: cannot read HDF5 ({exc})") from None
        raise DataError(f"{path}: no dataset x_um; allowed: a 1-D dataset x_um (µm)")
    try:
        data = np.genfromtxt(path, delimiter=",", names=True, dtype=float)
    except ValueError as exc:
        raise DataError(f"{path}: cannot read CSV ({exc})") from None
    names = data.dtype.names or ()
    if "x_um" in names:
        return np.atleast_1d(data["x_um"])
    if len(names) == 1:
        return np.atleast_1d(data[names[0]])
    raise DataError(f"{path}: columns {', '.join(names)}; allowed: a column x_um (µm)")


def shape_from_config(cfg: ReferenceConfig) -> Shape:
    """The shape function a reference config names."""
    if cfg.shape == "sine":
        return sine_shape
    if cfg.shape == "triangle":
        return triangle_shape(cfg.smoothing_frac)
    if cfg.shape == "file":
        if cfg.file is None:
            raise DataError("reference.file: missing: reference.shape = file needs a file; allowed: a CSV or HDF5 file")
        return file_shape(cfg.file)
    raise DataError(f"reference.shape = {cfg.shape!r} unknown; allowed: sine, triangle, file")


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
    shape : Shape
        Periodic shape in [0, 1].
    lo_v, trip_v : float
        Lowest point and peak-to-peak trip, sensor V.
    omega_rad_s : float
        Angular velocity, rad/s.
    """

    shape: Shape
    lo_v: float
    trip_v: float
    omega_rad_s: float

    @classmethod
    def from_config(cls, cfg: ReferenceConfig, omega_rad_s: float) -> PeriodicReference:
        """The configured reference at one angular velocity."""
        return cls(shape_from_config(cfg), um_to_v(cfg.offset_um), um_to_v(cfg.trip_um), float(omega_rad_s))

    @property
    def period_s(self) -> float:
        """Period 2π/ω, s."""
        return TWO_PI / self.omega_rad_s

    def check_travel(self, travel_um: tuple[float, float], margin_um: float = 0.0) -> None:
        """Refuse a reference outside the stage's travel (plus margin), µm."""
        lo_um, hi_um = UM_PER_V * self.lo_v, UM_PER_V * (self.lo_v + self.trip_v)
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
        s, ds, dds = self.shape(theta)
        return ReferenceSamples(
            t_s=t,
            x_d=self.lo_v + self.trip_v * s,
            dx_d=self.trip_v * w * ds,
            ddx_d=self.trip_v * w * w * dds,
            phase_rad=theta,
        )
