"""Load and validate a piezoctl YAML configuration.

:func:`load_config` turns a YAML file into a :class:`~piezoctl.config.schema.Config`:
the text is composed within limits (:mod:`piezoctl.config.yamlio`), turned into
plain data with the line of every value, referred files are read into it,
pydantic validates it against the declarations of :mod:`piezoctl.config.schema`,
and the checks that span fields run.  *All* problems are collected into one
:class:`~piezoctl.errors.ConfigError`, one line per problem, each naming file,
line, field path, value and what is allowed.

A gain set under ``gains:``, the nominal ``model:`` and ``stage.model:`` may
each be given inline as a mapping or as a string: the path, relative to the
config file's directory, of a YAML file holding that mapping.  Such a file is
validated the same way and its problems name that file.  The contents of a
referred file that is not such a mapping are never shown, and a file outside
the config's folder must be a valid one (keys it declares) or is refused
whole, naming only its path.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

from piezoctl.config import inputs
from piezoctl.config.budget import budget_problems
from piezoctl.config.reader import Problems, problems_of
from piezoctl.config.schema import CONTROLLERS, Config, GainSet, ModelParams
from piezoctl.config.yamlio import Found, Lines, compose, dotted, read_text, to_data
from piezoctl.errors import ConfigError

_REFERRED = "a mapping, or a path (relative to the config file) of a YAML file holding one"
#: Feedforward choices that are not a file.
FEEDFORWARD_CHOICES = ("calibrated", "off")


def _keys(cls: type) -> tuple[str, ...]:
    return tuple(inputs.yaml_name(cls, f.name) for f in inputs.file_fields(cls))


def _section_keys() -> dict[str, tuple[str, ...]]:
    from piezoctl.config import schema as s

    return {"TOP_KEYS": _keys(s.Config), "MODEL_KEYS": _keys(s.ModelParams),
            "REFERENCE_KEYS": _keys(s.ReferenceConfig), "DRIFT_KEYS": _keys(s.DriftConfig),
            "HYSTERESIS_KEYS": _keys(s.HysteresisConfig), "STAGE_KEYS": _keys(s.StageConfig),
            "CALIBRATION_KEYS": _keys(s.CalibrationConfig), "DEVICE_KEYS": _keys(s.DeviceConfig),
            "IDENTIFICATION_KEYS": _keys(s.IdentificationConfig), "COMPARE_KEYS": _keys(s.CompareConfig),
            "MODEL_FILE_KEYS": _keys(s.ModelFileInfo)}


def __getattr__(name: str) -> Any:
    """The key lists (``TOP_KEYS``, ``GAIN_KEYS``, ...), derived from the schema on first use."""
    if not name.endswith(("_KEYS", "_REQUIRED")):
        raise AttributeError(name)
    if name == "GAIN_KEYS":
        return {c: inputs.gain_keys(c)[0] for c in CONTROLLERS}
    if name == "GAIN_REQUIRED":
        return {c: inputs.gain_keys(c)[1] for c in CONTROLLERS}
    keys = _section_keys()
    if name in keys:
        return keys[name]
    raise AttributeError(name)


def default_gains() -> dict[str, GainSet]:
    """The three gain sets of Table 1 (see :func:`piezoctl.config.schema.default_gains`)."""
    from piezoctl.config.schema import default_gains as table1

    return table1()


def gain_set(cfg: Config, controller: str) -> GainSet:
    """The gain set of ``controller`` in ``cfg``.

    ``pid`` need not be listed: without a ``gains.pid`` entry it takes its
    defaults, the IMC tuning rule on the config's model (see
    :mod:`piezoctl.controllers.pid`).

    Raises
    ------
    ConfigError
        The config has no gain set for ``controller``.
    """
    if controller in cfg.gains:
        return cfg.gains[controller]
    if controller == "pid":
        return GainSet("pid", lam=0.0, alpha=0.0)
    raise ConfigError(
        f"controller = {controller!r} has no gain set in the config; allowed: {', '.join(cfg.gains)}, pid"
    )


def load_config(path: str | os.PathLike) -> Config:
    """Read, validate and return the configuration in a YAML file.

    Parameters
    ----------
    path : str or path-like
        The YAML file.  Referred gain-set and model files are relative to its
        directory.

    Returns
    -------
    Config
        With ``source=str(path)`` and ``text`` the file's text.

    Raises
    ------
    ConfigError
        With one line per problem found.
    """
    text = read_text(path)
    return load_config_text(text, source=str(path), base_dir=Path(path).parent)


def load_config_text(text: str, source: str = "<string>",
                     base_dir: str | os.PathLike = ".") -> Config:
    """Validate YAML text as a configuration.

    Parameters
    ----------
    text : str
        YAML text.
    source : str
        Name used in messages and stored as ``Config.source``.
    base_dir : str or path-like
        Directory that referred files are relative to.

    Returns
    -------
    Config
        The validated configuration.

    Raises
    ------
    ConfigError
        With one line per problem found, including a run that would allocate
        more than :func:`piezoctl.config.budget.max_run_bytes`.
    """
    root = compose(text, source)
    if root is None:
        raise ConfigError(f"{source}:1: file is empty; allowed: a mapping with keys " + ", ".join(_keys(Config)))
    lines, found = Lines(), Problems(source)
    raw: list[Found] = []
    data = to_data(root, source, lines, raw)
    found.extend(raw)
    return _load_data(data, source, base_dir, lines, found, text)


def load_config_data(data: dict, source: str = "<data>", base_dir: str | os.PathLike = ".") -> Config:
    """Validate plain data as :func:`load_config_text` validates the YAML text it would be dumped as.

    For data already in memory (a sweep point: :func:`~piezoctl.config.config_to_dict` with
    overrides): the same rules and messages, without writing and parsing YAML, so without
    lines (each problem names ``<source>:1``).  ``data`` is not modified.

    Raises
    ------
    ConfigError
        As :func:`load_config_text`.
    """
    import copy

    lines = Lines()
    lines.value[()] = (source, 1)  # every problem is placed at the top of the (virtual) document
    return _load_data(copy.deepcopy(data), source, base_dir, lines, Problems(source), "")


def _load_data(data: Any, source: str, base_dir: str | os.PathLike, lines: Lines, found: Problems,
               text: str) -> Config:
    """The validation of :func:`load_config_text` from the plain data on (``data`` is modified)."""
    refs = Referrer(Path(base_dir), lines, found)
    sources = refs.read_all(data)
    _resolve_data_paths(data, Path(base_dir), lines, found)
    cfg, failed = _validate(data, lines, found)
    if cfg is not None:
        found.extend(_cross_checks(cfg, lines, failed))
        if not found:
            found.extend(budget_problems(cfg, lines))
    if found:
        raise ConfigError(found.lines)
    assert cfg is not None
    return replace(_with_sources(cfg, sources), source=source, text=text)


def _validate(data: Any, lines: Lines, found: Problems) -> tuple[Config | None, set[tuple]]:
    """Validate the data; after problems, again without the values that failed.

    Returns the config (None if even that fails) and the paths that failed, so that the
    checks spanning several fields still run on the fields that are valid, and skip the others.
    """
    from pydantic import ValidationError

    failed: set[tuple] = set()
    for attempt in range(3):
        try:
            return inputs.adapter().validate_python(data), failed
        except ValidationError as exc:
            if attempt == 0:
                found.extend(problems_of(exc, lines, inputs.config_class(), data))
            for error in exc.errors(include_url=False):
                loc = tuple(p for p in error["loc"] if p != "[key]")
                loc = loc if error["type"] not in ("missing", "missing_argument") else loc[:-1]
                while loc and not isinstance(loc[-1], str):
                    loc = loc[:-1]
                failed.add(loc)
                _drop(data, loc)
    return None, failed


def _drop(data: Any, loc: tuple) -> None:
    """Delete the value at ``loc`` (the whole data when ``loc`` is empty)."""
    for part in loc[:-1]:
        data = data.get(part) if isinstance(data, dict) else None
    if isinstance(data, dict) and loc:
        data.pop(loc[-1], None)
    elif not loc and isinstance(data, dict):
        data.clear()


class Referrer:
    """Reads the gain-set and model files a config refers to into its data."""

    def __init__(self, base_dir: Path, lines: Lines, found: Problems) -> None:
        self.base_dir = base_dir
        self.folder = base_dir.resolve()
        self.lines = lines
        self.found = found

    def read_all(self, data: Any) -> dict[tuple, str]:
        """Replace each path by the mapping it names; return path -> file for provenance."""
        if not isinstance(data, dict):
            return {}
        sources: dict[tuple, str] = {}
        sites: list[tuple[dict, tuple, str]] = [(data, ("model",), "model")]
        if isinstance(data.get("stage"), dict):
            sites.append((data["stage"], ("stage", "model"), "model"))
        if isinstance(data.get("gains"), dict):
            sites += [(data["gains"], ("gains", name), "gain set") for name in data["gains"]]
        for holder, path, what in sites:
            key = path[-1]
            if isinstance(holder.get(key), str):
                name = self.read(holder, path, what)
                if name is not None:
                    sources[path] = name
        if data.get("gains") == {} and any(p[0] == "gains" for _, p, _ in sites):
            del data["gains"]  # every entry had a problem, already reported
        return sources

    def _refuse(self, path: tuple, text: str) -> None:
        source, line = self.lines.of_value(path)
        self.found.report(source, line, path, text)

    def read(self, holder: dict, path: tuple, what: str) -> str | None:
        """Read the file ``holder[key]`` names into ``holder[key]`` (deleted after a problem)."""
        key = path[-1]
        name = self._read(holder, path, what)
        if name is None:
            del holder[key]
        return name

    def _read(self, holder: dict, path: tuple, what: str) -> str | None:
        key = path[-1]
        rel = holder[key]
        shown = f"{dotted(path)} = {rel!r}"
        if not rel:
            self._refuse(path, f"{shown} expected a mapping or a file path; allowed: {_REFERRED}")
            return None
        name = str(self.base_dir / rel)
        try:
            resolved = Path(name).resolve()
            inside = resolved.is_relative_to(self.folder)
            is_file = resolved.is_file()
        except (OSError, RuntimeError):
            inside, is_file = False, False
        if not is_file:
            self._refuse(path, f"{shown} refers to a missing file {name}; allowed: {_REFERRED}")
            return None
        where = "" if inside else ", outside the config's folder,"
        not_one = f"{shown} refers to {name}{where} which is not a {what} file; allowed: {_REFERRED}"
        try:
            text = read_text(name)
            root = compose(text, name)
        except ConfigError as exc:
            if not inside:
                self._refuse(path, not_one)
            else:
                for line in exc.problems:  # syntax errors name their file and line, never content
                    head, _, rest = line.partition(": ")
                    file, _, number = head.rpartition(":")
                    self.found.report(file or name, int(number) if number.isdigit() else 1, path, rest)
            return None
        if root is None:
            self.found.report(name, 1, path, f"{dotted(path)}: file is empty; allowed: {_REFERRED}")
            return None
        inner = Lines()
        raw: list[Found] = []
        value = to_data(root, name, inner, raw, prefix=path)
        if not isinstance(value, dict):
            self._refuse(path, f"{shown} refers to {name}{where} which is not a YAML mapping; allowed: {_REFERRED}")
            return None
        if not inside and (raw or not self._known_keys(value, path, what)):
            self._refuse(path, not_one)
            return None
        self.found.extend(raw)
        self.lines.value.update(inner.value)
        self.lines.key.update(inner.key)
        self.lines.key[path] = (name, root.start_mark.line + 1)
        self.lines.value[path] = (name, root.start_mark.line + 1)
        if what == "gain set":
            self._controller_key(value, path)
        elif not self._model_info(value, path):
            return None
        holder[key] = value
        return name

    def _known_keys(self, value: dict, path: tuple, what: str) -> bool:
        if what == "gain set":
            allowed = set(inputs.gain_keys(str(path[-1]))[0]) | {"controller"}
        else:
            allowed = set(_keys(ModelParams)) | set(inputs.model_file_keys())
        return set(value) <= allowed

    def _controller_key(self, value: dict, path: tuple) -> None:
        if "controller" not in value:
            return
        named = value.pop("controller")
        if named != path[-1]:
            source, line = self.lines.of_value(path + ("controller",))
            self.found.report(source, line, path, f"{dotted(path + ('controller',))} = {named!r} does not match "
                              f"the key gains.{path[-1]} it is referred from; allowed: {path[-1]}")

    def _model_info(self, value: dict, path: tuple) -> bool:
        """Check and drop the extra keys of a model file; False if it is not eq 4's model."""
        from pydantic import ValidationError

        info = {k: value.pop(k) for k in list(value) if k in inputs.model_file_keys()}
        try:
            checked = inputs.model_file_adapter().validate_python(info)
        except ValidationError as exc:
            self.found.extend(problems_of(exc, self.lines, inputs.model_file_class(), info, prefix=path))
            return True
        if (checked.order, checked.zeros) != (2, 0):
            key = "order" if "order" in info else "zeros"
            source, line = self.lines.of_key(path + (key,))
            self.found.report(source, line, path, f"{dotted(path + ('order',))}: holds an order-{checked.order} "
                              f"model with {checked.zeros} zeros; the controllers need eq 4's b/(s^2 + a1 s + a2); "
                              "allowed: order 2 with 0 zeros (piezoctl identify --order 2 --zeros 0)")
            return False
        return True


