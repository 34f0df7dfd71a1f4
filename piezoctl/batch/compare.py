"""The paper's comparison as a parallel, resumable sweep (``piezoctl compare``).

:func:`run_compare` plans the runs (:mod:`piezoctl.batch.sweep`),
calibrates the static hysteresis once per distinct stage in the parent,
skips the runs whose part file already exists in the folder, computes the
rest on an executor (:mod:`piezoctl.batch.executors`) writing one part
file per finished run (:mod:`piezoctl.io.parts`), and finally rebuilds
``traces.h5`` and the MAE tables ``mae.csv``, ``mae.md`` and ``mae.json``
from the parts.  The tables are laid out here (:func:`layout_table`,
:func:`paper_table`); printing them is the CLI's job.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from piezoctl import __version__
from piezoctl.batch.sweep import Plan, build_axes, plan_compare
from piezoctl.config import Config, config_to_dict, dump_config
from piezoctl.io.parts import PartStore, atomic_write
from piezoctl.io.tables import Table, write_tables
from piezoctl.paper import PAPER_NAMES, SOURCES, paper_mae_um, paper_ratio

METRICS = ("mae_um", "rmse_um", "max_abs_e_um", "mae_last_period_um", "u_min_v", "u_max_v", "mae_true_um")
#: Largest chunk of runs one task carries.
MAX_CHUNK = 16


@dataclass
class CompareResult:
    """The outcome of a compare.

    Attributes
    ----------
    out : Path
        The compare folder.
    plan : Plan
    rows : list of dict
        One per run, in plan order, as in ``mae.json``.
    columns : list of str
        Column order of the rows (``mae.csv``).
    computed, reused : int
        Runs computed now, and runs taken from earlier part files.
    executor : str
        What computed them.
    wall_s : float
        Wall time of the compare, s.
    tables : list of Table
        Table 2's layout and, where the plan has the config's own values, the paper comparison.
    notes : list of str
        One line per damaged part file found and computed again.
    """

    out: Path
    plan: Plan
    rows: list[dict]
    columns: list[str]
    computed: int
    reused: int
    executor: str
    wall_s: float
    tables: list[Table]
    notes: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[dict]:
        """Rows of the runs that diverged, saturated or could not run."""
        return [r for r in self.rows if r["status"] != "ok"]

    @property
    def above(self) -> list[dict]:
        """Rows whose MAE exceeds their controller's threshold."""
        return [r for r in self.rows if r["above_threshold"]]

    @property
    def ok(self) -> bool:
        """No run failed and none exceeded its threshold."""
        return not self.failed and not self.above


def base_dir_of(cfg: Config) -> Path:
    """The directory a config's relative file references start from."""
    return Path(cfg.source).parent if cfg.source and not cfg.source.startswith("<") else Path(".")


def _feedforward(hysteresis_file: Path | None):
    """``feedforward(point_cfg) -> (table_key, identity)`` for :func:`plan_compare`."""
    from piezoctl.experiment.calibrate import calibration_key

    if hysteresis_file is not None:
        digest = hashlib.sha256(Path(hysteresis_file).read_bytes()).hexdigest()[:16]
        return lambda _cfg: ("file", f"file:{digest}")

    def from_calibration(c: Config) -> tuple[str, str]:
        key = calibration_key(c)
        return key, f"calibration:{key}"

    return from_calibration


def identity_of(cfg: Config, plan: Plan, hysteresis_file: Path | None) -> dict:
    """What a compare folder computes: refused if a later compare into it differs.

    The executor, the number of workers and the thresholds are left out: they
    do not change what the runs compute.
    """
    tree = config_to_dict(cfg)
    tree.pop("compare", None)
    ff = "calibration" if hysteresis_file is None else _feedforward(hysteresis_file)(cfg)[1]
    return {"config": tree, "controllers": list(plan.controllers),
            "sweep": {".".join(a.path): list(a.values) for a in plan.axes},
            "traces": cfg.compare.traces, "saturation_frac": cfg.compare.saturation_frac,
            "feedforward": ff}


