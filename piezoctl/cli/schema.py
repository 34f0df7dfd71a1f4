"""``piezoctl schema``: the JSON Schema of a config, for editors and other tools."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from piezoctl.cli.app import app


@app.command()
def schema(
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Write the schema to this file instead of stdout.",
                                             dir_okay=False)] = None,
) -> None:
    """Print the JSON Schema of a config file (point your editor's YAML language server at it)."""
    import json

    from piezoctl.config.inputs import json_schema

    text = json.dumps(json_schema(), indent=2, ensure_ascii=False) + "\n"
    if out is None:
        typer.echo(text, nl=False)
        return
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        typer.echo(f"error: cannot write {out}: {exc.strerror or exc}", err=True)
        raise typer.Exit(code=2) from None
    typer.echo(f"wrote {out}")
