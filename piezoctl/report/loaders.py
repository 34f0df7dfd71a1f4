"""Reading a run folder into plain data objects for the report.

A run folder may hold any of ``traces.h5`` (simulate, compare, track,
identify), ``hysteresis.h5`` (calibrate, and beside tracking runs),
``frf.h5`` and ``model.yaml`` (identify), ``mae.json`` (compare) and
``config.yaml``.  :func:`load_run_folder` reads what is there and nothing
else; the traces of a tracking run are read only when a figure asks for them,
one dataset at a time (:class:`Traces`), so a sweep of hundreds of runs costs
one pass over the attributes and a figure reads only what it draws.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from piezoctl.errors import DataError, MissingInputError
from piezoctl.io.hysteresis_file import read_hysteresis_file
from piezoctl.units import UM_PER_V

KNOWN_FILES = ("traces.h5", "hysteresis.h5", "frf.h5")


def _py(value):
    """An HDF5 attribute as a plain Python value (str, float, int, list)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return [_py(v) for v in value.tolist()] if value.dtype.kind in "SO" else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _attrs(obj) -> dict:
    return {k: _py(v) for k, v in obj.attrs.items()}


def _dataset_names(group) -> tuple[str, ...]:
    """Names of the datasets (not subgroups) in an HDF5 group, without reading them."""
    return tuple(k for k in group if group.get(k, getclass=True) is h5py.Dataset)


class Traces(Mapping):
    """The datasets of one run group by name, each read from the file when first used, then kept.

    A figure reads only what it draws (a comparison needs ``t``, ``x_d``,
    ``x``, ``e`` of each run, not its seven other traces); ``name in traces``
    and iteration read nothing.  ``e`` is ``x - x_d`` where the file has no
    ``e``.

    Parameters
    ----------
    path : Path
        The traces.h5.
    group : str
        Name of the group under ``/runs``.
    names : sequence of str
        Its datasets.
    """

    def __init__(self, path: Path, group: str, names) -> None:
        self.path, self.group = path, group
        self._stored = tuple(names)
        derived = ("e",) if "e" not in self._stored and {"x", "x_d"} <= set(self._stored) else ()
        self._names = self._stored + derived
        self._data: dict[str, np.ndarray] = {}

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._data:
            if key not in self._names:
                raise KeyError(key)
            if key in self._stored:
                try:
                    with h5py.File(self.path, "r") as f:
                        self._data[key] = f["runs"][self.group][key][()]
                except (OSError, KeyError) as exc:
                    raise DataError(f"{self.path}: cannot read {key!r} of run {self.group!r} ({exc})") from None
            else:
                self._data[key] = self["x"] - self["x_d"]
        return self._data[key]

    def __contains__(self, key: object) -> bool:
        return key in self._names

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


@dataclass
class TrackingRun:
    """One closed-loop run: a group ``/runs/<name>`` of traces.h5.

    Attributes
    ----------
    name : str
        Group name.
    controller : str
    omega_rad_s : float
        Reference angular velocity, rad/s.
    attrs : dict
        Group attributes (metrics ``mae_um``, ... in µm and V, gains, dt_s ...).
    path : Path
        The traces.h5 it lives in.
    datasets : tuple of str
        The group's datasets (listed when the file is loaded); empty: listed
        when the traces are first used.
    """

    name: str
    controller: str
    omega_rad_s: float
    attrs: dict
    path: Path
    datasets: tuple[str, ...] = ()
    _traces: Traces | None = field(default=None, repr=False)

    @property
    def traces(self) -> Traces:
        """The group's datasets, each read on first use: ``t`` (s), ``x_d``, ``x``, ``e`` (µm), ``u`` (V) ..."""
        if self._traces is None:
            names = self.datasets or self._list_datasets()
            for need in ("t", "x_d", "x"):
                if need not in names:
                    raise DataError(f"{self.path}: run {self.name!r} has no {need} trace")
            self._traces = Traces(self.path, self.name, names)
        return self._traces

    def _list_datasets(self) -> tuple[str, ...]:
        try:
            with h5py.File(self.path, "r") as f:
                return _dataset_names(f["runs"][self.name])
        except (OSError, KeyError) as exc:
            raise DataError(f"{self.path}: cannot read run {self.name!r} ({exc})") from None

    def metric(self, key: str) -> float | None:
        """A metric attribute (``mae_um`` ...), or None if absent."""
        v = self.attrs.get(key)
        return float(v) if isinstance(v, (int, float)) else None

    @property
    def period_s(self) -> float:
        """Reference period 2π/ω, s."""
        return float(self.attrs.get("period_s", 2.0 * np.pi / self.omega_rad_s))


