"""The report page: one self-contained HTML file (inline CSS, images as data URIs).

The page needs no network and no file beside it: every figure is embedded as
a ``data:`` URI, and also linked to its file in ``figures/`` for print.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone

from piezoctl import __version__
from piezoctl.paper import paper_mae_um
from piezoctl.report.loaders import RunFolder
from piezoctl.report.style import display_name
from piezoctl.units import UM_PER_V

CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',sans-serif;margin:0 auto;
max-width:1100px;padding:1em 2em;color:#222;line-height:1.4}
h1{font-size:1.5em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f2f2f2}
td.l,th.l{text-align:left}tr.bad td{background:#fdecea}
.status{padding:.6em 1em;border-radius:4px;font-weight:bold;font-size:1.15em;margin:.6em 0}
.ok{background:#e6f4ea;border:1px solid #7cc08a}.warn{background:#fdecea;border:1px solid #e08a80}
figure{margin:1.2em 0;page-break-inside:avoid}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#444}pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.85em}
.note{color:#555;font-size:.9em}
"""


@dataclass
class FigureEntry:
    """A figure on the page.

    Attributes
    ----------
    section : str
        Heading it goes under.
    name : str
        File stem in figures/.
    caption : str
    data_uri : str
        The image, embedded.
    file : str
        Path of the saved figure relative to the page.
    """

    section: str
    name: str
    caption: str
    data_uri: str
    file: str


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(v, digits: int = 4) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return "–" if v is None else _e(v)
    return f"{v:.{digits}g}"


