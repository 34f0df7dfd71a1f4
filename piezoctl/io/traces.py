"""HDF5 trace files: one group per run under ``/runs/``.

Layout of ``traces.h5``::

    /                      attrs: piezoctl_version, created_utc, config_yaml, kind
    /runs/<name>/          attrs: controller, omega_rad_s, metrics (mae_um, ...), ...
    /runs/<name>/t         1-D, s, a dimension scale
    /runs/<name>/x_d, x, e 1-D, um, t attached as dimension 0
    /runs/<name>/u, ...    1-D, V (and u1, u2, u3, d_hat, f_hat where present)

Every dataset carries a ``units`` attribute and a fletcher32 checksum, with
gzip and shuffle where they pay (:func:`~piezoctl.io.hdf5.dataset_options`), so
MATLAB's ``h5read`` and xarray (h5netcdf) open it directly and a damaged
chunk is an error on read.  The file is built in memory and written
atomically (:func:`~piezoctl.io.hdf5.h5_writer`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from piezoctl import __version__
from piezoctl.errors import DataError
from piezoctl.io.hdf5 import dataset_options, h5_writer

LONG_NAMES = {
    "t": "time", "x_d": "reference position", "x": "measured position", "e": "tracking error x - x_d",
    "x_true": "true position, noise-free (virtual stage only)",
    "u": "controller output (amplifier input)", "u_applied": "amplifier input after DAC and clamp",
    "u1": "observer-based state feedback (eq 19)", "u2": "static-hysteresis feedforward (eq 20)",
    "u3": "repetitive learning (eq 21)", "d_hat": "drift estimate (eq 22)",
    "f_hat": "learnt periodic uncertainty (eq 34)",
}


def _attr(value):
    """HDF5-friendly attribute value (no None, strings as str)."""
    if value is None:
        return "none"
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    return value


def stamp_provenance(f: h5py.File, **attrs) -> None:
    """Root attributes every piezoctl HDF5 file carries: version, commit, creation time, and ``attrs``."""
    from piezoctl.paths import git_commit

    f.attrs["piezoctl_version"] = __version__
    f.attrs["piezoctl_commit"] = git_commit() or ""  # empty: not run from a git checkout
    f.attrs["created_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    for k, v in attrs.items():
        f.attrs[k] = _attr(v)


def write_run_group(parent: h5py.Group, name: str, traces: Mapping[str, np.ndarray],
                    units: Mapping[str, str], attrs: Mapping[str, object],
                    long_names: Mapping[str, str] | None = None) -> h5py.Group:
    """Write one run as a group of 1-D datasets with ``t`` as dimension scale.

    Parameters
    ----------
    parent : h5py.Group
        Where to create the group (``/runs``).
    name : str
        Group name.
    traces : mapping of str to ndarray, each shape (K,)
        Must contain ``t`` (s).
    units : mapping of str to str
        Unit of each trace.
    attrs : mapping
        Group attributes.
    long_names : mapping, optional
        ``long_name`` of each trace, overriding :data:`LONG_NAMES`.
    """
    names = {**LONG_NAMES, **(long_names or {})}
    g = parent.create_group(name)
    for k, v in attrs.items():
        g.attrs[k] = _attr(v)
    t_s = np.asarray(traces["t"], dtype=np.float64)
    t = g.create_dataset("t", data=t_s, **dataset_options(t_s))
    t.attrs["units"] = units["t"]
    t.attrs["long_name"] = names["t"]
    t.make_scale("t")
    for key, data in traces.items():
        if key == "t":
            continue
        arr = np.asarray(data, dtype=np.float64)
        if arr.shape != t.shape:
            raise DataError(f"trace {key} has shape {arr.shape}, t has {t.shape}")
        ds = g.create_dataset(key, data=arr, **dataset_options(arr))
        ds.attrs["units"] = units[key]
        ds.attrs["long_name"] = names.get(key, key)
        ds.dims[0].attach_scale(t)
    return g


def write_traces(path: Path, runs: Iterable[tuple[str, Mapping, Mapping, Mapping]], *,
                 config_yaml: str, kind: str) -> None:
    """Write a whole ``traces.h5``.

    Parameters
    ----------
    path : Path
        File to write (replaced atomically; its folder must exist).
    runs : iterable of (name, traces, units, attrs)
        One entry per run, see :func:`write_run_group`.
    config_yaml : str
        The resolved config, stored as the root attribute ``config_yaml``.
    kind : str
        What produced the file (``simulate``, ``compare``, ...).
    """
    runs = list(runs)
    raw = sum(np.asarray(v).size * 8 for _, traces, _, _ in runs for v in traces.values())
    with h5_writer(Path(path), size_hint=raw + 65536 * len(runs)) as f:
        stamp_provenance(f, config_yaml=config_yaml, kind=kind)
        grp = f.create_group("runs")
        for name, traces, units, attrs in runs:
            write_run_group(grp, name, traces, units, attrs)

