"""Expanding a compare into runs: config overrides, sweep axes and run keys.

A compare runs every controller at every ω of the config, and, with a sweep,
at every point of the cartesian product of the sweep's axes.  An axis is a
dotted config path with a list of values (``gains.proposed.kp`` or its
shorthand ``proposed.kp``, ``stage.noise_v``, ...), from ``--set`` or the
config's ``compare.sweep``.

An override is applied by rewriting the config's plain-data form
(:func:`~piezoctl.config.config_to_dict`) and validating the result again with
:func:`~piezoctl.config.load_config_text`, so every swept value meets the same
rules, and the same one-line errors, as a value written in the file.

A gain of one controller is expanded only for that controller: sweeping
``proposed.kp`` over 3 values with 3 controllers and 3 ω gives 3 EMK, 3
observer-based and 9 proposed runs, not 27 (the other 12 would repeat).

Every run is keyed by a hash of what it computes (:func:`run_key`): the
controller, ω, the duration and the resolved config, reduced to the parts a
run depends on.  The key names the run's part file, which is what makes a
compare resumable.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

from piezoctl.config import CONTROLLERS, Config, config_to_dict, load_config_text
from piezoctl.config.loader import load_config_data
from piezoctl.config.reader import suggest
from piezoctl.errors import ConfigError

#: Paths that cannot be swept, and why.
NOT_SWEPT = {
    "reference.omega_rad_s": "ω is an axis of its own; use --omega",
    "compare": "the compare section configures the sweep itself",
}


def resolve_path(name: str, tree: dict, origin: str) -> tuple[str, ...]:
    """The full key path of a dotted ``name`` in a config's plain-data ``tree``.

    ``<controller>.<key>`` is short for ``gains.<controller>.<key>``.

    Raises
    ------
    ConfigError
        A key that does not exist (with the allowed keys), a path that ends
        at a section instead of a value, or a path that cannot be swept.
    """
    parts = tuple(name.split("."))
    if parts[0] in CONTROLLERS:
        parts = ("gains",) + parts
    full = ".".join(parts)
    for prefix, why in NOT_SWEPT.items():
        if full == prefix or full.startswith(prefix + "."):
            raise ConfigError(f"{origin}: {full} cannot be swept ({why}); allowed: any other config value")
    node = tree
    for i, key in enumerate(parts):
        if not isinstance(node, dict):
            raise ConfigError(f"{origin}: {'.'.join(parts[:i])} is a value, not a section; "
                              f"allowed: the path of a value, such as {'.'.join(parts[:i])}")
        if key not in node:
            where = ".".join(parts[: i + 1])
            raise ConfigError(f"{origin}: {where}: unknown key{suggest(key, list(node))}; "
                              f"allowed: {', '.join(map(str, node)) or 'nothing'}")
        node = node[key]
    if isinstance(node, dict):
        raise ConfigError(f"{origin}: {full} is a section, not a value; allowed: one of its keys "
                          f"{', '.join(map(str, node))}")
    return parts


def get_path(tree: dict, path: tuple[str, ...]):
    """The value at ``path`` in a nested dict."""
    for key in path:
        tree = tree[key]
    return tree


def with_overrides(tree: dict, overrides) -> dict:
    """A copy of ``tree`` with each ``(path, value)`` of ``overrides`` set (shares untouched parts)."""
    out = dict(tree)
    for path, value in overrides:
        node = out
        for key in path[:-1]:
            node[key] = dict(node[key])
            node = node[key]
        node[path[-1]] = value
    return out


def validate_tree(tree: dict, origin: str, base_dir: Path) -> Config:
    """Validate a plain-data config as a config file is validated; problems name ``origin``.

    The data goes to :func:`~piezoctl.config.loader.load_config_data` as it is:
    the same rules as the YAML text it would be written as, without the YAML
    round trip (which was most of the cost of planning a large sweep).

    Raises
    ------
    ConfigError
        One line per problem: ``<origin>: <path> = <value> <problem>; allowed: ...``.
    """
    defaults = _default_tree()
    # A section left out takes its defaults: only the sections that differ are validated as given.
    sparse = {k: v for k, v in tree.items() if defaults.get(k, ...) != v}
    try:
        return load_config_data(sparse, source="<sweep>", base_dir=base_dir)
    except ConfigError as exc:
        lines = [re.sub(r"^<sweep>:\d+: ", "", line) for line in exc.problems]
        raise ConfigError([f"{origin}: {line}" for line in lines]) from None


@functools.lru_cache(maxsize=1)
def _default_tree() -> dict:
    """The plain-data form of the config an empty file gives."""
    return config_to_dict(load_config_text("{}\n"))


@dataclass(frozen=True)
class Axis:
    """One swept config value.

    Attributes
    ----------
    name : str
        The path as the user wrote it (``proposed.kp``); the column name.
    path : tuple of str
        The full key path (``('gains', 'proposed', 'kp')``).
    values : tuple
        The values, as validated (``3000`` read as ``3000.0`` where the field is a float).
    """

    name: str
    path: tuple[str, ...]
    values: tuple

    @property
    def controller(self) -> str | None:
        """The controller whose gain this is, or None for a value every run shares."""
        return self.path[1] if self.path[0] == "gains" else None


def build_axes(cfg: Config, sweep: dict[str, tuple], base_dir: Path,
               origins: dict[str, str] | None = None) -> list[Axis]:
    """Resolve and validate each axis of a sweep, value by value.

    Parameters
    ----------
    cfg : Config
        The base config.
    sweep : dict of str to tuple
        Path as written -> values.
    base_dir : Path
        Directory of the config (for files it refers to).
    origins : dict of str to str, optional
        How to name each axis in messages (``--set proposed.kp=...``); default
        ``compare.sweep.<name>``.

    Raises
    ------
    ConfigError
        A bad path, or a value the config's rules refuse.
    """
    tree = _run_tree(cfg)
    axes: list = []
    seen: dict = {}
    for name, values in sweep.items():
        origin = (origins or {}).get(name, f"compare.sweep.{name}")
        path = resolve_path(name, tree, origin)
        if path in seen:
            raise ConfigError(f"{origin}: {'.'.join(path)} is swept twice (also by {seen[path]}); "
                              "allowed: each path once")
        seen[path] = origin
        normal = []
        for v in values:
            checked = validate_tree(with_overrides(tree, [(path, v)]), f"{origin} ({_show(v)})", base_dir)
            normal.append(get_path(config_to_dict(checked), path))
        unique = []
        for v in normal:
            if v not in unique:
                unique.append(v)
        axes.append(Axis(name, path, tuple(unique)))
    return axes


@dataclass(frozen=True)
class RunSpec:
    """Everything one run needs; picklable, sent to the workers.

    Attributes
    ----------
    index : int
        Position in the plan.
    key : str
        :func:`run_key` of the run (16 hex digits).
    controller : str
    omega_rad_s : float
        Reference angular velocity, rad/s.
    duration_s : float
        Run length, s.
    point : tuple of (str, value)
        The swept values of this run (only the axes that apply to its controller).
    config : Config
        The run's validated config (``text`` left empty).
    table_key : str
        Which calibrated table the feedforward uses.
    group : str
        Group name under ``/runs`` in traces.h5.
    keep_traces : bool
        Whether the run's traces are kept.
    saturation_frac : float
        Largest fraction of samples with u at the amplifier rail before the run fails as saturated.
    """

    index: int
    key: str
    controller: str
    omega_rad_s: float
    duration_s: float
    point: tuple
    config: Config
    table_key: str
    group: str
    keep_traces: bool
    saturation_frac: float


def _run_tree(cfg: Config) -> dict:
    """The plain-data config of the runs: everything but the compare section."""
    tree = config_to_dict(cfg)
    tree.pop("compare", None)
    return tree


def run_key(controller: str, omega_rad_s: float, duration_s: float, tree: dict,
            feedforward: str) -> str:
    """Hash (16 hex digits) of what one run computes.

    Parameters
    ----------
    controller : str
    omega_rad_s, duration_s : float
        rad/s and s.
    tree : dict
        The run's resolved config (:func:`~piezoctl.config.config_to_dict`);
        of ``gains`` only the run's own gain set counts, and of ``reference``
        everything but the ω list and the duration (given on their own).
    feedforward : str
        Identifies the hysteresis table (a calibration key or a file's hash).
    """
    reduced = {k: v for k, v in tree.items() if k not in ("compare", "gains")}
    reduced["gain_set"] = tree.get("gains", {}).get(controller)
    reduced["reference"] = {k: v for k, v in tree.get("reference", {}).items()
                            if k not in ("omega_rad_s", "duration_s")}
    payload = {"controller": controller, "omega_rad_s": float(omega_rad_s),
               "duration_s": float(duration_s), "config": reduced, "feedforward": feedforward}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def traces_kept(policy: str, swept: bool, index: int) -> bool:
    """Whether the run at ``index`` keeps its traces under ``policy`` (see CompareConfig.traces)."""
    if policy == "auto":
        return not swept
    if policy.startswith("first:"):
        return index < int(policy.split(":", 1)[1])
    return policy == "all"


@dataclass
class Plan:
    """The runs of a compare, in order.

    Attributes
    ----------
    specs : list of RunSpec
    axes : list of Axis
    controllers : tuple of str
    omegas_rad_s : tuple of float
    base_keys : dict of (str, float) to str
        Key of the run of each (controller, ω) at the config's own values
        (no override), when the plan has it: the runs set beside the paper.
    table_configs : dict of str to Config
        One config per distinct calibration, keyed by ``RunSpec.table_key``.
    """

    specs: list[RunSpec]
    axes: list[Axis]
    controllers: tuple[str, ...]
    omegas_rad_s: tuple[float, ...]
    base_keys: dict
    table_configs: dict


def plan_compare(cfg: Config, axes: list[Axis], feedforward, base_dir: Path) -> Plan:
    """Expand a compare into its runs.

    Parameters
    ----------
    cfg : Config
        The resolved config; ``cfg.compare`` gives the controllers, the traces
        policy and the saturation limit, ``cfg.reference`` the ω and the duration.
    axes : list of Axis
        From :func:`build_axes`.
    feedforward : callable
        ``feedforward(point_cfg) -> (table_key, identity)``: which table a
        run's config uses and a string identifying it (for the run key).
    base_dir : Path
        Directory of the config.

    Raises
    ------
    ConfigError
        A controller without a gain set, an axis that applies to no compared
        controller, or a combination of values the config's rules refuse.
    """
    from piezoctl.config.loader import gain_set

    controllers = cfg.compare.controllers or tuple(cfg.gains)
    for c in controllers:
        gain_set(cfg, c)  # raises for a controller without a gain set
    for a in axes:
        if a.controller is not None and a.controller not in controllers:
            raise ConfigError(f"sweep {a.name}: is a gain of {a.controller}, which is not compared; "
                              f"allowed: gains of {', '.join(controllers)}")
    tree = _run_tree(cfg)
    omegas = cfg.reference.omega_rad_s
    specs: list = []
    base_keys: dict = {}
    table_configs: dict = {}
    cache: dict = {}
    swept = bool(axes)
    for c in controllers:
        mine = [a for a in axes if a.controller in (None, c)]
        for combo in itertools.product(*(a.values for a in mine)):
            overrides = tuple((a.path, v) for a, v in zip(mine, combo, strict=False))
            ident = json.dumps(overrides, default=str)
            if ident not in cache:
                if overrides:
                    shown = ", ".join(f"{a.name}={_show(v)}" for a, v in zip(mine, combo, strict=False))
                    point_cfg = validate_tree(with_overrides(tree, overrides), f"sweep point {shown}",
                                              base_dir)
                    point_cfg = replace(point_cfg, text="", source=cfg.source)
                else:
                    point_cfg = replace(cfg, text="")
                table_key, ff = feedforward(point_cfg)
                table_configs.setdefault(table_key, point_cfg)
                cache[ident] = (point_cfg, _run_tree(point_cfg), table_key, ff)
            point_cfg, point_tree, table_key, ff = cache[ident]
            point = tuple((a.name, v) for a, v in zip(mine, combo, strict=False))
            is_base = all(get_path(tree, a.path) == v for a, v in zip(mine, combo, strict=False))
            for w in omegas:
                duration = point_cfg.reference.duration_s
                key = run_key(c, w, duration, point_tree, ff)
                index = len(specs)
                group = f"{c}_w{w:g}" + (f"_{key[:10]}" if swept else "")
                specs.append(RunSpec(index, key, c, float(w), float(duration), point, point_cfg, table_key,
                                     group, traces_kept(cfg.compare.traces, swept, index),
                                     cfg.compare.saturation_frac))
                if is_base:
                    base_keys[(c, float(w))] = key
    unique: dict = {}
    for s in specs:
        unique.setdefault(s.key, s)
    if len(unique) < len(specs):  # values that validate to the same config
        specs = [replace(s, index=i) for i, s in enumerate(unique.values())]
    return Plan(specs, axes, tuple(controllers), tuple(omegas), base_keys, table_configs)


def _show(value) -> str:
    """A value as written on the command line."""
    if isinstance(value, float):
        return f"{value:g}"
    return json.dumps(value) if isinstance(value, (list, dict)) else str(value)