def provenance_table(rf: RunFolder) -> str:
    """Kind, version, device, date and the run's own attributes as an HTML table."""
    a = rf.root_attrs
    rows = [("run folder", str(rf.path)), ("kind", rf.kind), ("device", rf.device),
            ("piezoctl version (run)", a.get("piezoctl_version", "unknown")),
            ("created (UTC)", a.get("created_utc", "unknown"))]
    if rf.status is not None:
        rows.append(("status", rf.status))
    skip = {"config_yaml", "piezoctl_version", "created_utc", "kind", "status", "device"}
    rows += [(k, v) for k, v in sorted(a.items()) if k not in skip]
    if rf.hysteresis is not None:
        h = rf.hysteresis
        rows += [("calibration |A_in|", f"{h.a_in_v:.5g} V"), ("calibration |A_out|", f"{UM_PER_V * h.a_out_v:.5g} µm"),
                 ("calibration ω", f"{h.omega_rad_s:g} rad/s")]
        rows += [(f"calibration {k[5:]}", v) for k, v in sorted(h.attrs.items())
                 if k.startswith("meta_") and k not in ("meta_omega_rad_s",)]
    rows.append(("report made by", f"piezoctl {__version__}, "
                 f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}"))
    body = "".join(f"<tr><th class=l>{_e(k)}</th><td class=l>{_num(v, 6) if isinstance(v, float) else _e(v)}</td></tr>"
                   for k, v in rows)
    return f"<table class=provenance>{body}</table>"


def mae_table(rows: Sequence[dict]) -> str:
    """Every MAE row, with the paper's simulated (Section 5) and experimental (Table 2) values beside ours."""
    head = ("<tr><th class=l>run</th><th class=l>controller</th><th>ω (rad/s)</th><th>MAE, this run (µm)</th>"
            "<th>paper, simulation (µm)</th><th>paper, experiment (µm)</th><th>this / paper experiment</th>"
            "<th>RMSE (µm)</th><th>max |e| (µm)</th><th>MAE last period (µm)</th><th>u range (V)</th>"
            "<th class=l>status</th></tr>")
    body = []
    order = {"emk": 0, "observer": 1, "proposed": 2}
    for r in sorted(rows, key=lambda r: (float(r["omega_rad_s"]), order.get(str(r["controller"]), 9),
                                         str(r.get("key", "")))):
        c, w = str(r["controller"]), float(r["omega_rad_s"])
        sim, exp = paper_mae_um("simulated", c, w), paper_mae_um("experimental", c, w)
        mae = r.get("mae_um")
        ratio = mae / exp if isinstance(mae, (int, float)) and exp else None
        status = str(r.get("status", "ok"))
        u = (f"{_num(r.get('u_min_v'), 3)} .. {_num(r.get('u_max_v'), 3)}"
             if r.get("u_min_v") is not None else "–")
        cls = "" if status in ("ok", "completed") else " class=bad"
        name = r.get("traces_group") or r.get("key", "")  # compare's group name reads better than its hash
        body.append(f"<tr{cls}><td class=l>{_e(name)}</td><td class=l>{_e(display_name(c))}</td>"
                    f"<td>{w:g}</td><td><b>{_num(mae)}</b></td><td>{_num(sim)}</td><td>{_num(exp)}</td>"
                    f"<td>{_num(ratio, 3)}</td><td>{_num(r.get('rmse_um'))}</td><td>{_num(r.get('max_abs_e_um'))}</td>"
                    f"<td>{_num(r.get('mae_last_period_um'))}</td><td>{u}</td><td class=l>{_e(status)}</td></tr>")
    return f"<table id=mae-table class=mae>{head}{''.join(body)}</table>"


def status_banner(status: str | None) -> str:
    """A hardware session's outcome, green if completed, red otherwise."""
    if status is None:
        return ""
    cls = "ok" if status.strip().lower() == "completed" else "warn"
    return f"<div class='status {cls}' id=status>session status: {_e(status)}</div>"


def render_page(rf: RunFolder, figures: Sequence[FigureEntry], notes: Sequence[str]) -> str:
    """The whole report page.

    Parameters
    ----------
    rf : RunFolder
    figures : sequence of FigureEntry
        In page order; consecutive entries of one section share a heading.
    notes : sequence of str
        What could not be drawn and why, how open loops were obtained, ...

    Returns
    -------
    str
        HTML5 text.
    """
    title = f"piezoctl report: {rf.path.name} ({rf.kind})"
    parts = [f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{_e(title)}</title>"
             f"<meta name=viewport content='width=device-width, initial-scale=1'><style>{CSS}</style></head><body>",
             f"<h1>{_e(title)}</h1>", status_banner(rf.status)]
    parts.append("<h2>Provenance</h2>" + provenance_table(rf))
    if rf.mae_rows:
        parts.append("<h2>Mean absolute error</h2><p class=note>MAE over the whole run. The paper's values: "
                     "simulation, Section 5; experiment on the P-517.3CD stage, Table 2.</p>" + mae_table(rf.mae_rows))
    if rf.frf is not None:
        keys = ("a1", "a2", "b", "a1_se", "a2_se", "b_se", "delay_s", "order", "fit_percent",
                "worst_coherence", "band_lo_hz", "band_hi_hz")
        cells = "".join(f"<tr><th class=l>{k}</th><td>{_num(rf.frf.attrs.get(k), 5)}</td></tr>"
                        for k in keys if k in rf.frf.attrs)
        parts.append("<h2>Identified model</h2><p class=note>a1 in 1/s, a2 and b in 1/s² (b per amplifier-input V), "
                     f"delay in s, band in Hz.</p><table class=fit>{cells}</table>")
    section = None
    for i, f in enumerate(figures, 1):
        if f.section != section:
            section = f.section
            parts.append(f"<h2>{_e(section)}</h2>")
        parts.append(f"<figure id='fig-{_e(f.name)}'><a href='{_e(f.file)}'><img src='{f.data_uri}' "
                     f"alt='{_e(f.caption)}'></a><figcaption>Figure {i}. {_e(f.caption)}</figcaption></figure>")
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>")
    for label, text in (("config.yaml", rf.config_yaml), ("model.yaml", rf.model_yaml)):
        if text:
            parts.append(f"<h2>{label}</h2><details open><summary>{label}</summary><pre>{_e(text)}</pre></details>")
    parts.append("</body></html>\n")
    return "\n".join(parts)
