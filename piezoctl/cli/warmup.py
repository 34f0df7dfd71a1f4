"""``warm-up``: fill numba's cache and build the compiled fused loop, so no later command or worker compiles."""

from __future__ import annotations

import time

import typer

from piezoctl.cli.app import app


@app.command("warm-up")
def warm_up(
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print nothing."),
) -> None:
    """Compile the simulation kernels into numba's cache and ahead of time; `make install` runs it.

    The ahead-of-time copies (the fused loop, the open-loop drive) let later
    commands start without numba (~0.5-1 s each).  Where they cannot be built
    (no C compiler, say) everything still runs, through numba's JIT.
    """
    from piezoctl.sim.warmup import cache_is_cold, warm

    cold = cache_is_cold()
    t0 = time.perf_counter()
    done = warm()
    if quiet:
        return
    what = "compiled into numba's cache" if cold else "already in numba's cache, loaded"
    typer.echo(f"simulation kernels {what} in {done.jit_s:.1f} s")
    if done.aot_error is not None:
        typer.echo(f"warning: no ahead-of-time copy ({done.aot_error}); commands start numba's JIT "
                   "instead (~0.5-1 s slower to start, same results)", err=True)
    else:
        typer.echo(f"fused loop, open-loop drive and eq 6 lookup compiled ahead of time ({done.aot_s:.1f} s): "
                   "commands start without numba")
    typer.echo(f"warm-up done in {time.perf_counter() - t0:.1f} s")
