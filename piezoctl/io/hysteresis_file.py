"""``hysteresis.h5``: the calibrated static hysteresis table.

Layout::

    /            attrs: piezoctl_version, created_utc, a_in_v, a_out_v, key, meta_* ...
    /phase_rad   (M,) rad, dimension scale
    /h1          (M,) V     h1(θ) of eq (5)
    /u_loop      (M,) V     averaged calibration input
    /y_loop      (M,) V     averaged calibration output (sensor V; 1 V = 10 µm)

The file carries a SHA-256 of its bytes (:func:`~piezoctl.io.hdf5.h5_writer`)
and its datasets fletcher32 checksums: a file with a flipped bit is refused
with one line naming it, never used with different numbers.  Files from
versions before the checksum are read with the checks HDF5 itself makes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezoctl.errors import DataError
from piezoctl.io.atomic import sweep_stale
from piezoctl.io.hdf5 import DATASET_OPTIONS, h5_writer, open_verified
from piezoctl.io.traces import stamp_provenance
from piezoctl.models.static import StaticHysteresis


def save_hysteresis(path: Path, table: StaticHysteresis, u_loop_v: np.ndarray | None = None,
                    y_loop_v: np.ndarray | None = None) -> None:
    """Write a hysteresis table atomically (built in memory, temporary file, then rename).

    Raises
    ------
    StorageError
        The file could not be written; an earlier file of that name is unchanged.
    """
    path = Path(path)
    sweep_stale(path.parent)
    with h5_writer(path) as f:
        stamp_provenance(f, a_in_v=table.a_in_v, a_out_v=table.a_out_v)
        for k, v in table.meta.items():
            f.attrs[f"meta_{k}"] = v
        ph = f.create_dataset("phase_rad", data=table.phase_rad, **DATASET_OPTIONS)
        ph.attrs["units"] = "rad"
        ph.make_scale("phase_rad")
        for name, data, note in (("h1", table.h1_v, "h1 of eq (5), sensor V"),
                                 ("u_loop", u_loop_v, "calibration input, amplifier V"),
                                 ("y_loop", y_loop_v, "calibration output, sensor V (1 V = 10 um)")):
            if data is None:
                continue
            ds = f.create_dataset(name, data=np.asarray(data, dtype=float), **DATASET_OPTIONS)
            ds.attrs["units"] = "V"
            ds.attrs["long_name"] = note
            ds.dims[0].attach_scale(ph)


def _read(path: Path):
    with open_verified(path, "hysteresis file") as f:
        if "h1" not in f or "a_in_v" not in f.attrs or "a_out_v" not in f.attrs:
            raise DataError(f"{path}: not a piezoctl hysteresis file (needs /h1, a_in_v, a_out_v)")
        h1 = np.asarray(f["h1"][()])
        u = np.asarray(f["u_loop"][()]) if "u_loop" in f else None
        y = np.asarray(f["y_loop"][()]) if "y_loop" in f else None
        return h1, u, y, dict(f.attrs)


def read_hysteresis_file(path: Path) -> tuple[StaticHysteresis, np.ndarray | None, np.ndarray | None, dict]:
    """Read a hysteresis file written by :func:`save_hysteresis`, loops included.

    Returns
    -------
    table : StaticHysteresis
    u_loop_v, y_loop_v : ndarray or None
        The averaged calibration loop (amplifier V, sensor V), where stored.
    attrs : dict
        The root attributes as stored (provenance).

    Raises
    ------
    DataError
        One line naming the file: missing, not HDF5, not a hysteresis file, or
        damaged (a checksum fails, a value has the wrong type or shape).
    """
    try:
        h1, u, y, attrs = _read(path)
    except DataError:
        raise
    except OSError as exc:
        cause = " ".join(str(exc).split()) or type(exc).__name__
        raise DataError(f"{path}: cannot read hysteresis file ({cause})") from None
    except Exception as exc:  # noqa: BLE001  (a damaged file can fail inside h5py in many ways)
        raise DataError(f"{path}: damaged hysteresis file ({type(exc).__name__}: "
                        f"{' '.join(str(exc).split())[:200]})") from None
    try:
        a_in, a_out = float(attrs["a_in_v"]), float(attrs["a_out_v"])
    except (TypeError, ValueError):
        raise DataError(f"{path}: malformed hysteresis table (a_in_v {attrs['a_in_v']!r}, "
                        f"a_out_v {attrs['a_out_v']!r} are not numbers)") from None
    loops_ok = all(v is None or (v.shape == h1.shape and v.dtype.kind == "f") for v in (u, y))
    if (h1.dtype.kind != "f" or h1.ndim != 1 or h1.size < 2 or not np.all(np.isfinite(h1))
            or not (a_in > 0 and a_out > 0) or not loops_ok):
        raise DataError(f"{path}: malformed hysteresis table (h1 shape {h1.shape}, a_in {a_in}, a_out {a_out})")
    meta = {k[5:]: (v.item() if hasattr(v, "item") else v) for k, v in attrs.items() if k.startswith("meta_")}
    return StaticHysteresis(h1_v=h1, a_in_v=a_in, a_out_v=a_out, meta=meta), u, y, attrs


def load_hysteresis(path: Path) -> StaticHysteresis:
    """Read the table of a hysteresis file written by :func:`save_hysteresis`."""
    return read_hysteresis_file(path)[0]
