"""Static-hysteresis calibration (Section 2.2, eq 5-7) on the virtual stage.

Procedure:

1. drive the stage open loop with ``U(t) = u_lo + u_span · s(ω_c t)``, the
   reference's own shape at ω_c = 1 rad/s, for ``periods`` periods;
2. adjust ``u_lo`` and ``u_span`` (a few fixed-point iterations) until the
   output spans the reference's trip to within ``tolerance_um``;
3. discard the first period (the virgin curve), average every later complete
   period phase by phase on a uniform grid (``periods - 1`` of them; the
   default 5 periods average 4) and smooth lightly (sensor noise);
4. ``A_in = u_span/2``, ``A_out`` = half the output's span, and
   ``h1(θ) = Y(θ) - |A_out/A_in| U(θ)`` (eq 5).

:func:`validate` then runs model (8) with ``h = b |A_in/A_out| H`` and
compares it with the stage's own loop.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from piezoctl import __version__
from piezoctl.config.schema import Config
from piezoctl.devices.base import Device
from piezoctl.devices.drive import drive_open_loop, guard_limits, refuse_outside
from piezoctl.devices.sim import make_sim
from piezoctl.errors import DataError, SimulationError
from piezoctl.io.hysteresis_file import load_hysteresis, save_hysteresis
from piezoctl.models.static import StaticHysteresis
from piezoctl.reference import TWO_PI, shape_from_config
from piezoctl.units import UM_PER_V, um_to_v

#: Circular moving-average width (grid points) applied to the averaged loop.
SMOOTH_POINTS = 21
MAX_ITERATIONS = 10


@dataclass
class CalibrationResult:
    """Outcome of a calibration.

    Attributes
    ----------
    hysteresis : StaticHysteresis
        The table h1 with A_in and A_out.
    u_loop_v, y_loop_v : ndarray, shape (M,)
        The averaged steady loop on the phase grid: input (V) and output
        (sensor V).
    u_lo_v, u_span_v : float
        The calibration input's lowest point and span, V.
    iterations : int
        Amplitude/offset iterations needed.
    periods_averaged : int
        Steady periods averaged into the loop (every period after the first).
    model_error_um : float
        Largest |model (8) − stage loop| over the steady period, µm
        (see :func:`validate`).
    """

    hysteresis: StaticHysteresis
    u_loop_v: np.ndarray
    y_loop_v: np.ndarray
    u_lo_v: float
    u_span_v: float
    iterations: int
    periods_averaged: int = 0
    model_error_um: float = float("nan")

    @property
    def loop_width_frac(self) -> float:
        """Widest vertical gap between the loop's branches / output span."""
        return loop_width(self.u_loop_v, self.y_loop_v)


def loop_width(u: np.ndarray, y: np.ndarray, n_grid: int = 401) -> float:
    """Widest vertical gap between the rising and falling branches of a loop / output span."""
    i_lo, i_hi = int(np.argmin(u)), int(np.argmax(u))
    idx = np.arange(u.size)
    rising = np.roll(idx, -i_lo)[: (i_hi - i_lo) % u.size + 1]
    falling = np.roll(idx, -i_hi)[: (i_lo - i_hi) % u.size + 1]
    grid = np.linspace(u[i_lo], u[i_hi], n_grid)[1:-1]
    y_up = np.interp(grid, u[rising], y[rising])
    y_dn = np.interp(grid, u[falling][::-1], y[falling][::-1])
    return float(np.max(np.abs(y_dn - y_up)) / (y.max() - y.min()))


def _phase_average(y: np.ndarray, omega: float, dt: float, skip_s: float, m: int) -> tuple[np.ndarray, int]:
    """Average the samples after ``skip_s`` phase by phase onto an m-point grid.

    Returns the smoothed average, shape (m,), and how many complete periods went into it.
    """
    t = np.arange(y.size) * dt
    keep = t >= skip_s - 1e-12
    theta = omega * t[keep]
    cycle = np.floor(theta / TWO_PI + 1e-12)
    grid = np.arange(m) * (TWO_PI / m)
    acc = np.zeros(m)
    count = 0
    for c in np.unique(cycle):
        sel = cycle == c
        th = theta[sel] - c * TWO_PI
        if th.size < 0.99 * TWO_PI / (omega * dt):
            continue  # an incomplete last period
        acc += np.interp(grid, th, y[keep][sel], period=TWO_PI)
        count += 1
    if count == 0:
        raise SimulationError("calibration recorded no complete steady period; raise calibration.periods")
    from scipy.ndimage import uniform_filter1d  # lazily: only a calibration pays for scipy.ndimage

    return uniform_filter1d(acc / count, SMOOTH_POINTS, mode="wrap"), count


