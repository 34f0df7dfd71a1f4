"""``compare``: the paper's comparison (Section 5, Table 2) as a parallel, resumable sweep."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, app, bounded, fail, load
from piezoctl.cli.check import warn_if_unstable
from piezoctl.cli.progress import make_progress
from piezoctl.cli.report_ahead import ReportAhead
from piezoctl.errors import PiezoctlError


def _describe(row: dict, names: list[str]) -> str:
    point = "".join(f", {n}={row[n]:g}" if isinstance(row[n], float) else f", {n}={row[n]}"
                    for n in names if row[n] is not None)
    return f"{row['controller']} at {row['omega_rad_s']:g} rad/s{point}"


def _report(result) -> dict:
    names = [a.name for a in result.plan.axes]
    return {
        "out": str(result.out), "ok": result.ok, "n_runs": len(result.rows), "computed": result.computed,
        "reused": result.reused, "executor": result.executor, "wall_s": round(result.wall_s, 3),
        "failed": [{"run": _describe(r, names), "key": r["key"], "status": r["status"], "reason": r["reason"]}
                   for r in result.failed],
        "above_threshold": [{"run": _describe(r, names), "key": r["key"], "mae_um": r["mae_um"],
                             "threshold_um": r["threshold_um"]} for r in result.above],
        "rows": result.rows,
    }


@app.command()
def compare(
    config: ConfigArg = None,
    omega: Annotated[str | None, typer.Option(
        "--omega", "-w", metavar="LIST",
        help="Angular velocities, rad/s, comma-separated (10,30,50). Default: the config's.",
        show_default=False)] = None,
    controllers: Annotated[str | None, typer.Option(
        "--controllers", "-c", metavar="LIST", help="Controllers, comma-separated (emk,observer,proposed). "
                                    "Default: every gain set of the config.", show_default=False)] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", "-d", callback=bounded("duration", "s", 1e-3, 3600.0),
        help="Run length, s (0.001..3600). Default: the config's.")] = None,
    sets: Annotated[list[str] | None, typer.Option(
        "--set", metavar="PATH=V1,V2,...",
        help="Sweep a config value: PATH=V1,V2,... (proposed.kp=3000,6000 is gains.proposed.kp; "
             "any dotted path such as stage.noise_v=0,1e-3). Repeat for a cartesian product.",
        show_default=False)] = None,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler", metavar="WHERE", help="Where runs execute: processes (a local process pool, default), serial, "
                            "local (a Dask LocalCluster) or tcp://HOST:PORT (a Dask scheduler).",
        show_default=False)] = None,
    workers: Annotated[int | None, typer.Option(
        "--workers", min=0, max=1024, metavar="N", help="Worker processes for processes/local (0: one per core).",
        show_default=False)] = None,
    traces: Annotated[str | None, typer.Option(
        "--traces", metavar="POLICY", help="Which runs keep their traces in traces.h5: all, none or first:N. "
                         "Default: all without a sweep, none with one.", show_default=False)] = None,
    fail_above: Annotated[float | None, typer.Option(
        "--fail-above", callback=bounded("fail-above", "µm", 1e-12, 1e6), metavar="MAE_UM",
        help="Fail (exit 1) when a run's MAE exceeds this, µm (overrides the config's thresholds).")] = None,
    hysteresis: Annotated[Path | None, typer.Option(
        "--hysteresis", exists=True, dir_okay=False,
        help="hysteresis.h5 from `calibrate` for every run. Default: calibrate each stage (cached).")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Compare folder: new, empty, or an earlier compare of the same config to resume. "
                      "Default: runs/<time>-<config>-compare.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print only the folder written.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print only a JSON summary with every row.")] = False,
    report: Annotated[bool, typer.Option("--report/--no-report",
                                         help="Write report.html and figures/ into the folder at the end.")] = True,
) -> None:
    """Run every controller at every ω (and sweep point) on the virtual stage; writes traces.h5 and mae.*.

    Resumable: a compare into the folder of an earlier one of the same config
    computes only the runs that are missing.  Exit code 1 when a run diverged,
    saturated or exceeded its MAE threshold.
    """
    with ReportAhead(quiet or as_json) if report else contextlib.nullcontext() as ahead:
        result = _compare(config, omega, controllers, duration, sets, scheduler, workers, traces, fail_above,
                          hysteresis, out, quiet, as_json)
        if ahead is not None:
            ahead.write(result.out)
    if not result.ok:
        raise typer.Exit(code=1)


def _compare(config, omega, controllers, duration, sets, scheduler, workers, traces, fail_above, hysteresis, out,
             quiet: bool, as_json: bool):
    """The compare itself and what it prints (the report follows in :func:`compare`)."""
    from piezoctl.cli.options import with_options

    progress = make_progress("compare", "runs", quiet or as_json)
    try:
        cfg, _ = load(config)
        cfg, origins = with_options(cfg, omegas=omega, controllers=controllers, duration_s=duration,
                                    sets=tuple(sets or ()), executor=scheduler, workers=workers,
                                    traces=traces, fail_above_um=fail_above)
        result = _run(cfg, origins, hysteresis, out, progress, warn=not (quiet or as_json),
                      remote_ok=scheduler is not None)  # a remote scheduler: command line only
    except PiezoctlError as exc:
        fail(exc)
    except KeyboardInterrupt:
        typer.echo("interrupted: the finished runs are kept; the same command resumes the compare", err=True)
        raise typer.Exit(code=130) from None
    finally:
        if progress is not None:
            progress.stop()
    for note in result.notes:
        typer.echo(note, err=True)
    if as_json:
        typer.echo(json.dumps(json.loads(_json_safe(_report(result)))))
    elif quiet:
        typer.echo(str(result.out))
    else:
        _print_summary(result)
    return result


def _run(cfg, origins, hysteresis: Path | None, out: Path | None, progress, warn: bool, remote_ok: bool):
    """Plan the compare, warn about unstable gain sets, run it into ``out`` (or a new folder)."""
    from piezoctl.batch.compare import prepare, run_compare
    from piezoctl.io.rundir import default_run_dir

    plan = prepare(cfg, origins, hysteresis)
    if warn:
        for name in plan.controllers:  # the config's own gain sets; sweep points are not checked
            warn_if_unstable(cfg, name)
    folder = out or default_run_dir(cfg.source, "compare")
    return run_compare(cfg, folder, plan=plan, hysteresis_file=hysteresis, progress=progress,
                       remote_ok=remote_ok)


def _print_summary(result) -> None:
    """The compare's plain-text result: counts, the tables, failures and runs above threshold."""
    from piezoctl.io.tables import to_text

    names = [a.name for a in result.plan.axes]
    how = f"{result.computed} computed on {result.executor}" if result.computed else "none computed"
    typer.echo(f"compare: {len(result.rows)} runs, {how}, {result.reused} reused from earlier parts, "
               f"in {result.wall_s:.1f} s")
    for t in result.tables:
        typer.echo("")
        typer.echo(to_text(t, max_rows=40))
    if len(result.tables) == 1 and names:
        typer.echo("(no run at the config's own values: the comparison with the paper is left out)")
    if result.failed:
        typer.echo("")
        typer.echo(f"{len(result.failed)} run(s) failed:")
        for r in result.failed:
            typer.echo(f"  {_describe(r, names)}: {r['status']}: {r['reason']}")
    if result.above:
        typer.echo("")
        typer.echo(f"{len(result.above)} run(s) above their MAE threshold:")
        for r in result.above:
            typer.echo(f"  {_describe(r, names)}: MAE {r['mae_um']:.4f} µm > {r['threshold_um']:g} µm")
    typer.echo(f"wrote {result.out} (config.yaml, traces.h5, mae.csv, mae.md, mae.json)")


def _json_safe(data) -> str:
    from piezoctl.io.parts import json_text

    return json_text(data)