@dataclass
class HysteresisData:
    """The calibrated table of hysteresis.h5 (eq 5-6).

    Attributes
    ----------
    phase_rad : ndarray, shape (M,)
        Phase grid, rad.
    h1_v : ndarray, shape (M,)
        h1 of eq (5), sensor V (1 V = 10 µm).
    u_loop_v : ndarray or None
        Averaged calibration input, V.
    y_loop_um : ndarray or None
        Averaged calibration output, µm.
    a_in_v, a_out_v : float
        |A_in| (V) and |A_out| (sensor V).
    attrs : dict
        Root attributes (``meta_omega_rad_s``, ``meta_trip_um``, ``meta_device`` ...).
    """

    phase_rad: np.ndarray
    h1_v: np.ndarray
    u_loop_v: np.ndarray | None
    y_loop_um: np.ndarray | None
    a_in_v: float
    a_out_v: float
    attrs: dict

    @property
    def omega_rad_s(self) -> float:
        """Angular velocity of the calibration loop, rad/s."""
        return float(self.attrs.get("meta_omega_rad_s", 1.0))

    def table(self):
        """The :class:`~piezoctl.models.static.StaticHysteresis` for eq (6) look-ups."""
        from piezoctl.models.static import StaticHysteresis

        return StaticHysteresis(h1_v=np.ascontiguousarray(self.h1_v, dtype=float),
                                a_in_v=self.a_in_v, a_out_v=self.a_out_v)


@dataclass
class FrfData:
    """A measured frequency response and its fitted model (frf.h5).

    Attributes
    ----------
    freq_hz : ndarray, shape (F,)
        Frequencies, Hz.
    measured, fitted : ndarray of complex, shape (F,)
        Responses, sensor V per amplifier-input V.
    coherence : ndarray or None
        Magnitude-squared coherence, 0..1.
    attrs : dict
        a1, a2, b (and ``*_se``), delay_s, order, fit_percent, band_lo_hz, ...
    """

    freq_hz: np.ndarray
    measured: np.ndarray
    fitted: np.ndarray | None
    coherence: np.ndarray | None
    attrs: dict