def prepare(cfg: Config, origins: dict[str, str] | None = None,
            hysteresis_file: Path | None = None) -> Plan:
    """Validate the sweep and expand the compare into its runs (computes nothing).

    Raises
    ------
    ConfigError
        A bad sweep path or value, or a controller without a gain set.
    """
    base = base_dir_of(cfg)
    axes = build_axes(cfg, cfg.compare.sweep, base, origins)
    return plan_compare(cfg, axes, _feedforward(hysteresis_file), base)


def _tables(plan: Plan, keys: set[str], hysteresis_file: Path | None, ex) -> dict:
    """``table_key -> (StaticHysteresis, origin)`` for the tables that ``keys`` need.

    Tables in the calibration cache are read here; when several are missing,
    they are calibrated on the executor (and cached by its workers).
    """
    from piezoctl.batch.executors import SerialExecutor, calibrate_one
    from piezoctl.experiment.calibrate import calibration_key, default_cache_dir, load_or_calibrate

    if hysteresis_file is not None:
        return {"file": load_or_calibrate(plan.table_configs["file"], hysteresis_file)}
    cache = default_cache_dir()
    tables, missing = {}, []
    for key in sorted(keys):
        c = plan.table_configs[key]
        if (cache / f"hysteresis-{calibration_key(c)}.h5").exists():
            tables[key] = calibrate_one(key, c)[1]
        else:
            missing.append(key)
    if len(missing) == 1 or isinstance(ex, SerialExecutor):
        tables.update(calibrate_one(k, plan.table_configs[k]) for k in missing)
    elif missing:
        tables.update(ex.map_unordered(calibrate_one, [(k, plan.table_configs[k]) for k in missing]))
    return tables


def _chunks(specs: list, workers: int) -> list[list]:
    size = max(1, min(MAX_CHUNK, math.ceil(len(specs) / (4 * max(1, workers)))))
    return [specs[i:i + size] for i in range(0, len(specs), size)]


def _execute(todo: list, store: PartStore, hysteresis_file: Path | None, plan: Plan, executor_name: str,
             workers: int, progress: Callable[[int, int], None] | None, remote_ok: bool = False) -> str:
    """Compute ``todo`` on the executor, writing each finished run's part file; returns its name."""
    from piezoctl.batch.executors import (
        DaskExecutor,
        ProcessExecutor,
        SerialExecutor,
        make_executor,
        run_chunk,
        runs_inline,
    )

    inline = runs_inline(executor_name, workers, todo)
    if executor_name == "processes" and not inline:
        from piezoctl.sim.warmup import cache_is_cold, warm

        if cache_is_cold():  # compile once here; the forked workers inherit the kernels
            warm()
    ex = SerialExecutor() if inline else make_executor(executor_name, workers, remote_ok=remote_ok)
    try:
        tables = _tables(plan, {s.table_key for s in todo}, hysteresis_file, ex)
        chunks = _chunks(todo, ex.workers)
        if isinstance(ex, DaskExecutor):
            shared = ex.scatter([tables])[0]
            tasks = [(chunk, shared) for chunk in chunks]
        else:
            tasks = [(chunk, {s.table_key: tables[s.table_key] for s in chunk}) for chunk in chunks]
        results = ex.map_unordered(run_chunk, tasks)  # submitted (workers forked) before progress starts
        n = 0
        if progress:
            progress(0, len(todo))
        for outcomes in results:
            for o in outcomes:
                store.write(o.summary, o.h5)
            n += len(outcomes)
            if progress:
                progress(n, len(todo))
        name = ex.name if not isinstance(ex, ProcessExecutor) else f"{ex.workers} local processes"
        if inline:
            name = "inline (a small compare: a pool would cost more than it saves)"
    finally:
        ex.close()
    return name


