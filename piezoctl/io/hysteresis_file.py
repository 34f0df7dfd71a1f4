"""``hysteresis.h5``: the calibrated static hysteresis table.

Layout::

    /            attrs: piezoctl_version, created_utc, a_in_v, a_out_v, key, meta_* ...
    /phase_rad   (M,) rad, dimension scale
    /h1          (M,) V     h1(θ) of eq (5)
    /u_loop      (M,) V     averaged calibration input
    /y_loop      (M,) V     averaged calibration output (sensor V; 1 V = 10 µm)
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from piezoctl.errors import DataError
from piezoctl.io.traces import stamp_provenance
from piezoctl.models.static import StaticHysteresis


def save_hysteresis(path: Path, table: StaticHysteresis, u_loop_v: np.ndarray | None = None,
                    y_loop_v: np.ndarray | None = None) -> None:
    """Write a hysteresis table atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            stamp_provenance(f, a_in_v=table.a_in_v, a_out_v=table.a_out_v)
            for k, v in table.meta.items():
                f.attrs[f"meta_{k}"] = v
            ph = f.create_dataset("phase_rad", data=table.phase_rad)
            ph.attrs["units"] = "rad"
            ph.make_scale("phase_rad")
            for name, data, note in (("h1", table.h1_v, "h1 of eq (5), sensor V"),
                                     ("u_loop", u_loop_v, "calibration input, amplifier V"),
                                     ("y_loop", y_loop_v, "calibration output, sensor V (1 V = 10 um)")):
                if data is None:
                    continue
                ds = f.create_dataset(name, data=np.asarray(data, dtype=float))
                ds.attrs["units"] = "V"
                ds.attrs["long_name"] = note
                ds.dims[0].attach_scale(ph)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_hysteresis_file(path: Path) -> tuple[StaticHysteresis, np.ndarray | None, np.ndarray | None, dict]:
    """Read a hysteresis file written by :func:`save_hysteresis`, loops included.

    Returns
    -------
    table : StaticHysteresis
    u_loop_v, y_loop_v : ndarray or None
        The averaged calibration loop (amplifier V, sensor V), where stored.
    attrs : dict
        The root attributes as stored (provenance).
    """
    try:
        with h5py.File(path, "r") as f:
            if "h1" not in f or "a_in_v" not in f.attrs or "a_out_v" not in f.attrs:
                raise DataError(f"{path}: not a piezoctl hysteresis file (needs /h1, a_in_v, a_out_v)")
            h1 = f["h1"][()]
            u = f["u_loop"][()] if "u_loop" in f else None
            y = f["y_loop"][()] if "y_loop" in f else None
            attrs = dict(f.attrs)
    except OSError as exc:
        raise DataError(f"{path}: cannot read hysteresis file ({exc})") from None
    a_in, a_out = float(attrs["a_in_v"]), float(attrs["a_out_v"])
    if h1.ndim != 1 or h1.size < 2 or not np.all(np.isfinite(h1)) or not (a_in > 0 and a_out > 0):
        raise DataError(f"{path}: malformed hysteresis table (h1 shape {h1.shape}, a_in {a_in}, a_out {a_out})")
    meta = {k[5:]: (v.item() if hasattr(v, "item") else v) for k, v in attrs.items() if k.startswith("meta_")}
    return StaticHysteresis(h1_v=h1, a_in_v=a_in, a_out_v=a_out, meta=meta), u, y, attrs


def load_hysteresis(path: Path) -> StaticHysteresis:
    """Read the table of a hysteresis file written by :func:`save_hysteresis`."""
    return read_hysteresis_file(path)[0]