@dataclass
class RunFolder:
    """Everything a run folder holds that the report can show.

    Attributes
    ----------
    path : Path
    kind : str
        ``simulate``, ``compare``, ``track``, ``identify``, ``calibrate`` or the
        root attribute ``kind`` of traces.h5.
    root_attrs : dict
        traces.h5 root attributes (piezoctl_version, created_utc, status ...).
    config_yaml : str or None
    runs : list of TrackingRun
        Every tracking run, in file order.
    mae_rows : list of dict
        mae.json's rows, or rows made from the runs' attributes.
    hysteresis : HysteresisData or None
    frf : FrfData or None
    identify_traces : dict or None
        ``t`` (s), ``u`` (V), ``y`` (sensor V) of ``/identify``.
    model_yaml : str or None
    """

    path: Path
    kind: str
    root_attrs: dict = field(default_factory=dict)
    config_yaml: str | None = None
    runs: list[TrackingRun] = field(default_factory=list)
    mae_rows: list[dict] = field(default_factory=list)
    hysteresis: HysteresisData | None = None
    frf: FrfData | None = None
    identify_traces: dict | None = None
    model_yaml: str | None = None

    @property
    def device(self) -> str:
        """Who produced the data, as best the files tell."""
        for src in (self.root_attrs, self.frf.attrs if self.frf else {},
                    self.runs[0].attrs if self.runs else {}):
            if src.get("device"):
                return str(src["device"])
        if self.kind in ("simulate", "compare"):
            return "sim (piezoctl virtual stage)"
        if self.hysteresis is not None and self.hysteresis.attrs.get("meta_device"):
            return str(self.hysteresis.attrs["meta_device"])
        return "unknown"

    @property
    def device_simulated(self) -> bool:
        """Whether the data came from a simulated device (the config's virtual stage), as the files declare
        it (``device_simulated``, the device's capability); files older than that attribute: by its name."""
        for src in (self.root_attrs, self.frf.attrs if self.frf else {},
                    self.runs[0].attrs if self.runs else {}):
            if "device_simulated" in src:
                return bool(src["device_simulated"])
        if self.hysteresis is not None and "meta_device_simulated" in self.hysteresis.attrs:
            return bool(self.hysteresis.attrs["meta_device_simulated"])
        return self.kind in ("simulate", "compare") or self.device.startswith("sim")

    @property
    def status(self) -> str | None:
        """A hardware session's outcome (``completed``, ``aborted: ...``), else None."""
        s = self.root_attrs.get("status")
        return None if s is None else str(s)


def load_traces(path: Path) -> tuple[dict, list[TrackingRun], dict | None]:
    """Root attributes, tracking runs (traces not read) and ``/identify`` of a traces.h5."""
    try:
        with h5py.File(path, "r") as f:
            root = _attrs(f)
            runs = []
            for name, g in (f["runs"].items() if "runs" in f else ()):
                a = _attrs(g)
                w = a.get("omega_rad_s")
                if not isinstance(w, (int, float)) or not w > 0:
                    raise DataError(f"{path}: run {name!r} has no positive omega_rad_s attribute")
                runs.append(TrackingRun(name, str(a.get("controller", name.split("_w")[0])), float(w), a, path,
                                        _dataset_names(g)))
            ident = None
            if "identify" in f:
                ident = {k: f["identify"][k][()] for k in f["identify"] if isinstance(f["identify"][k], h5py.Dataset)}
    except OSError as exc:
        raise DataError(f"{path}: cannot read HDF5 traces ({exc})") from None
    return root, runs, ident


def load_hysteresis_data(path: Path) -> HysteresisData:
    """Read hysteresis.h5 (loops are optional: tracking folders store only h1)."""
    table, u, y, attrs = read_hysteresis_file(path)
    return HysteresisData(table.phase_rad, table.h1_v, u, None if y is None else y * UM_PER_V,
                          table.a_in_v, table.a_out_v, {k: _py(v) for k, v in attrs.items()})


def load_frf(path: Path) -> FrfData:
    """Read frf.h5: ``freq_hz``, ``h_re``/``h_im``, optional ``fit_re``/``fit_im`` and ``coherence``."""
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("freq_hz", "h_re", "h_im") if k not in f]
            if missing:
                raise DataError(f"{path}: not a frequency-response file (missing {', '.join(missing)})")
            freq = f["freq_hz"][()]
            h = f["h_re"][()] + 1j * f["h_im"][()]
            fit = f["fit_re"][()] + 1j * f["fit_im"][()] if "fit_re" in f and "fit_im" in f else None
            coh = f["coherence"][()] if "coherence" in f else None
            attrs = _attrs(f)
    except OSError as exc:
        raise DataError(f"{path}: cannot read frequency response ({exc})") from None
    return FrfData(freq, h, fit, coh, attrs)


