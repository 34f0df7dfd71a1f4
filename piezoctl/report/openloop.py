"""Open-loop hysteresis loops for the report (Figures 1-2 and the left of 16-18).

The stage is driven with the calibration's input shape, ``U(t) = u_lo +
u_span s(ω t)``, at the ω of interest.  On the virtual stage this is cheap
(a few periods through the numba kernel), so the report computes it from the
run's config; otherwise the calibration loop of hysteresis.h5 stands in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezoctl.errors import PiezoctlError
from piezoctl.reference import TWO_PI, shape_from_config
from piezoctl.units import UM_PER_V, um_to_v

#: Periods simulated per loop; the first (the virgin curve) is dropped.
PERIODS = 2
#: At most this many samples per loop (slow ω would otherwise cost seconds).
MAX_SAMPLES = 400_000


@dataclass
class OpenLoop:
    """One open-loop input/output loop.

    Attributes
    ----------
    omega_rad_s : float
        Input angular velocity, rad/s.
    u_v : ndarray, shape (K,)
        Amplifier input, V.
    y_um : ndarray, shape (K,)
        Stage output, µm.
    source : str
        Where it comes from (``virtual stage``, ``calibration loop``).
    """

    omega_rad_s: float
    u_v: np.ndarray
    y_um: np.ndarray
    source: str


def config_from_text(text: str | None):
    """The validated Config of a run folder's config text.

    Returns
    -------
    cfg : Config or None
    problem : str or None
        Why there is none (no config, or it does not load with this version).
    """
    if not text:
        return None, "the folder holds no config"
    from piezoctl.config import load_config_text

    try:
        return load_config_text(text, source="config.yaml"), None
    except PiezoctlError as exc:
        return None, f"config.yaml does not load ({str(exc).splitlines()[0]})"
    except Exception as exc:  # noqa: BLE001  (the report must not die on the optional part)
        return None, f"config.yaml does not load ({type(exc).__name__}: {exc})"


def input_span(cfg, hysteresis_attrs: dict | None) -> tuple[float, float]:
    """The calibration input's lowest point and span, V (from hysteresis.h5 or the model's gain)."""
    a = hysteresis_attrs or {}
    if isinstance(a.get("meta_u_lo_v"), float) and isinstance(a.get("meta_u_span_v"), float):
        return float(a["meta_u_lo_v"]), float(a["meta_u_span_v"])
    g = cfg.model.static_gain
    return um_to_v(cfg.reference.offset_um) / g, um_to_v(cfg.reference.trip_um) / g


def simulate_open_loop(cfg, omega_rad_s: float, hysteresis_attrs: dict | None = None) -> OpenLoop:
    """Drive the virtual stage of ``cfg`` open loop at ``omega_rad_s``.

    Parameters
    ----------
    cfg : Config
        The run's config (stage, dt, reference shape, calibration).
    omega_rad_s : float
        rad/s.
    hysteresis_attrs : dict, optional
        hysteresis.h5 root attributes, for the calibrated input offset and span.

    Returns
    -------
    OpenLoop
        The last period(s) after the first, the drift as during calibration.
    """
    from piezoctl.devices.sim import make_sim

    dt = cfg.dt_s
    u_lo, u_span = input_span(cfg, hysteresis_attrs)
    per = TWO_PI / (omega_rad_s * dt)
    n = min(int(np.ceil(PERIODS * per)), MAX_SAMPLES)
    skip = int(np.ceil(per)) if n > 1.5 * per else n // 2
    u = u_lo + u_span * shape_from_config(cfg.reference)(omega_rad_s * np.arange(n) * dt)[0]
    dev = make_sim(cfg, drift=cfg.calibration.include_drift)
    dev.open()
    try:
        y, ua = dev.run_open_loop(u)
    finally:
        dev.close()
    # y[k] is read before u[k] is applied: pair each input with the next reading.
    return OpenLoop(float(omega_rad_s), ua[skip:-1], y[skip + 1:] * UM_PER_V, "virtual stage")


def calibration_open_loop(hyst) -> OpenLoop | None:
    """The averaged calibration loop of hysteresis.h5, or None if it was not stored."""
    if hyst is None or hyst.u_loop_v is None or hyst.y_loop_um is None:
        return None
    u, y = np.append(hyst.u_loop_v, hyst.u_loop_v[:1]), np.append(hyst.y_loop_um, hyst.y_loop_um[:1])
    return OpenLoop(hyst.omega_rad_s, u, y, "calibration loop")


#: How :func:`open_loops` obtains the loops where the device was simulated.
VIRTUAL_STAGE_NOTE = "open loop: the virtual stage of config.yaml driven with the calibration input at each ω"


def open_loops(cfg, omegas, hyst, simulated: bool, cfg_problem: str | None = None) -> tuple[dict[float, OpenLoop], str]:
    """Open-loop loops at each ω: computed on the virtual stage where the device was simulated
    (``simulated``: the device's declared capability, as the run folder records it).

    Returns
    -------
    loops : dict of float to OpenLoop
        Empty where nothing applies.
    note : str
        How they were obtained, for the report.
    """
    if cfg is not None and simulated:
        attrs = hyst.attrs if hyst is not None else None
        try:
            return {w: simulate_open_loop(cfg, w, attrs) for w in omegas}, VIRTUAL_STAGE_NOTE
        except PiezoctlError as exc:
            note = f"open loop could not be simulated ({exc}); "
    else:
        note = "" if cfg is not None else f"{cfg_problem or 'no config'}; "
    cal = calibration_open_loop(hyst)
    if cal is None:
        return {}, note + "no open-loop loop available (hysteresis.h5 without u_loop/y_loop)"
    note += f"open loop: the {cal.omega_rad_s:g} rad/s calibration loop of hysteresis.h5"
    return {w: cal for w in omegas}, note


class DeferredOpenLoops:
    """The open loops of a report (:func:`open_loops`), simulated when a figure first asks for them.

    Where the device was simulated, the loops are computed on the virtual
    stage, which costs a kernel start (~0.6 s of numba's first dispatch): the
    figures that need them are drawn in the process that planned the report,
    which simulates them once while workers draw the other figures
    (:attr:`deferred`).  Elsewhere they are the calibration loop, read at once.

    Parameters
    ----------
    cfg, omegas, hyst, simulated, cfg_problem
        As for :func:`open_loops`.
    notes : list of str
        The report's notes: the way the loops were obtained is appended now
        and corrected if the simulation fails.
    """

    def __init__(self, cfg, omegas, hyst, simulated: bool, cfg_problem: str | None, notes: list[str]) -> None:
        self._args = (cfg, list(omegas), hyst, simulated, cfg_problem)
        self._notes, self._index = notes, len(notes)
        self._loops: dict[float, OpenLoop] | None = None
        self.deferred = cfg is not None and simulated
        if self.deferred:
            notes.append(VIRTUAL_STAGE_NOTE)
        else:
            self._loops, note = open_loops(*self._args)
            notes.append(note)

    def get(self) -> dict[float, OpenLoop]:
        """The loops by ω (rad/s), computed on first call."""
        if self._loops is None:
            self._loops, self._notes[self._index] = open_loops(*self._args)
        return self._loops