def calibrate(cfg: Config, device: Device | None = None, progress=None) -> CalibrationResult:
    """Calibrate the static hysteresis of eq (5)-(6) on a device.

    Parameters
    ----------
    cfg : Config
        Uses ``dt_s``, ``model`` (first guess of the gain), ``reference``
        (shape and trip), ``stage`` and ``calibration``.
    device : Device, optional
        Where to run the open-loop loops; default: the virtual stage of
        ``cfg.stage`` (with its drift only if ``calibration.include_drift``).
    progress : callable, optional
        ``progress(done, None)`` after each open-loop iteration (the count is not known ahead).

    Returns
    -------
    CalibrationResult
        With ``model_error_um`` filled in by :func:`validate`.
    """
    cal, dt = cfg.calibration, cfg.dt_s
    w = cal.omega_rad_s
    shape = shape_from_config(cfg.reference)
    lo, trip = um_to_v(cfg.reference.offset_um), um_to_v(cfg.reference.trip_um)
    if device is None:
        device = make_sim(cfg, drift=cal.include_drift)
    m = int(round(TWO_PI / (w * dt)))
    n = int(np.ceil(cal.periods * TWO_PI / (w * dt)))
    grid = np.arange(m) * (TWO_PI / m)
    s_t = shape(w * np.arange(n) * dt)[0]
    s_grid = shape(grid)[0]
    g = cfg.model.static_gain
    u_lo, u_span = lo / g, trip / g
    tol = um_to_v(cal.tolerance_um)
    limits = guard_limits(cfg, device)  # every output through the guard, from and back to safe_v
    for it in range(1, MAX_ITERATIONS + 1):  # noqa: B007  (it is reported after the loop)
        u_cmd = u_lo + u_span * s_t  # clamped by the guard while iterating; refused if the result needs it
        y = drive_open_loop(device, u_cmd, limits).y_v
        y_loop, averaged = _phase_average(y, w, dt, TWO_PI / w, m)
        if progress is not None:
            progress(it, None)
        y_min, y_max = float(y_loop.min()), float(y_loop.max())
        if abs(y_min - lo) <= tol and abs(y_max - (lo + trip)) <= tol:
            refuse_outside(u_cmd, limits, f"calibration of the {cfg.reference.trip_um:g} µm trip")
            break
        # Span: large-signal gain; midpoint: the operator's mean gain about u = 0.
        u_span *= trip / (y_max - y_min)
        u_mid = u_lo + u_span / 2.0
        y_mid = (y_min + y_max) / 2.0
        g_mid = y_mid / (u_mid) if abs(u_mid) > 1e-6 else g
        u_mid += (lo + trip / 2.0 - y_mid) / g_mid
        u_lo = u_mid - u_span / 2.0
    else:
        refuse_outside(u_cmd, limits, f"calibration of the {cfg.reference.trip_um:g} µm trip")
        raise SimulationError(
            f"calibration output spans {y_min * UM_PER_V:.3f}..{y_max * UM_PER_V:.3f} µm after "
            f"{MAX_ITERATIONS} iterations, target {lo * UM_PER_V:.3f}..{(lo + trip) * UM_PER_V:.3f} µm "
            f"± {cal.tolerance_um} µm; raise calibration.tolerance_um"
        )
    u_loop = u_lo + u_span * s_grid
    a_in, a_out = u_span / 2.0, (y_max - y_min) / 2.0
    h1 = y_loop - (a_out / a_in) * u_loop
    table = StaticHysteresis(
        h1_v=h1, a_in_v=a_in, a_out_v=a_out,
        meta={"device": device.identity, "omega_rad_s": w, "trip_um": cfg.reference.trip_um,
              "offset_um": cfg.reference.offset_um, "shape": cfg.reference.shape, "dt_s": dt,
              "u_lo_v": u_lo, "u_span_v": u_span, "periods_averaged": averaged},
    )
    table.meta["key"] = calibration_key(cfg)
    table.meta["device_simulated"] = device.capabilities.simulated  # the report reads it, not the name
    result = CalibrationResult(table, u_loop, y_loop, u_lo, u_span, it, averaged)
    result.model_error_um = validate(cfg, result)
    return result


def simulate_model8(a1: float, a2: float, b: float, dt: float, u: np.ndarray, h: np.ndarray,
                    d: np.ndarray | float = 0.0) -> np.ndarray:
    """Model (8) in delta-operator form from rest: δ²x = -a1 δx - a2 x + b u + h + d.

    With the forward differences of eq (9) it is the recursion
    ``x_{k+2} = (2 - a1 ΔT) x_{k+1} - (1 - a1 ΔT + a2 ΔT²) x_k + ΔT² w_k``,
    ``w = b u + h + d``, run here as a linear filter.

    Parameters
    ----------
    a1, a2, b : float
        Model coefficients (1/s, 1/s^2, 1/s^2 per V).
    dt : float
        ΔT, s.
    u, h : ndarray, shape (K,)
        Input (V) and hysteresis term (sensor V/s^2).
    d : float or ndarray
        Disturbance, sensor V/s^2.

    Returns
    -------
    ndarray, shape (K,)
        x, sensor V.
    """
    den = [1.0, -(2.0 - a1 * dt), 1.0 - a1 * dt + a2 * dt * dt]
    from scipy.signal import lfilter  # lazily: only a calibration pays for scipy.signal

    return lfilter([0.0, 0.0, dt * dt], den, b * np.asarray(u) + h + d)