def _resolve_data_paths(data: Any, base_dir: Path, lines: Lines, found: Problems) -> None:
    """Make ``reference.file`` and a ``calibration.feedforward`` file absolute, refusing missing files."""
    if not isinstance(data, dict):
        return
    for section, key, keep in (("reference", "file", ()), ("calibration", "feedforward", FEEDFORWARD_CHOICES)):
        holder = data.get(section)
        if not isinstance(holder, dict):
            continue
        value = holder.get(key)
        if not isinstance(value, str) or value in keep or not value:
            continue
        path = (section, key)
        name = base_dir / value
        if not name.is_file():
            source, line = lines.of_value(path)
            also = " or " + ", ".join(keep) if keep else ""
            found.report(source, line, path, f"{dotted(path)} = {value!r} refers to a missing file {name}; "
                         f"allowed: an existing file (relative to the config){also}")
            del holder[key]
        else:
            # Absolute, so that the resolved config written into a run folder still finds it.
            holder[key] = str(name.resolve())


def _with_sources(cfg: Config, sources: dict[tuple, str]) -> Config:
    """The config with ``source`` set on the model and gain sets read from files."""
    if ("model",) in sources:
        cfg = replace(cfg, model=replace(cfg.model, source=sources[("model",)]))
    if ("stage", "model") in sources:
        cfg = replace(cfg, stage=replace(cfg.stage, model=replace(cfg.stage.model, source=sources[("stage", "model")])))
    gains = {name: replace(g, source=sources[("gains", name)]) if ("gains", name) in sources else g
             for name, g in cfg.gains.items()}
    return replace(cfg, gains=gains)


