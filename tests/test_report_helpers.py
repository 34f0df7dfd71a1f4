"""Run folders for the report tests (helpers, no tests of their own).

Real folders come from the commands; synthetic ones stand in for producers in progress.

The compare, identify and track folders follow the run-folder contracts
(README, `piezoctl report`) and are written with h5py directly, so the report
is tested against the layout, not against whichever producer exists today.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import h5py
import numpy as np

from piezoctl.config import dump_config
from piezoctl.io.hysteresis_file import save_hysteresis
from piezoctl.io.traces import write_traces
from piezoctl.sim.tracking import TRACE_UNITS, run_tracking


def tracking_results(cfg, table, controllers, omegas, duration_s):
    """run_tracking for each (controller, ω), in that order."""
    return [run_tracking(cfg, c, w, table, duration_s) for w in omegas for c in controllers]


def write_compare_folder(out: Path, cfg, cal, results, extra_variants: int = 0) -> Path:
    """A compare folder: traces.h5 (kind compare), mae.json, config.yaml, hysteresis.h5 with its loop.

    ``extra_variants`` copies of the first proposed run are added under
    hash-suffixed names, as a gain sweep would.
    """
    out.mkdir(parents=True)
    text = dump_config(cfg)
    runs, rows = [], []
    for r in results:
        runs.append((r.name, r.traces, TRACE_UNITS, {**r.attrs, **asdict(r.metrics)}))
        rows.append({"controller": r.controller, "omega_rad_s": r.omega_rad_s, **asdict(r.metrics),
                     "key": r.name, "status": "ok"})
    base = next(r for r in results if r.controller == "proposed")
    for i in range(extra_variants):
        name = f"{base.name}_{i:06x}"
        traces = {**base.traces, "x": base.traces["x"] + 0.01 * (i + 1)}
        traces["e"] = traces["x"] - traces["x_d"]
        attrs = {**base.attrs, **asdict(base.metrics), "mae_um": float(np.mean(np.abs(traces["e"])))}
        runs.append((name, traces, TRACE_UNITS, attrs))
        rows.append({"controller": "proposed", "omega_rad_s": base.omega_rad_s, "mae_um": attrs["mae_um"],
                     "rmse_um": None, "max_abs_e_um": None, "mae_last_period_um": None, "u_min_v": None,
                     "u_max_v": None, "key": name, "status": "ok"})
    rows.append({"controller": "emk", "omega_rad_s": 70.0, "mae_um": None, "rmse_um": None, "max_abs_e_um": None,
                 "mae_last_period_um": None, "u_min_v": None, "u_max_v": None, "key": "emk_w70",
                 "status": "diverged at t = 0.1 s"})
    write_traces(out / "traces.h5", runs, config_yaml=text, kind="compare")
    (out / "config.yaml").write_text(text)
    (out / "mae.json").write_text(json.dumps({"kind": "compare", "rows": rows}))  # as compare writes it
    save_hysteresis(out / "hysteresis.h5", cal.hysteresis, cal.u_loop_v, cal.y_loop_v)
    return out


def model_response(freq_hz, a1=1650.0, a2=5.19e5, b=5.53e5, delay_s=0.0):
    """b e^{-s τ} / (s² + a1 s + a2) at s = j 2π f."""
    s = 2j * np.pi * np.asarray(freq_hz)
    return b * np.exp(-s * delay_s) / (s * s + a1 * s + a2)


def write_identify_folder(out: Path, cfg) -> Path:
    """An identify folder: frf.h5 (measured = eq 4 model with noise, and the fit), traces.h5, model.yaml."""
    out.mkdir(parents=True)
    rng = np.random.default_rng(1)
    f = np.logspace(0, 3, 120)
    fit = model_response(f, 1600.0, 5.2e5, 5.5e5, 2e-5)
    meas = model_response(f, delay_s=2e-5) * (1 + 0.02 * rng.standard_normal(f.size))
    coh = np.clip(0.99 - 0.3 * (f / 1e3) ** 2, 0, 1)
    with h5py.File(out / "frf.h5", "w") as h:
        for k, v in (("freq_hz", f), ("h_re", meas.real), ("h_im", meas.imag), ("coherence", coh),
                     ("fit_re", fit.real), ("fit_im", fit.imag)):
            h[k] = v
        h.attrs.update(dict(a1=1600.0, a2=5.2e5, b=5.5e5, a1_se=12.0, a2_se=900.0, b_se=1000.0, delay_s=2e-5,
                            order=2, fit_percent=97.5, worst_coherence=float(coh.min()), band_lo_hz=1.0,
                            band_hi_hz=500.0, device="mock (test)"))
    t = np.arange(20000) * 1e-4
    u = 3.0 + 0.1 * np.sin(2 * np.pi * (1 + 50 * t) * t)
    with h5py.File(out / "traces.h5", "w") as h:
        h.attrs.update(dict(piezoctl_version="test", created_utc="2025-01-01T00:00:00+00:00",
                            config_yaml=dump_config(cfg), kind="identify"))
        g = h.create_group("identify")
        g["t"], g["u"], g["y"] = t, u, 1.066 * u
    (out / "model.yaml").write_text("a1: 1600.0\na2: 5.2e5\nb: 5.5e5\n")
    (out / "config.yaml").write_text(dump_config(cfg))
    return out


def write_track_folder(out: Path, cfg, result, status: str) -> Path:
    """A hardware-session folder: like simulate, kind track, root status, lateness and compute time."""
    out.mkdir(parents=True)
    rng = np.random.default_rng(2)
    n = result.traces["t"].size
    traces = {**result.traces, "lateness": np.abs(rng.normal(5e-6, 3e-6, n)),
              "compute": np.abs(rng.normal(2e-6, 5e-7, n))}
    units = {**TRACE_UNITS, "lateness": "s", "compute": "s"}
    write_traces(out / "traces.h5", [(result.name, traces, units, {**result.attrs, **asdict(result.metrics),
                                                                     "device": "mock (test)"})],
                 config_yaml=dump_config(cfg), kind="track")
    with h5py.File(out / "traces.h5", "a") as h:
        h.attrs["status"] = status
        h.attrs["device"] = "mock (test)"
    (out / "config.yaml").write_text(dump_config(cfg))
    return out
