"""``identify``: a swept-sine experiment, or a recording, to the model every other command uses."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, OutOpt, app, bounded, fail, load
from piezoctl.cli.progress import make_progress
from piezoctl.errors import PiezoctlError


def _delay(value: str | None):
    """``--delay``: seconds ≥ 0, or ``fit``."""
    if value is None or value == "fit":
        return value
    try:
        x = float(value)
    except ValueError:
        raise typer.BadParameter(f"delay = {value!r}; allowed: a delay in s (>= 0) or 'fit'") from None
    if not (x >= 0 and x < 1.0):
        raise typer.BadParameter(f"delay = {value} s; allowed: 0 <= delay < 1 s, or 'fit'")
    return x


@app.command()
def identify(
    config: ConfigArg = None,
    device: Annotated[str | None, typer.Option(
        "--device", help="Device to drive: sim (the virtual stage, default), mock, comedi:/dev/comediN.")] = None,
    data: Annotated[Path | None, typer.Option(
        "--data", help="Fit a recording instead of running the experiment: HDF5 (traces.h5 of identify, or "
                       "datasets t, u, y), CSV with a header t,u,y, or MATLAB .mat (v4-v7.3) with variables "
                       "t, u, y. t in s (or t_ms, or a scalar dt), u in V, y in sensor V (or y_um in µm).")] = None,
    order: Annotated[int | None, typer.Option(
        "--order", callback=bounded("order", "poles", 1, 12), help="Number of poles (2: eq 4).")] = None,
    zeros: Annotated[int | None, typer.Option(
        "--zeros", callback=bounded("zeros", "zeros", 0, 11), help="Number of zeros (< order).")] = None,
    delay: Annotated[str | None, typer.Option(
        "--delay", callback=_delay,
        help="Input delay in s (fixed), or 'fit' to estimate it. Default: the config's.")] = None,
    band: Annotated[tuple[float, float] | None, typer.Option(
        "--band", help="Sweep and fit band LO HI, Hz. Default: the config's (1 2000).")] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", "-d", callback=bounded("duration", "s", 0.01, 3600.0),
        help="Sweep length, s (0.01..3600). Default: the config's (20).")] = None,
    out: OutOpt = None,
) -> None:
    """Identify G(s) = b/(s^2 + a1 s + a2) (or n poles, m zeros, a delay) from a 0.1 V swept sine.

    Writes model.yaml (refer to it with `model: <run>/model.yaml`), frf.h5 (H1, coherence, fit),
    traces.h5 (the sweep) and config.yaml.
    """
    from piezoctl.config import dump_config
    from piezoctl.devices import open_device
    from piezoctl.errors import ConfigError
    from piezoctl.experiment.identify import identify_device, write_identify_folder
    from piezoctl.identify.datafile import load_recording
    from piezoctl.identify.pipeline import identify_recording
    from piezoctl.io.rundir import check_new_dir, default_run_dir

    try:
        if out is not None:
            check_new_dir(out)  # before the sweep: a bad --out costs nothing
        cfg, _ = load(config)
        s = cfg.identification
        changes: dict[str, object] = {}
        if order is not None:
            changes["order"] = order
        if zeros is not None:
            changes["zeros"] = zeros
        if delay == "fit":
            changes["fit_delay"] = True
        elif delay is not None:
            changes.update(delay_s=delay, fit_delay=False)
        if band is not None:
            if not 0 < band[0] < band[1]:
                raise ConfigError(f"--band = {band[0]:g} {band[1]:g} Hz; allowed: 0 < LO < HI")
            changes["band_hz"] = (float(band[0]), float(band[1]))
        if duration is not None:
            changes["duration_s"] = duration
        s = replace(s, **changes)
        if s.zeros >= s.order:
            raise ConfigError(f"zeros = {s.zeros} with order = {s.order}; allowed: 0 <= zeros < order")
        cfg = replace(cfg, identification=s)
        text = dump_config(cfg)
        if data is not None:
            if device is not None:
                raise ConfigError("--data and --device given; allowed: one of them")
            ident = identify_recording(load_recording(data), s)
            who = "file"
        else:
            dev = open_device(device or "sim", cfg)
            ident = identify_device(cfg, dev, make_progress("identify (sweep, fit)", "steps", False))
            who = str(dev.identity)
        folder = out or default_run_dir(cfg.source, "identify")
        write_identify_folder(folder, text, ident, device=who, data=None if data is None else str(data))
    except PiezoctlError as exc:
        fail(exc)
    _print(ident, who, folder)


def _print(ident, who: str, folder: Path) -> None:
    import numpy as np

    rec, frf, fit = ident.recording, ident.frf, ident.fit
    m = fit.model
    typer.echo(f"identified from {rec.source} ({rec.u.size} samples, {rec.duration_s:g} s at "
               f"dt = {rec.dt_s:g} s), band {frf.band_hz[0]:g}..{frf.band_hz[1]:g} Hz")
    if ident.is_eq4:
        typer.echo(f"  a1 = {ident.a1:.6g} ± {ident.a1_se:.2g} 1/s, a2 = {ident.a2:.6g} ± {ident.a2_se:.2g} 1/s^2, "
                   f"b = {ident.b:.6g} ± {ident.b_se:.2g} V/s^2 per V")
    else:
        typer.echo(f"  num = [{', '.join(f'{v:.6g}' for v in m.num)}], den = [{', '.join(f'{v:.6g}' for v in m.den)}]")
    res = ", ".join(f"{wn:.6g} rad/s ({wn / (2 * np.pi):.4g} Hz, ζ = {z:.3g})" for wn, z in m.resonances())
    typer.echo(f"  modes: {res}; static gain {ident.static_gain:.5g} V/V; delay {m.delay_s:.3g} s"
               + (f" ± {fit.delay_se_s:.2g} s" if ident.settings.fit_delay else ""))
    gate = max(ident.settings.min_coherence, frf.coherence_limit)
    typer.echo(f"  fit {ident.fit_percent:.2f} % (time domain, NRMSE), {fit.frf_fit_percent:.2f} % (FRF); "
               f"worst coherence {ident.worst_coherence:.3g}; fitted {int(fit.used.sum())} of {frf.freq_hz.size} "
               f"points with coherence >= {gate:.3g} ({100 * fit.coverage:.0f} % of the band)")
    typer.echo(f"  H1 from {frf.averages} segments of {frf.segment} samples covering all {rec.u.size} samples "
               f"({frf.averages_effective:.1f} independent averages; noise passes coherence {frf.coherence_limit:.3g} "
               "with probability 1e-3)"
               + ("; refined on the recorded input in the time domain (output error), whose standard errors "
                  "are given" if ident.refined else "; time-domain refinement not kept"))
    for w in ident.warnings:
        typer.echo(f"warning: {w}", err=True)
    typer.echo(f"wrote {folder / 'model.yaml'} (device: {who})")