def validate(cfg: Config, result: CalibrationResult) -> float:
    """Largest |x_model8 − stage loop| over the steady period, µm.

    Model (8) uses the nominal model of the config and
    ``h = b |A_in|/|A_out| H`` (eq 7), driven by the calibration input.
    """
    dt, w = cfg.dt_s, cfg.calibration.omega_rad_s
    mdl, hyst = cfg.model, result.hysteresis
    n = int(np.ceil(cfg.calibration.periods * TWO_PI / (w * dt)))
    theta = np.mod(w * np.arange(n) * dt, TWO_PI)
    u = result.u_lo_v + result.u_span_v * shape_from_config(cfg.reference)(theta)[0]
    h = mdl.b * hyst.kappa * hyst.H(theta)
    x = simulate_model8(mdl.a1, mdl.a2, mdl.b, dt, u, h)
    m = result.y_loop_v.size
    x_loop, _ = _phase_average(x, w, dt, TWO_PI / w, m)
    return float(np.max(np.abs(x_loop - result.y_loop_v)) * UM_PER_V)


def calibration_key(cfg: Config) -> str:
    """Hash of everything a calibration depends on (16 hex digits)."""
    calibration = asdict(cfg.calibration)
    calibration.pop("feedforward", None)  # what uses the table, not what makes it
    stage = asdict(cfg.stage)
    stage["model"].pop("source", None)
    relevant: dict[str, object] = {
        "piezoctl_version": __version__,  # a new release may calibrate differently
        "dt_s": cfg.dt_s,
        "model": [cfg.model.a1, cfg.model.a2, cfg.model.b],
        "reference": [cfg.reference.shape, cfg.reference.offset_um, cfg.reference.trip_um,
                      cfg.reference.smoothing_frac if cfg.reference.shape == "triangle" else None,
                      _file_digest(cfg.reference.file) if cfg.reference.shape == "file" else None],
        "stage": stage,
        "calibration": calibration,
    }
    text = json.dumps(relevant, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _file_digest(path: str | None) -> str | None:
    """SHA-256 of a reference file's bytes, so that editing the file invalidates the cache."""
    if path is None or not Path(path).is_file():
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def default_cache_dir() -> Path:
    """``$PIEZOCTL_CACHE_DIR``, else ``$XDG_CACHE_HOME/piezoctl``, else ``~/.cache/piezoctl``."""
    from piezoctl.paths import cache_dir

    return cache_dir()


def hysteresis_file_for(cfg: Config, hysteresis_file: Path | None = None,
                        cache_dir: Path | None = None) -> Path | None:
    """The hysteresis.h5 (with its loop) behind :func:`load_or_calibrate`'s table for ``cfg``.

    ``hysteresis_file`` itself if given, else ``calibration.feedforward``'s
    file, else the cache entry (calibrating first if it is missing); None if
    the cache could not be written or the feedforward is ``off``.
    """
    if hysteresis_file is not None:
        return Path(hysteresis_file)
    mode = cfg.calibration.feedforward
    if mode == "off":
        return None
    if mode != "calibrated":
        return Path(mode)
    load_or_calibrate(cfg, None, cache_dir)
    cache = (cache_dir or default_cache_dir()) / f"hysteresis-{calibration_key(cfg)}.h5"
    return cache if cache.exists() else None


def load_or_calibrate(cfg: Config, hysteresis_file: Path | None = None,
                      cache_dir: Path | None = None) -> tuple[StaticHysteresis | None, str]:
    """The static hysteresis for ``cfg``: from a file, the cache, or a fresh calibration.

    ``hysteresis_file`` (the command line's ``--hysteresis``) wins; else
    ``cfg.calibration.feedforward`` decides: ``calibrated`` (the cache, or a
    fresh calibration), ``off`` (no table) or a hysteresis.h5 to read.

    Returns
    -------
    table : StaticHysteresis or None
        None when the feedforward is ``off``.
    origin : str
        Where it came from (the file read, ``off``, or ``cache:<key>``/``calibrated:<key>``).
    """
    if hysteresis_file is None and cfg.calibration.feedforward != "calibrated":
        if cfg.calibration.feedforward == "off":
            return None, "off"
        hysteresis_file = Path(cfg.calibration.feedforward)
    if hysteresis_file is not None:
        return load_hysteresis(Path(hysteresis_file)), str(hysteresis_file)
    key = calibration_key(cfg)
    cache = (cache_dir or default_cache_dir()) / f"hysteresis-{key}.h5"
    if cache.exists():
        try:
            return load_hysteresis(cache), f"cache:{key}"
        except DataError:
            cache.unlink(missing_ok=True)  # a damaged cache entry is recomputed
    result = calibrate(cfg)
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        save_hysteresis(cache, result.hysteresis, result.u_loop_v, result.y_loop_v)
    except OSError:
        pass  # a read-only cache only costs time
    return result.hysteresis, f"calibrated:{key}"
