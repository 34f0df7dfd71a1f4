"""Tables as text, Markdown, CSV and JSON: the MAE tables of ``compare``.

A :class:`Table` is a header and rows of cells (str, int, float or None).
Numbers are formatted once, by the column's format, so that the printed
table, ``mae.md`` and ``mae.csv`` agree; ``mae.json`` keeps full precision.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from piezoctl.io.parts import atomic_write, json_text

#: How an empty or missing cell is shown.
MISSING = "–"


@dataclass
class Table:
    """A titled table.

    Attributes
    ----------
    header : list of str
    rows : list of list
        Cells: str, int, float (formatted by ``formats``) or None (shown as –).
    title : str
    formats : dict of int to str
        Column index -> format spec for floats (default ``.4g``).
    notes : list of str
        Lines printed under the table.
    """

    header: list[str]
    rows: list[list]
    title: str = ""
    formats: dict[int, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def cell(self, col: int, value) -> str:
        """One cell as text."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return MISSING
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, float):
            return format(value, self.formats.get(col, ".4g"))
        return str(value)

    def cells(self) -> list[list[str]]:
        """All rows as text."""
        return [[self.cell(i, v) for i, v in enumerate(row)] for row in self.rows]


def _numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def to_text(table: Table, max_rows: int | None = None) -> str:
    """Aligned plain text: text columns left, numeric columns right.

    Parameters
    ----------
    table : Table
    max_rows : int, optional
        Show at most this many rows and say how many were left out.
    """
    rows = table.cells()
    shown = rows if max_rows is None else rows[:max_rows]
    widths = [max([len(h)] + [len(r[i]) for r in shown]) for i, h in enumerate(table.header)]
    right = [any(_numeric(r[i]) for r in shown) and all(_numeric(r[i]) or r[i] in (MISSING, "")
                                                          for r in shown) for i in range(len(widths))]

    def line(cells: Sequence[str]) -> str:
        parts = [c.rjust(w) if r else c.ljust(w) for c, w, r in zip(cells, widths, right, strict=True)]
        return "  ".join(parts).rstrip()

    out = [table.title] if table.title else []
    out.append(line(table.header))
    out.append("  ".join("-" * w for w in widths))
    out += [line(r) for r in shown]
    if len(shown) < len(rows):
        out.append(f"... {len(rows) - len(shown)} more rows")
    out += table.notes
    return "\n".join(out)


def to_markdown(table: Table) -> str:
    """A GitHub-flavoured Markdown table, with the title as a heading."""
    rows = table.cells()

    def esc(c: str) -> str:
        return c.replace("|", "\\|")

    out = [f"## {table.title}", ""] if table.title else []
    out.append("| " + " | ".join(map(esc, table.header)) + " |")
    out.append("|" + "|".join("---" for _ in table.header) + "|")
    out += ["| " + " | ".join(map(esc, r)) + " |" for r in rows]
    if table.notes:
        out += [""] + table.notes
    return "\n".join(out) + "\n"


def to_csv(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """CSV text (full precision: floats as ``repr``, None as an empty cell)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow(["" if v is None else repr(v) if isinstance(v, float) else v for v in row])
    return buf.getvalue()


def write_tables(folder: Path, stem: str, header: Sequence[str], rows: Sequence[Sequence],
                 markdown: Sequence[Table], document: dict) -> list[Path]:
    """Write ``<stem>.csv``, ``<stem>.md`` and ``<stem>.json`` atomically.

    Parameters
    ----------
    folder : Path
    stem : str
        ``mae``.
    header, rows
        The per-run table, written as CSV.
    markdown : sequence of Table
        The tables of the Markdown file, in order.
    document : dict
        Written as JSON.

    Returns
    -------
    list of Path
        The files written.
    """
    folder = Path(folder)
    paths = [folder / f"{stem}.csv", folder / f"{stem}.md", folder / f"{stem}.json"]
    atomic_write(paths[0], to_csv(header, rows))
    atomic_write(paths[1], "\n".join(to_markdown(t) for t in markdown))
    atomic_write(paths[2], json_text(document))
    return paths