def run_compare(cfg: Config, out: Path, *, plan: Plan | None = None, hysteresis_file: Path | None = None,
                progress: Callable[[int, int], None] | None = None, remote_ok: bool = False) -> CompareResult:
    """Run (or resume) a compare into the folder ``out``.

    Parameters
    ----------
    cfg : Config
        The resolved config: ``reference`` gives ω and the duration,
        ``compare`` the controllers, sweep, executor, thresholds and traces.
    out : Path
        The compare folder: new, empty, or one an earlier compare of the
        same config wrote (it is resumed).
    plan : Plan, optional
        From :func:`prepare` (made here if not given).
    hysteresis_file : Path, optional
        A hysteresis.h5 for every run, instead of calibrating.
    progress : callable, optional
        ``progress(done, total)`` over the runs computed now.
    remote_ok : bool
        True only when ``cfg.compare.executor`` came from the command line
        (``--scheduler``): a remote Dask scheduler named by a config alone is
        refused before anything runs.

    Raises
    ------
    ConfigError
        A bad sweep, ``out`` holds something else, or a config names a remote scheduler.
    ExecutorError
        The executor cannot start.
    """
    from piezoctl.batch.executors import check_executor

    t0 = time.perf_counter()
    check_executor(cfg.compare.executor, remote_ok,
                   f"{cfg.source}: compare.executor" if cfg.source else "compare.executor")
    plan = plan or prepare(cfg, hysteresis_file=hysteresis_file)
    out = Path(out)
    resolved = replace(cfg, compare=replace(cfg.compare, sweep={a.name: a.values for a in plan.axes}))
    config_yaml = dump_config(resolved)
    name = "nothing"
    with PartStore(out, identity_of(cfg, plan, hysteresis_file)) as store:
        atomic_write(out / "config.yaml", config_yaml)
        done = store.done(s.key for s in plan.specs)
        reused = len(done)
        todo = [s for s in plan.specs if s.key not in done]
        if todo:
            try:
                name = _execute(todo, store, hysteresis_file, plan, cfg.compare.executor, cfg.compare.workers,
                                progress, remote_ok)
            finally:
                store.flush()
            done = store.done(s.key for s in plan.specs)
        columns, rows = _rows(plan, done, cfg.compare.thresholds)
        tables_out = [layout_table(plan, rows)]
        paper = paper_table(plan, rows)
        if paper is not None:
            tables_out.append(paper)
        summaries = [done[s.key] for s in plan.specs if s.key in done]
        store.write_traces(out / "traces.h5", summaries, config_yaml=config_yaml,
                           attrs={"n_runs": len(plan.specs), "traces": cfg.compare.traces})
        document = {"kind": "compare", "piezoctl_version": __version__, "config": cfg.source or "",
                    "controllers": list(plan.controllers), "omega_rad_s": list(plan.omegas_rad_s),
                    "sweep": {a.name: list(a.values) for a in plan.axes},
                    "thresholds_um": dict(cfg.compare.thresholds), "n_runs": len(rows),
                    "n_failed": sum(r["status"] != "ok" for r in rows),
                    "n_above_threshold": sum(bool(r["above_threshold"]) for r in rows),
                    "columns": columns, "rows": rows}
        runs_table = Table(columns, [[r[c] for c in columns] for r in rows], title="All runs")
        write_tables(out, "mae", columns, runs_table.rows, [*tables_out, runs_table], document)
        _copy_hysteresis(cfg, hysteresis_file, out / "hysteresis.h5")
        notes = [f"note: damaged part recomputed: {d}" for d in store.damaged]
    return CompareResult(out, plan, rows, columns, len(plan.specs) - reused, reused, name,
                         time.perf_counter() - t0, tables_out, notes)


def _copy_hysteresis(cfg: Config, hysteresis_file: Path | None, dest: Path) -> None:
    """Put the config's own feedforward table (with its calibration loop) beside the traces."""
    from piezoctl.experiment.calibrate import hysteresis_file_for

    src = hysteresis_file_for(cfg, hysteresis_file)
    if src is not None:
        atomic_write(dest, Path(src).read_bytes())


def _rows(plan: Plan, done: dict, thresholds: dict) -> tuple[list[str], list[dict]]:
    """One row per run of the plan (a run without a part file shows status ``missing``)."""
    names = [a.name for a in plan.axes]
    columns = (["controller", "omega_rad_s", *names, *METRICS, "saturated_frac", "status", "reason",
                "threshold_um", "above_threshold", "duration_s", "key", "traces_group"])
    rows = []
    for s in plan.specs:
        summary = done.get(s.key, {"status": "missing", "reason": "not computed"})
        point = dict(s.point)
        row = {"controller": s.controller, "omega_rad_s": s.omega_rad_s}
        row.update({n: point.get(n) for n in names})
        row.update({m: summary.get(m) for m in (*METRICS, "saturated_frac", "status", "reason")})
        limit = thresholds.get(s.controller)
        mae = row["mae_um"]
        row.update(threshold_um=limit,
                   above_threshold=bool(limit is not None and mae is not None and mae > limit),
                   duration_s=s.duration_s, key=s.key,
                   traces_group=s.group if summary.get("traces") else None)
        rows.append(row)
    return columns, rows


