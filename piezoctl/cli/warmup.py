"""``warm-up``: fill numba's on-disk cache now, so no later command or worker compiles."""

from __future__ import annotations

import time

import typer

from piezoctl.cli.app import app


@app.command("warm-up")
def warm_up(
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print nothing."),
) -> None:
    """Compile (first time) or load the simulation kernels into numba's cache; `make install` runs it."""
    from piezoctl.sim.warmup import cache_is_cold, warm

    cold = cache_is_cold()
    t0 = time.perf_counter()
    warm()
    if not quiet:
        what = "compiled into numba's cache" if cold else "already in numba's cache, loaded"
        typer.echo(f"simulation kernels {what} in {time.perf_counter() - t0:.1f} s")
