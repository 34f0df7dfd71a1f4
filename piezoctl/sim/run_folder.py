"""Writing run folders of tracking runs: config.yaml, traces.h5, hysteresis.h5."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from piezoctl.io.hysteresis_file import save_hysteresis
from piezoctl.io.rundir import staged_run_dir
from piezoctl.io.traces import write_traces
from piezoctl.models.static import StaticHysteresis
from piezoctl.sim.tracking import TRACE_UNITS, TrackingResult


def write_tracking_folder(final_dir: Path, config_yaml: str, results: Sequence[TrackingResult], *,
                          kind: str, hysteresis: StaticHysteresis | None = None,
                          extra_attrs: dict | None = None) -> Path:
    """Write a complete run folder atomically and return its path.

    Parameters
    ----------
    final_dir : Path
        Destination; must be new or an empty folder.
    config_yaml : str
        Resolved config text, written as ``config.yaml`` and stored in traces.h5.
    results : sequence of TrackingResult
        One group each under ``/runs`` (attributes: run attrs + metrics).
    kind : str
        Producer (``simulate``, ...).
    hysteresis : StaticHysteresis, optional
        The table the feedforward used, written as ``hysteresis.h5``.
    extra_attrs : dict, optional
        Added to every run group (e.g. the feedforward's origin).
    """
    runs = []
    for r in results:
        attrs = {**r.attrs, **asdict(r.metrics), **(extra_attrs or {})}
        runs.append((r.name, r.traces, TRACE_UNITS, attrs))
    with staged_run_dir(Path(final_dir)) as tmp:
        (tmp / "config.yaml").write_text(config_yaml)
        write_traces(tmp / "traces.h5", runs, config_yaml=config_yaml, kind=kind)
        if hysteresis is not None and hysteresis.a_in_v > 0:
            save_hysteresis(tmp / "hysteresis.h5", hysteresis)
    return Path(final_dir)