def _cross_checks(cfg: Config, lines: Lines, failed: set[tuple] = frozenset()) -> list[Found]:  # type: ignore[assignment]
    """The rules that span fields: the reference inside the travel, zeros below order, a file reference.

    A rule involving a field that ``failed`` (or its section) is not checked.
    """
    def valid(*paths: tuple) -> bool:
        return not any(p[: len(f)] == f for p in paths for f in failed)

    found: list[Found] = []
    ref, stage = cfg.reference, cfg.stage
    lo, hi = ref.offset_um, ref.offset_um + ref.trip_um
    t_lo, t_hi = stage.travel_um
    if valid(("reference", "trip_um"), ("reference", "offset_um"), ("stage", "travel_um")) \
            and not (t_lo <= lo and hi <= t_hi):
        given = [p for p in (("reference", "trip_um"), ("reference", "offset_um"), ("stage", "travel_um"))
                 if p in lines.key]
        source, line = lines.of_key(given[0]) if given else lines.of_value(())
        found.append(Found(source, line, ("reference",), f"reference: spans {lo!r}..{hi!r} µm (offset_um..offset_um"
                           f" + trip_um), outside stage travel {t_lo!r}..{t_hi!r} µm; allowed: {t_lo!r} <= "
                           f"offset_um and offset_um + trip_um <= {t_hi!r} (stage.travel_um)"))
    ident = cfg.identification
    if valid(("identification", "zeros"), ("identification", "order")) and ident.zeros >= ident.order:
        source, line = lines.of_key(("identification", "zeros"))
        found.append(Found(source, line, ("identification", "zeros"),
                           f"identification.zeros = {ident.zeros} must be below order = {ident.order}; "
                           f"allowed: 0 <= zeros < {ident.order}"))
    if valid(("reference", "shape"), ("reference", "file")) and ref.shape == "file" and ref.file is None:
        source, line = lines.of_key(("reference", "shape"))
        found.append(Found(source, line, ("reference", "file"), "reference.file: missing: reference.shape = "
                           "file needs a file; allowed: a CSV or HDF5 file with one period of x_um"))
    if not math.isfinite(cfg.model.static_gain):
        source, line = lines.of_key(("model",))
        found.append(Found(source, line, ("model",), "model: b / a2 is not finite; allowed: a finite static gain"))
    return found


def check_value(section: type, field_name: str, value: Any, label: str) -> Any:
    """Validate one value by a field's declared rule, for a command-line option that sets it.

    Parameters
    ----------
    section : type
        The schema class (``CompareConfig``).
    field_name : str
        The field (``'traces'``).
    value
        The option's value, as parsed.
    label : str
        How to name it in a message (``'--traces'``).

    Returns
    -------
    The value as the config would hold it.

    Raises
    ------
    ConfigError
        One line: ``--traces = 'sometimes' is not a traces policy; allowed: ...``.
    """
    from pydantic import ValidationError

    try:
        return inputs.field_adapter(section, field_name).validate_python(value)
    except ValidationError as exc:
        error = exc.errors(include_url=False)[0]
        ctx = error.get("ctx") or {}
        problem = ctx.get("problem", error.get("msg", "is not allowed"))
        allowed = str(ctx.get("allowed", "see `piezoctl schema`")).replace("{name}", field_name)
        raise ConfigError(f"{label} = {value!r} {problem}; allowed: {allowed}") from None
