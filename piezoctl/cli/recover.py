"""``recover``: rebuild the trace of a session that was killed before it could close its files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import app, fail
from piezoctl.errors import DataError, PiezoctlError


@app.command()
def recover(
    run_dir: Annotated[Path, typer.Argument(
        help="Run folder of a track session (or its traces.h5).", show_default=False)],
) -> None:
    """Rebuild traces.h5 of a killed session from its journal; marks it `interrupted: recovered`. Idempotent."""
    from piezoctl.io.journal import journal_path
    from piezoctl.io.stream import recover_run

    try:
        path = run_dir / "traces.h5" if run_dir.is_dir() else run_dir
        if not path.exists() and not journal_path(path).exists():
            raise DataError(f"{run_dir}: no traces.h5 or traces.journal there; allowed: the run folder of a "
                            "track session")
        r = recover_run(path)
    except PiezoctlError as exc:
        fail(exc)
    for name, n in r.samples.items():
        t = r.t_last_s[name]
        upto = f"up to t = {t:.4f} s" if n else "none"
        typer.echo(f"{name}: {n} samples {upto} ({r.action}); status: {r.status}")
    typer.echo(f"trace: {r.path}")
