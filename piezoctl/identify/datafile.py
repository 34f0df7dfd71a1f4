"""Read input/output recordings for ``piezoctl identify --data FILE``.

Accepted files (chosen by content for HDF5, else by extension):

* **HDF5** (``.h5``, ``.hdf5``, and MATLAB v7.3 ``.mat``, which are HDF5):
  piezoctl's own ``traces.h5`` from ``identify`` (group ``/identify``), or
  1-D datasets at the root, or in the only group, named as below.
* **CSV** (``.csv``, ``.txt``): one header row naming the columns, comma
  separated, ``#`` comments allowed.
* **MATLAB** ``.mat`` (v4 to v7, ``scipy.io.loadmat``): variables named as
  below, row or column vectors.

Names (case-insensitive; the unit is in the name or, in HDF5, in a
``units`` attribute):

* time: ``t``, ``t_s``, ``time``, ``time_s`` (s) or ``t_ms``, ``time_ms`` (ms);
  or instead of a time series a scalar ``dt``, ``dt_s`` or ``Ts`` (s);
* input, amplifier-input V: ``u``, ``u_v``, ``u_applied``, ``input``;
* output, sensor V: ``y``, ``y_v``, ``x_v``, ``output``; or in µm
  (converted with 1 V = 10 µm): ``y_um``, ``x_um``.

Time must increase evenly (within 1 % of the median step).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from piezoctl.identify.frf import Recording
from piezoctl.identify.model import IdentifyError
from piezoctl.units import um_to_v

TIME_S = ("t", "t_s", "time", "time_s")
TIME_MS = ("t_ms", "time_ms")
STEP_S = ("dt", "dt_s", "ts")
INPUT_V = ("u", "u_v", "u_applied", "input")
OUTPUT_V = ("y", "y_v", "x_v", "output")
OUTPUT_UM = ("y_um", "x_um")
NAMES_HELP = ("columns/variables t (s) or a scalar dt (s), u (V) and y (sensor V) or y_um (µm); "
              "see piezoctl identify --help")


def load_recording(path: str | Path) -> Recording:
    """Read a recording from an HDF5, CSV or MATLAB file.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Recording
        With ``source`` the file name.

    Raises
    ------
    IdentifyError
        Missing file, unknown format, missing or ambiguous series, uneven time.
    """
    path = Path(path)
    if not path.is_file():
        raise IdentifyError(f"--data = {path}: no such file; needed: an HDF5, CSV or .mat recording")
    suffix = path.suffix.lower()
    if h5py.is_hdf5(path):
        series = _read_hdf5(path)
    elif suffix == ".mat":
        series = _read_mat(path)
    elif suffix in (".csv", ".txt"):
        series = _read_csv(path)
    else:
        raise IdentifyError(f"{path}: unknown format {suffix or '(no extension)'!r}; needed: .h5/.hdf5, "
                            ".csv/.txt or .mat")
    return _to_recording(series, str(path))


def _pick(series: dict, names: tuple[str, ...], path: str):
    found = [k for k in series if k.lower() in names]
    if len(found) > 1:
        raise IdentifyError(f"{path}: several candidates {', '.join(found)}; needed: exactly one of "
                            f"{', '.join(names)}")
    return (found[0], series[found[0]]) if found else (None, None)


def _to_recording(series: dict, path: str) -> Recording:
    """Name lookup, unit conversion and the evenly-spaced check."""
    units = series.pop("__units__", {})
    _, u = _pick(series, INPUT_V, path)
    ky, y = _pick(series, OUTPUT_V + OUTPUT_UM, path)
    if u is None or y is None:
        have = ", ".join(sorted(series)) or "nothing"
        raise IdentifyError(f"{path}: no {'input u' if u is None else 'output y'} found (has {have}); "
                            f"needed: {NAMES_HELP}")
    u = _vector(u, "u", path)
    y = _vector(y, ky, path)
    if ky.lower() in OUTPUT_UM or units.get(ky, "").lower() in ("um", "µm", "micrometre", "micron"):
        y = um_to_v(y)
    kt, t = _pick(series, TIME_S + TIME_MS, path)
    if t is not None:
        t = _vector(t, kt, path)
        if kt.lower() in TIME_MS or units.get(kt, "").lower() == "ms":
            t = t * 1e-3
        if t.size != u.size:
            raise IdentifyError(f"{path}: {kt} has {t.size} samples, u {u.size}; needed: equal lengths")
        dt = _even_step(t, path)
    else:
        ks, step = _pick(series, STEP_S, path)
        if step is None or np.size(step) != 1:
            raise IdentifyError(f"{path}: no time found; needed: {NAMES_HELP}")
        dt = float(np.ravel(step)[0])
        if not (np.isfinite(dt) and dt > 0):
            raise IdentifyError(f"{path}: {ks} = {dt!r} s; needed: a sampling period > 0 s "
                                "(or a time series t, s)")
    if u.size != y.size:
        raise IdentifyError(f"{path}: u has {u.size} samples, {ky} {y.size}; needed: equal lengths")
    return Recording(u=u, y=y, dt_s=dt, source=path)


def _vector(a, name: str, path: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiub":
        raise IdentifyError(f"{path}: {name} is not numeric ({arr.dtype}); needed: numbers")
    arr = np.squeeze(arr.astype(float))
    if arr.ndim != 1:
        raise IdentifyError(f"{path}: {name} has shape {np.shape(a)}; needed: a 1-D series (a row or column vector)")
    return arr


def _even_step(t: np.ndarray, path: str) -> float:
    if t.size < 2:
        raise IdentifyError(f"{path}: {t.size} samples; needed: a record of many samples")
    if not np.all(np.isfinite(t)):
        raise IdentifyError(f"{path}: time has non-finite values; needed: finite, evenly spaced times")
    d = np.diff(t)
    dt = float(np.median(d))
    if not dt > 0 or np.max(np.abs(d - dt)) > 0.01 * dt:
        k = int(np.argmax(np.abs(d - dt)))
        raise IdentifyError(f"{path}: time is not evenly spaced (step {d[k]:.6g} s at sample {k}, median "
                            f"{dt:.6g} s); needed: constant sampling (resample the record first)")
    return dt


def _read_hdf5(path: Path) -> dict:
    try:
        with h5py.File(path, "r") as f:
            group = f
            if "identify" in f and isinstance(f["identify"], h5py.Group):
                group = f["identify"]
            elif not any(isinstance(v, h5py.Dataset) for v in f.values()):
                groups = [v for v in f.values() if isinstance(v, h5py.Group)]
                if len(groups) == 1:
                    group = groups[0]
            out, units = {}, {}
            for key, item in group.items():
                if isinstance(item, h5py.Dataset) and item.dtype.kind in "fiub":
                    out[key] = item[()]
                    un = item.attrs.get("units", "")
                    units[key] = un.decode() if isinstance(un, bytes) else str(un)
            out["__units__"] = units
            return out
    except OSError as exc:
        raise IdentifyError(f"{path}: cannot read HDF5 ({exc}); needed: a readable HDF5 file") from None


def _read_mat(path: Path) -> dict:
    from scipy.io import loadmat
    from scipy.io.matlab import MatReadError

    if path.stat().st_size == 0:
        raise IdentifyError(f"{path}: empty file (0 bytes); needed: a .mat file (v4-v7.3) with u, y and t or dt")
    try:
        data = loadmat(path, squeeze_me=False)
    except NotImplementedError:  # v7.3 without the HDF5 signature found above
        raise IdentifyError(f"{path}: MATLAB v7.3 file that is not valid HDF5; needed: a readable .mat") from None
    except (MatReadError, ValueError, OSError, TypeError, KeyError, IndexError) as exc:
        raise IdentifyError(f"{path}: cannot read MATLAB file ({exc}); needed: a .mat file (v4-v7.3)") from None
    return {k: v for k, v in data.items() if not k.startswith("__")}


def _read_csv(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8-sig") as fh:
            lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError) as exc:
        raise IdentifyError(f"{path}: cannot read CSV ({exc}); needed: a text file") from None
    if not lines:
        raise IdentifyError(f"{path}: empty; needed: a header row and data rows")
    header = [h.strip() for h in lines[0].split(",")]
    try:
        rows = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    except ValueError as exc:
        raise IdentifyError(f"{path}: bad CSV data ({exc}); needed: comma-separated numbers "
                            "under one header row") from None
    if rows.shape[1] != len(header):
        raise IdentifyError(f"{path}: {rows.shape[1]} columns of data under {len(header)} names; "
                            f"needed: one name per column ({NAMES_HELP})")
    return {name: rows[:, i] for i, name in enumerate(header)}
