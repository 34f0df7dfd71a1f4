"""``track`` and ``reset``: real-time closed-loop sessions on a device, and clearing latched faults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, ControllerName, ControllerOpt, OmegaOpt, OutOpt, app, bounded, fail, load
from piezoctl.errors import PiezoctlError

DeviceOpt = Annotated[str, typer.Option(
    "--device", help="sim (virtual stage, unpaced), mock (the card's behaviour on a virtual clock: deterministic), "
                     "mock:realtime (the same on the host's clock: a dress rehearsal), or comedi:/dev/comedi0 "
                     "(the PCI-1716). Mock faults: mock:stall@5000/5000=0.002 (KIND@SAMPLE[/EVERY][=SECONDS]).")]


def _summary(result, controller: str, w: float) -> None:
    typer.echo(result.realtime)
    t = result.timing_us
    if t:
        typer.echo(f"timing: {result.samples} cycles, lateness p50 {t['lateness_p50']:.1f} µs, "
                   f"p99 {t['lateness_p99']:.1f} µs, max {t['lateness_max']:.1f} µs; compute p50 "
                   f"{t['compute_p50']:.1f} µs, p99 {t['compute_p99']:.1f} µs, max {t['compute_max']:.1f} µs; "
                   f"overruns {result.overruns}; missed outputs {result.missed}")
    m = result.metrics
    if m is not None:
        typer.echo(f"{controller} at {w:g} rad/s: MAE = {m.mae_um:.4f} µm (max |e| {m.max_abs_e_um:.3f} µm), "
                   f"u in {m.u_min_v:.2f}..{m.u_max_v:.2f} V")
    for note in result.notes:
        typer.echo(f"note: {note}")
    typer.echo(f"status: {result.status}")
    typer.echo(f"wrote {result.out_dir}")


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
    reset_fault: Annotated[bool, typer.Option(
        "--reset-fault", help="Clear this device's latched fault first.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No live view while the session runs.")] = False,
    out: OutOpt = None,
) -> None:
    """Run a closed-loop tracking session in real time at ΔT; streams traces.h5 and prints a timing summary."""
    from piezoctl.devices.base import open_device
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.io.rundir import default_run_dir
    from piezoctl.session.latch import describe, reset_faults
    from piezoctl.session.live import LiveView
    from piezoctl.session.supervisor import run_track

    try:
        cfg, text = load(config)
        dev = open_device(device, cfg)
        if reset_fault:
            for name, fault in reset_faults(cfg, dev.name).items():
                typer.echo(f"cleared latched fault of {describe(name, fault)}")
        w = cfg.reference.omega_rad_s[0] if omega is None else omega
        dur = cfg.reference.duration_s if duration is None else duration
        if hysteresis is None and (dev.capabilities.simulated or cfg.calibration.feedforward != "calibrated"):
            table, origin = load_or_calibrate(cfg, None)
        elif hysteresis is not None:
            table, origin = load_or_calibrate(cfg, hysteresis)
        else:
            table, origin = None, "none"
            typer.echo("warning: no --hysteresis: running without the static-hysteresis feedforward "
                       f"(calibrate on the device first: piezoctl calibrate --device {device})", err=True)
        folder = out or default_run_dir(cfg.source, "track", controller.value, f"w{w:g}")
        result = run_track(cfg, text, controller.value, w, dur, folder, device=dev, hysteresis=table,
                           feedforward_origin=origin, echo=typer.echo,
                           view=None if quiet else LiveView(echo=typer.echo))
    except PiezoctlError as exc:
        fail(exc)
    _summary(result, controller.value, w)
    if result.exit_code:
        typer.echo(f"error: session {result.status}", err=True)
        raise typer.Exit(code=result.exit_code)


@app.command()
def reset(
    config: ConfigArg = None,
    device: Annotated[str | None, typer.Option(
        "--device",
        help="Clear only this device's latch (e.g. mock, comedi:/dev/comedi0). Default: every device's.")] = None,
) -> None:
    """Clear latched faults so that the next session may start (names each latch it clears)."""
    from piezoctl.devices.base import open_device
    from piezoctl.session.latch import describe, latch_path, reset_faults

    try:
        cfg, _ = load(config)
        name = None if device is None else open_device(device, cfg).name
        cleared = reset_faults(cfg, name)
    except PiezoctlError as exc:
        fail(exc)
    if not cleared:
        typer.echo(f"no fault latched{'' if name is None else f' for {name}'} ({latch_path(cfg)})")
    for dev_name, fault in cleared.items():
        typer.echo(f"cleared latched fault of {describe(dev_name, fault)} ({latch_path(cfg)})")
