"""The identification experiment (Section 2.1): a 0.1 V swept sine through a device.

Procedure on any :class:`~piezoctl.devices.base.Device`:

1. **Set-up** (not recorded): a raised-cosine ramp from the device's rest
   to ``offset_v + amplitude_v``, another down to ``offset_v``, a hold of
   ``settle_s``.  Overshooting by the amplitude sets the memory of any
   rate-independent hysteresis at the top of the swing, so that a sweep
   whose peak-to-peak span is below twice the smallest play threshold never
   moves it again: the stage is then linear around the operating point.
2. **Sweep** (recorded): ``u = offset_v + amplitude_v sin φ(t)``, a
   logarithmic chirp from ``band_hz[0]`` to ``band_hz[1]`` in
   ``duration_s``, starting at φ = 0 so that there is no step.
3. **Identification** of the recorded ``(u applied, y)``
   (:func:`piezoctl.identify.pipeline.identify_recording`).

:func:`write_identify_folder` writes the run folder atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezoctl.config.schema import Config, IdentificationConfig
from piezoctl.devices.base import Device
from piezoctl.devices.drive import drive_open_loop, guard_limits, refuse_outside
from piezoctl.errors import LimitError
from piezoctl.experiment.identify_files import model_yaml, write_frf, write_identify_traces
from piezoctl.identify.frf import Recording
from piezoctl.identify.pipeline import Identification, identify_recording
from piezoctl.io.rundir import staged_run_dir

#: Length of each raised-cosine ramp of the set-up, s.
RAMP_S = 0.2


def chirp_phase(t: np.ndarray, f0: float, f1: float, duration_s: float) -> np.ndarray:
    """Phase φ(t) of a logarithmic chirp, rad: instantaneous frequency f0 (f1/f0)^(t/T)."""
    k = np.log(f1 / f0) / duration_s
    return 2 * np.pi * f0 * np.expm1(k * t) / k


def sweep_input(settings: IdentificationConfig, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The set-up and sweep waveforms, amplifier-input V.

    Returns
    -------
    setup : ndarray
        Ramp up to offset + amplitude, down to offset, hold ``settle_s``.
    sweep : ndarray
        The recorded chirp around the offset.
    """
    s = settings
    top = s.offset_v + s.amplitude_v
    n_ramp = max(int(round(RAMP_S / dt_s)), 1)
    c = 0.5 * (1 - np.cos(np.pi * np.arange(1, n_ramp + 1) / n_ramp))  # 0 -> 1
    up = top * c
    down = top - s.amplitude_v * c
    hold = np.full(int(round(s.settle_s / dt_s)), s.offset_v)
    t = np.arange(int(round(s.duration_s / dt_s))) * dt_s
    sweep = s.offset_v + s.amplitude_v * np.sin(chirp_phase(t, s.band_hz[0], s.band_hz[1], s.duration_s))
    return np.concatenate([up, down, hold]), sweep


def check_envelope(settings: IdentificationConfig, device: Device) -> None:
    """Refuse an excitation outside what the device lets out."""
    lim = device.limits
    lo, hi = settings.offset_v - settings.amplitude_v, settings.offset_v + settings.amplitude_v
    if lo < lim.u_min_v or hi > lim.u_max_v:
        raise LimitError(f"identification swings {lo:g}..{hi:g} V (offset_v ± amplitude_v), outside the "
                         f"device's {lim.u_min_v:g}..{lim.u_max_v:g} V; allowed: offset_v ± amplitude_v "
                         "within it")


def record_sweep(cfg: Config, device: Device) -> Recording:
    """Run the set-up and the sweep on ``device`` (opened and closed here).

    Parameters
    ----------
    cfg : Config
        Uses ``identification`` (the excitation); the period is the device's.
    device : Device

    Returns
    -------
    Recording
        The sweep only: u as applied and y, t = 0 at its start.
    """
    s = cfg.identification
    check_envelope(s, device)
    dt = float(device.dt_s)
    if s.band_hz[1] >= 0.5 / dt:
        raise LimitError(f"identification.band_hz upper end {s.band_hz[1]:g} Hz at or above Nyquist "
                         f"{0.5 / dt:g} Hz of the device (dt = {dt:g} s); allowed: below {0.45 / dt:g} Hz")
    setup, sweep = sweep_input(s, dt)
    limits = guard_limits(cfg, device)  # every output through the guard, from and back to safe_v
    u_cmd = np.concatenate([setup, sweep])
    refuse_outside(u_cmd, limits, "identification (set-up and sweep, offset_v ± amplitude_v)")
    run = drive_open_loop(device, u_cmd, limits)
    y, u = run.y_v[setup.size:], run.u_v[setup.size:]
    return Recording(u=np.asarray(u, dtype=float), y=np.asarray(y, dtype=float), dt_s=dt,
                     source=str(device.identity))


def identify_device(cfg: Config, device: Device, progress=None) -> Identification:
    """Record a sweep on ``device`` and identify the model from it (``progress(done, 2)`` per step)."""
    if progress is not None:
        progress(0, 2)
    recording = record_sweep(cfg, device)
    if progress is not None:
        progress(1, 2)
    ident = identify_recording(recording, cfg.identification)
    if progress is not None:
        progress(2, 2)
    return ident


def write_identify_folder(final_dir: Path, config_yaml: str, ident: Identification, *,
                          device: str, data: str | None = None) -> Path:
    """Write ``config.yaml``, ``traces.h5``, ``frf.h5`` and ``model.yaml`` atomically.

    Parameters
    ----------
    final_dir : Path
        New or empty folder.
    config_yaml : str
        Resolved config.
    ident : Identification
    device : str
        The device's identity, or ``file`` for ``--data``.
    data : str, optional
        The data file fitted (``--data``); default: this run's ``traces.h5``.
    """
    s = ident.settings
    attrs = {"device": device, "offset_v": s.offset_v, "amplitude_v": s.amplitude_v,
             "band_lo_hz": s.band_hz[0], "band_hi_hz": s.band_hz[1], "duration_s": s.duration_s,
             "settle_s": s.settle_s, "excitation": "logarithmic chirp, set-up ramp overshooting "
             "by amplitude_v (not recorded)" if data is None else f"from {data}"}
    with staged_run_dir(Path(final_dir)) as tmp:
        (tmp / "config.yaml").write_text(config_yaml)
        write_identify_traces(tmp / "traces.h5", ident.recording, config_yaml=config_yaml, attrs=attrs)
        write_frf(tmp / "frf.h5", ident, device)
        (tmp / "model.yaml").write_text(model_yaml(ident, device, data or "traces.h5"))
    return Path(final_dir)