def _rows_from_runs(runs: list[TrackingRun]) -> list[dict]:
    keys = ("mae_um", "rmse_um", "max_abs_e_um", "mae_last_period_um", "u_min_v", "u_max_v")
    return [{"controller": r.controller, "omega_rad_s": r.omega_rad_s, "key": r.name,
             "status": str(r.attrs.get("status", "ok")), **{k: r.metric(k) for k in keys}} for r in runs]


def load_mae_json(path: Path) -> list[dict]:
    """mae.json: compare's document ``{"rows": [...], ...}`` (or a bare list of rows).

    Each row has at least controller and omega_rad_s.
    """
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read MAE table ({exc})") from None
    rows = doc.get("rows") if isinstance(doc, dict) else doc
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "controller" in r and "omega_rad_s" in r
                                             for r in rows):
        raise DataError(f"{path}: expected a JSON list of rows with controller and omega_rad_s")
    return rows


def load_run_folder(path: Path) -> RunFolder:
    """Read a run folder of any kind.

    Parameters
    ----------
    path : Path
        The folder that ``calibrate``, ``simulate``, ``compare``, ``identify``
        or a hardware session wrote.

    Returns
    -------
    RunFolder

    Raises
    ------
    DataError
        Not a folder, none of the known files in it, or a malformed file.
    """
    path = Path(path)
    if not path.is_dir():
        raise MissingInputError(f"{path}: run folder not found")
    if not any((path / n).is_file() for n in KNOWN_FILES):
        raise DataError(f"{path}: not a run folder; expected one of {', '.join(KNOWN_FILES)} in it")
    rf = RunFolder(path=path, kind="unknown")
    if (path / "traces.h5").is_file():
        rf.root_attrs, rf.runs, rf.identify_traces = load_traces(path / "traces.h5")
        rf.kind = str(rf.root_attrs.get("kind", "unknown"))
        rf.config_yaml = rf.root_attrs.get("config_yaml")
    if (path / "hysteresis.h5").is_file():
        rf.hysteresis = load_hysteresis_data(path / "hysteresis.h5")
    if (path / "frf.h5").is_file():
        rf.frf = load_frf(path / "frf.h5")
    if (path / "model.yaml").is_file():
        rf.model_yaml = (path / "model.yaml").read_text()
    if (path / "config.yaml").is_file():
        rf.config_yaml = (path / "config.yaml").read_text()
    if rf.kind == "unknown":
        rf.kind = "identify" if rf.frf is not None else "calibrate" if rf.hysteresis is not None else "unknown"
    if not rf.root_attrs and rf.hysteresis is not None:
        rf.root_attrs = {k: rf.hysteresis.attrs[k] for k in ("piezoctl_version", "created_utc")
                         if k in rf.hysteresis.attrs}
    if (path / "mae.json").is_file():
        rf.mae_rows = load_mae_json(path / "mae.json")
    elif rf.runs:
        rf.mae_rows = _rows_from_runs(rf.runs)
    return rf


def grid_runs(runs: list[TrackingRun], limit: int = 36) -> list[TrackingRun]:
    """One run per (controller, ω): the plainly named one (``<controller>_w<ω>``) if any, else the first.

    A sweep holds many variants per pair; the report draws figures for these
    representatives only (at most ``limit``) and lists the rest in its table.
    """
    chosen: dict[tuple[str, float], TrackingRun] = {}
    for r in runs:
        key = (r.controller, r.omega_rad_s)
        plain = r.name == f"{r.controller}_w{r.omega_rad_s:g}"
        if key not in chosen or (plain and chosen[key].name != f"{r.controller}_w{r.omega_rad_s:g}"):
            chosen[key] = r
    order = {"emk": 0, "observer": 1, "proposed": 2}
    out = sorted(chosen.values(), key=lambda r: (r.omega_rad_s, order.get(r.controller, 9), r.controller))
    return out[:limit]
