"""``calibrate`` and ``simulate``: experiments on the virtual stage."""

from __future__ import annotations

import contextlib
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, ControllerName, ControllerOpt, OmegaOpt, OutOpt, app, bounded, fail, load
from piezoctl.cli.check import warn_if_memory_grows, warn_if_unstable
from piezoctl.cli.progress import make_progress
from piezoctl.cli.report_ahead import ReportAhead
from piezoctl.errors import PiezoctlError


@app.command()
def calibrate(
    config: ConfigArg = None,
    device: Annotated[str, typer.Option(
        "--device", help="sim (default), mock or comedi:/dev/comedi0.")] = "sim",
    out: OutOpt = None,
    model: Annotated[Path | None, typer.Option(
        "--model", exists=True, dir_okay=False,
        help="model.yaml from `identify`: calibrate with its a1, a2 and write a merged model.yaml "
             "whose b = a2·|Aout/Ain| is the calibration's large-signal gain.")] = None,
) -> None:
    """Calibrate the static hysteresis (eq 5-7) with a 1 rad/s open-loop loop; writes hysteresis.h5."""
    from piezoctl.experiment.calibrate import calibrate as run_calibration
    from piezoctl.io.hysteresis_file import save_hysteresis
    from piezoctl.io.rundir import check_new_dir, default_run_dir, staged_run_dir

    merged = None
    try:
        if out is not None:
            check_new_dir(out)  # before calibrating: a bad --out costs nothing
        cfg, text = load(config)
        progress = make_progress("calibrate", "open-loop iterations", False)
        dev = None
        if device != "sim":
            from piezoctl.devices import open_device

            dev = open_device(device, cfg)
        if model is not None:
            from piezoctl.experiment.merge_model import merge_model, merged_model_yaml

            merged = merge_model(cfg, model, dev)
            result = merged.calibration
            cfg = replace(cfg, model=merged.merged)
        else:
            result = run_calibration(cfg, dev, progress=progress)
        folder = out or default_run_dir(cfg.source, "calibrate")
        with staged_run_dir(folder) as tmp:
            (tmp / "config.yaml").write_text(text)
            save_hysteresis(tmp / "hysteresis.h5", result.hysteresis, result.u_loop_v, result.y_loop_v)
            if merged is not None:
                (tmp / "model.yaml").write_text(merged_model_yaml(merged, str(folder / "hysteresis.h5")))
    except PiezoctlError as exc:
        fail(exc)
    except KeyboardInterrupt:
        typer.echo("interrupted: nothing was written", err=True)
        raise typer.Exit(code=130) from None
    h = result.hysteresis
    typer.echo(f"A_in = {h.a_in_v:.4f} V, A_out = {h.a_out_v * 10:.4f} µm ({h.a_out_v:.4f} V), "
               f"|A_out/A_in| = {h.a_out_v / h.a_in_v:.4f} (b/a2 = {cfg.model.static_gain:.4f})")
    typer.echo(f"loop width = {100 * result.loop_width_frac:.1f} % of the output range; "
               f"input {result.u_lo_v:.3f}..{result.u_lo_v + result.u_span_v:.3f} V "
               f"({result.iterations} iterations; {result.periods_averaged} steady periods averaged)")
    typer.echo(f"model (8) vs stage loop: max error {result.model_error_um:.3f} µm")
    if merged is not None:
        i, m = merged.identified, merged.merged
        typer.echo(f"merged model: a1 = {m.a1:.6g} 1/s and a2 = {m.a2:.6g} 1/s^2 kept from {i.source}; "
                   f"b = {i.b:.6g} -> {m.b:.6g} V/s^2 per V ({merged.b_ratio:.4g} x) = a2·|Aout/Ain|")
        typer.echo(f"  why: identify's b is the small-signal gain of its sweep; eq 7 needs the gain of the "
                   f"loop the feedforward cancels. Model (8) misses that loop by {merged.error_identified_um:.3f} "
                   f"µm with identify's b and {merged.error_merged_um:.3f} µm with the merged one")
        typer.echo(f"wrote {folder / 'model.yaml'} (use it with  model: {folder / 'model.yaml'})")
    typer.echo(f"wrote {folder / 'hysteresis.h5'}")


@app.command()
def simulate(
    config: ConfigArg = None,
    controller: ControllerOpt = ControllerName.proposed,
    omega: OmegaOpt = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", "-d", callback=bounded("duration", "s", 1e-3, 3600.0),
        help="Run length, s (0.001..3600). Default: the config's.")] = None,
    hysteresis: Annotated[Path | None, typer.Option(
        "--hysteresis", exists=True, dir_okay=False,
        help="hysteresis.h5 from `calibrate`. Default: calibrate (cached).")] = None,
    out: OutOpt = None,
    report: Annotated[bool, typer.Option("--report/--no-report",
                                         help="Write report.html and figures/ into the run folder.")] = True,
) -> None:
    """Run one closed-loop tracking run on the virtual stage; prints the MAE and writes traces.h5."""
    with ReportAhead(quiet=False) if report else contextlib.nullcontext() as ahead:
        folder = _simulate(config, controller.value, omega, duration, hysteresis, out)
        if ahead is not None:
            ahead.write(folder)


def _simulate(config, controller: str, omega: float | None, duration: float | None, hysteresis: Path | None,
              out: Path | None) -> Path:
    """The run itself and what it prints; returns its folder (the report follows in :func:`simulate`)."""
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.io.rundir import check_new_dir, default_run_dir
    from piezoctl.sim.run_folder import write_tracking_folder
    from piezoctl.sim.tracking import run_tracking

    target: Path | None = out  # where the run goes, once known (for the Ctrl-C message)
    try:
        if out is not None:
            check_new_dir(out)  # before computing: a bad --out costs nothing
        cfg, text = load(config)
        warn_if_unstable(cfg, controller)
        w = cfg.reference.omega_rad_s[0] if omega is None else omega
        warn_if_memory_grows(cfg, controller, w)
        table, origin = load_or_calibrate(cfg, hysteresis)
        result = run_tracking(cfg, controller, w, table, duration)
        folder = target = out or default_run_dir(cfg.source, controller, f"w{w:g}")
        write_tracking_folder(folder, text, [result], kind="simulate", hysteresis=table,
                              extra_attrs={"feedforward": origin})
    except PiezoctlError as exc:
        fail(exc)
    except KeyboardInterrupt:
        kept = target is not None and (target / "traces.h5").exists()
        typer.echo(f"interrupted: {target} was written whole" if kept else
                   "interrupted: nothing was written", err=True)
        raise typer.Exit(code=130) from None
    m = result.metrics
    typer.echo(f"{controller} at {w:g} rad/s, {result.attrs['duration_s']:g} s: "
               f"MAE = {m.mae_um:.4f} µm (last period {m.mae_last_period_um:.4f} µm, "
               f"max |e| {m.max_abs_e_um:.3f} µm), u in {m.u_min_v:.2f}..{m.u_max_v:.2f} V")
    if m.mae_true_um is not None:
        typer.echo(f"  (MAE of the ADC reading; of the true, noise-free position: {m.mae_true_um:.4f} µm, "
                   f"last period {m.mae_true_last_period_um:.4f} µm)")
    typer.echo(f"wrote {folder}")
    return folder
