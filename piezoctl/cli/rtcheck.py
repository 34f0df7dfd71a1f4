"""``rtcheck``: measure whether a real-time session at ΔT holds on this machine (cyclictest-like)."""

from __future__ import annotations

from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, app, bounded, fail, load
from piezoctl.errors import PiezoctlError


@app.command()
def rtcheck(
    config: ConfigArg = None,
    duration: Annotated[float, typer.Option(
        "--duration", "-d", callback=bounded("duration", "s", 0.1, 3600.0),
        help="How long to measure, s (0.1..3600).")] = 10.0,
) -> None:
    """Run the session's pacer at ΔT with its real-time requests; print latency, missed ticks and a verdict.

    Exit code 0: a session at this ΔT holds under the hardware late-cycle policy; 1: it would not.
    """
    from piezoctl.session.rtcheck import run_rtcheck

    try:
        cfg, _ = load(config)
        typer.echo(f"rtcheck: ΔT = {cfg.dt_s * 1e6:g} µs for {duration:g} s ...")
        res = run_rtcheck(cfg, duration)
    except PiezoctlError as exc:
        fail(exc)
    except OSError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None
    lat, cyc = res.latency_us, res.cycle_us
    typer.echo(res.granted)
    typer.echo(f"wake-up latency over {res.ticks} ticks: p50 {lat['p50']:.1f} µs, p99 {lat['p99']:.1f} µs, "
               f"p99.9 {lat['p99.9']:.1f} µs, max {lat['max']:.1f} µs")
    typer.echo(f"cycle (controller + guard): p50 {cyc['p50']:.1f} µs, p99 {cyc['p99']:.1f} µs, max {cyc['max']:.1f} µs")
    typer.echo(f"ticks that would have missed their output: {res.missed} ({res.missed / res.ticks:.3%}), "
               f"longest run {res.longest_run}")
    typer.echo(res.policy)
    if res.passed:
        typer.echo(f"verdict: PASS: a session at ΔT = {res.dt_us:g} µs holds on this machine")
        return
    typer.echo(f"verdict: FAIL: a session at ΔT = {res.dt_us:g} µs would abort here ({res.broken})")
    typer.echo("remedies:")
    for r in res.remedies:
        typer.echo(f"  - {r}")
    raise typer.Exit(code=1)
