"""``tune``: search a gain set for the lowest MAE; writes a gain-set file configs can refer to."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, ControllerName, OutOpt, app, bounded, fail, load
from piezoctl.cli.progress import Progress, make_progress
from piezoctl.errors import PiezoctlError


@app.command()
def tune(
    config: ConfigArg = None,
    controller: Annotated[ControllerName, typer.Option(
        "--controller", "-c", help="Gain set to tune.")] = ControllerName.proposed,
    budget: Annotated[int, typer.Option("--budget", min=20, max=100000,
                                        help="Evaluations to spend (each runs one tracking run per ω).")] = 300,
    omega: Annotated[str | None, typer.Option(
        "--omega", "-w", help="Comma-separated ω to tune for, rad/s. Default: the config's.")] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", "-d", callback=bounded("duration", "s", 1e-2, 600.0),
        help="Run length, s. Default: the config's.")] = None,
    scheduler: Annotated[str, typer.Option(
        "--scheduler",
        help="processes (default), serial, local (a Dask LocalCluster) or tcp://HOST:PORT.")] = "processes",
    workers: Annotated[int, typer.Option("--workers", min=0, max=1024, help="Worker processes; 0: one per core.")] = 0,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the search.")] = 0,
    out: OutOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress on stderr.")] = False,
) -> None:
    """Tune a gain set by differential evolution on the virtual stage, subject to `check` and the amplifier envelope."""
    from piezoctl.batch.executors import make_executor, ordered_map
    from piezoctl.batch.tune import tune as run_tune
    from piezoctl.cli.options import parse_omegas
    from piezoctl.config import gain_set_to_dict
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.experiment.check import check_gain_set
    from piezoctl.io.rundir import default_run_dir, staged_run_dir

    try:
        cfg, text = load(config)
        omegas = parse_omegas(omega) if omega else None
        table, _ = load_or_calibrate(cfg)
        executor = make_executor(scheduler, workers, remote_ok=True)  # --scheduler: the command line
        progress = make_progress("tune", "evaluations", quiet)
        try:
            result = run_tune(cfg, controller.value, table, budget=budget, omegas=omegas, duration_s=duration,
                              seed=seed, workers=counted_map(ordered_map(executor), progress, budget))
        finally:
            executor.close()
            if progress is not None:
                progress.stop()
        tuned_cfg = _with(cfg, result.after)
        verdict = check_gain_set(tuned_cfg, controller.value)
        folder = out or default_run_dir(cfg.source, "tune", controller.value)
        name = f"gains-{controller.value}.yaml"
        header = "".join([
            f"# {controller.value} gain set tuned by `piezoctl tune` ({result.evaluations} evaluations)\n",
            f"# omega_rad_s: {', '.join(f'{w:g}' for w in result.omegas)}\n",
            f"# MAE before (config's set), um: {', '.join(f'{m:.4f}' for m in result.mae_before_um)}\n",
            f"# MAE after, um: {', '.join(f'{m:.4f}' for m in result.mae_after_um)}\n",
            f"# spectral radius {verdict.spectral_radius:.4f} (nominal), "
            f"{verdict.spectral_radius_true_plant:.4f} (stage's plant)\n",
            f"# use it in a config as  gains: {{{controller.value}: {name}}}\n",
        ])
        import yaml  # only when writing (its import is ~15 ms of every command's start)

        body = {"controller": controller.value, **gain_set_to_dict(result.after)}
        with staged_run_dir(folder) as tmp:
            (tmp / "config.yaml").write_text(text)
            (tmp / name).write_text(header + yaml.safe_dump(body, sort_keys=False))
            (tmp / "tune.json").write_text(json.dumps({
                "controller": controller.value, "omega_rad_s": list(result.omegas),
                "evaluations": result.evaluations, "mae_before_um": result.mae_before_um,
                "mae_after_um": result.mae_after_um, "before": gain_set_to_dict(result.before),
                "after": gain_set_to_dict(result.after), "spectral_radius": verdict.spectral_radius,
                "spectral_radius_true_plant": verdict.spectral_radius_true_plant, "stable": verdict.ok,
            }, indent=2))
    except PiezoctlError as exc:
        fail(exc)
    for w, b, a in zip(result.omegas, result.mae_before_um, result.mae_after_um, strict=True):
        typer.echo(f"{controller.value} at {w:g} rad/s: MAE {b:.4f} µm -> {a:.4f} µm")
    tuned = gain_set_to_dict(result.after).items()
    typer.echo(f"tuned set: {', '.join(f'{k} = {v:.6g}' for k, v in tuned if isinstance(v, float))}")
    typer.echo(f"check: {'STABLE' if verdict.ok else 'UNSTABLE'}, spectral radius {verdict.spectral_radius:.4f}")
    typer.echo(f"wrote {Path(folder) / name}")


def counted_map(map_fn: Callable, progress: Progress | None, budget: int) -> Callable:
    """``map_fn`` reporting the evaluations done so far to ``progress`` (of about ``budget``).

    The search evaluates one generation per call.  Its total, for the ETA, is
    estimated from the first generation's size as :func:`piezoctl.batch.tune.tune`
    sizes the search (``budget // generation - 1`` generations after the
    first, at least one); it never shows less than what is done.
    """
    if progress is None:
        return map_fn
    done, total = [0], [budget]
    progress(0, budget)

    def _map(fn: Callable, iterable: Iterable) -> list:
        out = map_fn(fn, iterable)
        if done[0] == 0 and out:
            total[0] = len(out) * (max(1, budget // len(out) - 1) + 1)
        done[0] += len(out)
        total[0] = max(total[0], done[0])
        progress(done[0], total[0])
        return out

    return _map


def _with(cfg, gains):
    import dataclasses

    return dataclasses.replace(cfg, gains={**cfg.gains, gains.controller: gains})
