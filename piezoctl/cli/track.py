"""``track`` and ``reset``: real-time closed-loop sessions on a device, and clearing a latched fault."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, ControllerName, ControllerOpt, OmegaOpt, OutOpt, app, bounded, fail, load
from piezoctl.errors import PiezoctlError

DeviceOpt = Annotated[str, typer.Option(
    "--device", help="sim (virtual stage, unpaced), mock (virtual stage behind the real chain) "
                     "or comedi:/dev/comedi0 (the PCI-1716).")]


@app.command()
def track(
    config: ConfigArg = None,
    device: DeviceOpt = "sim",
    controller: ControllerOpt = ControllerName.proposed,
    omega: OmegaOpt = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", "-d", callback=bounded("duration", "s", 1e-3, 600.0),
        help="Session length, s (0.001..600). Default: the config's.")] = None,
    hysteresis: Annotated[Path | None, typer.Option(
        "--hysteresis", exists=True, dir_okay=False,
        help="hysteresis.h5 from `calibrate`. Default: the virtual stage's calibration (cached) for sim "
             "and mock, none for comedi.")] = None,
    overrun_budget: Annotated[int | None, typer.Option(
        "--overrun-budget", min=0, help="Overruns allowed after the start-up grace. Default: device.overrun_budget.")] = None,
    reset_fault: Annotated[bool, typer.Option("--reset-fault", help="Clear a latched fault first.")] = False,
    out: OutOpt = None,
) -> None:
    """Run a closed-loop tracking session in real time at ΔT; streams traces.h5 and prints a timing summary."""
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.io.rundir import default_run_dir
    from piezoctl.session.supervisor import reset_fault as clear_fault
    from piezoctl.session.supervisor import run_track

    try:
        cfg, text = load(config)
        if reset_fault:
            fault = clear_fault(cfg)
            if fault:
                typer.echo(f"cleared latched fault: {fault.get('reason')}")
        w = cfg.reference.omega_rad_s[0] if omega is None else omega
        dur = cfg.reference.duration_s if duration is None else duration
        if hysteresis is None and (device.partition(":")[0] in ("sim", "mock")
                                   or cfg.calibration.feedforward != "calibrated"):
            table, origin = load_or_calibrate(cfg, None)
        elif hysteresis is not None:
            table, origin = load_or_calibrate(cfg, hysteresis)
        else:
            table, origin = None, "none"
            typer.echo("warning: no --hysteresis: running without the static-hysteresis feedforward "
                       f"(calibrate on the device first: piezoctl calibrate --device {device})", err=True)
        folder = out or default_run_dir(cfg.source, "track", controller.value, f"w{w:g}")
        result = run_track(cfg, text, controller.value, w, dur, folder, device=device, hysteresis=table,
                           feedforward_origin=origin, echo=typer.echo, overrun_budget=overrun_budget)
    except PiezoctlError as exc:
        fail(exc)
    typer.echo(result.realtime)
    t = result.timing_us
    if t:
        typer.echo(f"timing: {result.samples} cycles, lateness p50 {t['lateness_p50']:.1f} µs, "
                   f"p99 {t['lateness_p99']:.1f} µs, max {t['lateness_max']:.1f} µs; compute p50 "
                   f"{t['compute_p50']:.1f} µs, p99 {t['compute_p99']:.1f} µs, max {t['compute_max']:.1f} µs; "
                   f"overruns {result.overruns}")
    m = result.metrics
    if m is not None:
        typer.echo(f"{controller.value} at {w:g} rad/s: MAE = {m.mae_um:.4f} µm (max |e| {m.max_abs_e_um:.3f} µm), "
                   f"u in {m.u_min_v:.2f}..{m.u_max_v:.2f} V")
    for note in result.notes:
        typer.echo(f"note: {note}")
    typer.echo(f"status: {result.status}")
    typer.echo(f"wrote {result.out_dir}")
    if result.exit_code:
        typer.echo(f"error: session {result.status}", err=True)
        raise typer.Exit(code=result.exit_code)


@app.command()
def reset(config: ConfigArg = None) -> None:
    """Clear a latched fault so that the next session may start (prints what was latched)."""
    from piezoctl.session.supervisor import latch_path, reset_fault

    try:
        cfg, _ = load(config)
        fault = reset_fault(cfg)
    except PiezoctlError as exc:
        fail(exc)
    if fault is None:
        typer.echo(f"no fault latched ({latch_path(cfg)})")
    else:
        typer.echo(f"cleared latched fault from {fault.get('time_utc')}: {fault.get('reason')} (run {fault.get('run')})")