def label(controller: str) -> str:
    """The paper's name of a controller (``EMK``, ``observer-based``, ``proposed``)."""
    return PAPER_NAMES.get(controller, controller)


def _cell(row: dict | None):
    if row is None:
        return None
    return row["mae_um"] if row["status"] == "ok" else row["status"]


def layout_table(plan: Plan, rows: list[dict]) -> Table:
    """MAE laid out like Table 2: one row per controller (and sweep point), one column per ω."""
    names = [a.name for a in plan.axes]
    by_point: dict[tuple, dict] = {}
    for r in rows:
        ident = (r["controller"], *(repr(r[n]) for n in names))
        by_point.setdefault(ident, {"row": r, "cells": {}})["cells"][r["omega_rad_s"]] = r
    header = ["controller", *names, *(f"{w:g} rad/s" for w in plan.omegas_rad_s)]
    body = []
    for entry in by_point.values():
        r = entry["row"]
        body.append([label(r["controller"]), *(r[n] for n in names),
                     *(_cell(entry["cells"].get(w)) for w in plan.omegas_rad_s)])
    duration = rows[0]["duration_s"] if rows else 0.0
    fmt = {i: ".6g" for i in range(1, 1 + len(names))}
    fmt.update({i: ".4f" for i in range(1 + len(names), len(header))})
    return Table(header, body, title=f"MAE over {duration:g} s, µm, on the virtual stage (ADC reading x; "
                                     "on the true position: mae_true_um in mae.csv)", formats=fmt)


def paper_table(plan: Plan, rows: list[dict]) -> Table | None:
    """Our MAE beside the paper's simulated (Section 5) and experimental (Table 2) MAE, with ratios.

    Uses the runs at the config's own values (no override); None when the
    plan has none of the paper's controllers at those values.
    """
    by_key = {r["key"]: r for r in rows}
    ours = {ck: by_key.get(k) for ck, k in plan.base_keys.items()}
    present = [c for c in PAPER_NAMES if c in plan.controllers and any(ours.get((c, w)) for w in plan.omegas_rad_s)]
    if not present:
        return None
    omegas = plan.omegas_rad_s

    def our(c, w, metric="mae_um"):
        r = ours.get((c, w))
        return r.get(metric) if r is not None and r["status"] == "ok" else None

    def mae(values):
        return [None if v is None else f"{v:.4f}" for v in values]

    def ratio(values):
        return [None if v is None else f"{v:.2f}" for v in values]

    body = []
    for c in present:
        body.append([label(c), "ours", *mae(our(c, w) for w in omegas)])
        body.append(["", "ours, true x", *mae(our(c, w, "mae_true_um") for w in omegas)])
        body.append(["", "paper sim", *mae(paper_mae_um("simulated", c, w) for w in omegas)])
        body.append(["", "paper exp", *mae(paper_mae_um("experimental", c, w) for w in omegas)])
    for num in ("observer", "emk"):
        if num in present and "proposed" in present:
            name = f"{label(num)} / proposed"
            body.append([name, "ours", *ratio(_ratio(our(num, w), our("proposed", w)) for w in omegas)])
            body.append(["", "paper sim", *ratio(paper_ratio("simulated", num, "proposed", w) for w in omegas)])
            body.append(["", "paper exp", *ratio(paper_ratio("experimental", num, "proposed", w)
                                                 for w in omegas)])
    header = ["controller", "source", *(f"{w:g} rad/s" for w in omegas)]
    notes = [f"MAE in µm (ours: of the ADC reading; ours, true x: of the noise-free position), "
             f"ratios dimensionless (of the readings); paper sim: {SOURCES['simulated']}, paper exp: "
             f"{SOURCES['experimental']}; – where the paper gives no value"]
    return Table(header, body, title="Ours (virtual stage) beside the paper", notes=notes)


def _ratio(a, b):
    return None if a is None or b is None or b == 0 else a / b
