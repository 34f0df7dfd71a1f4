"""The command line's compare options: ω lists, controller lists, ``--set`` sweeps.

Each parser refuses a bad value with a :class:`~piezoctl.errors.ConfigError`
of one line naming the option, the value and what is allowed (exit code 2).
:func:`with_options` merges the options into the config as its
``reference`` and ``compare`` values, so that the resolved ``config.yaml`` of
a compare reproduces it.
"""

from __future__ import annotations

from dataclasses import replace

import yaml

from piezoctl.config import CONTROLLERS, Config
from piezoctl.config.loader import check_value
from piezoctl.config.reader import suggest
from piezoctl.config.schema import CompareConfig
from piezoctl.config.yamlio import NumberLoader
from piezoctl.errors import ConfigError

#: Bounds of an ω given on the command line, rad/s (as for ``simulate``).
OMEGA_RANGE_RAD_S = (1e-3, 1e4)


def split_list(text: str) -> list[str]:
    """Split ``'1,2,[0, 100]'`` on the commas outside brackets and quotes."""
    items, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:i].strip())
            start = i + 1
    items.append(text[start:].strip())
    return items


def parse_value(raw: str):
    """One value as YAML reads it (``1e-3`` a number, ``true`` a boolean, ``[0, 100]`` a list)."""
    try:
        return yaml.load(raw, Loader=NumberLoader)
    except yaml.YAMLError:
        return raw


def parse_set(text: str) -> tuple[str, tuple]:
    """Parse one ``--set PATH=V1,V2,...``.

    Returns
    -------
    name : str
        The path as written.
    values : tuple
        The values, parsed as YAML scalars (or flow lists).

    Raises
    ------
    ConfigError
        No ``=``, an empty path or an empty value.
    """
    allowed = "PATH=V1,V2,... such as proposed.kp=3000,6000 or stage.noise_v=0,1e-3"
    name, eq, rest = text.partition("=")
    name = name.strip()
    if not eq or not name:
        raise ConfigError(f"--set {text}: expected PATH=VALUES; allowed: {allowed}")
    raw = split_list(rest)
    if any(not r for r in raw):
        raise ConfigError(f"--set {text}: empty value; allowed: {allowed}")
    return name, tuple(parse_value(r) for r in raw)


def parse_omegas(text: str) -> tuple[float, ...]:
    """Parse ``--omega 10,30,50`` (rad/s), refusing non-numbers and values out of range."""
    lo, hi = OMEGA_RANGE_RAD_S
    allowed = f"a comma-separated list of numbers, each {lo:g} <= omega <= {hi:g} rad/s"
    out = []
    for raw in split_list(text):
        try:
            w = float(raw)
        except ValueError:
            raise ConfigError(f"--omega = {text!r}: {raw!r} is not a number; allowed: {allowed}") from None
        if not lo <= w <= hi:  # also refuses nan
            raise ConfigError(f"--omega = {text!r}: {raw} rad/s out of range; allowed: {allowed}")
        out.append(w)
    return tuple(dict.fromkeys(out))


def parse_controllers(text: str, cfg: Config) -> tuple[str, ...]:
    """Parse ``--controllers emk,observer`` against the known controllers."""
    out = []
    for name in split_list(text):
        if name not in CONTROLLERS:
            raise ConfigError(f"--controllers = {text!r}: {name!r} is not a controller"
                              f"{suggest(name, CONTROLLERS)}; allowed: {', '.join(CONTROLLERS)}")
        out.append(name)
    return tuple(dict.fromkeys(out))


def with_options(cfg: Config, *, omegas: str | None = None, controllers: str | None = None,
                 duration_s: float | None = None, sets: tuple[str, ...] = (), executor: str | None = None,
                 workers: int | None = None, traces: str | None = None,
                 fail_above_um: float | None = None) -> tuple[Config, dict[str, str]]:
    """Merge the command line's options into the config, as its ``reference`` and ``compare`` values.

    ``--set`` adds to (or replaces) the config's ``compare.sweep``; ``--fail-above``
    sets the threshold of every compared controller.

    Returns
    -------
    cfg : Config
        The resolved config (validated by :func:`prepare` and the loader's rules).
    origins : dict of str to str
        How to name each ``--set`` axis in messages.

    Raises
    ------
    ConfigError
        A bad option value, one line naming the option.
    """
    reference, comp = cfg.reference, cfg.compare
    if omegas is not None:
        reference = replace(reference, omega_rad_s=parse_omegas(omegas))
    if duration_s is not None:
        reference = replace(reference, duration_s=float(duration_s))
    if controllers is not None:
        comp = replace(comp, controllers=parse_controllers(controllers, cfg))
    sweep, origins = dict(comp.sweep), {}
    for text in sets:
        name, values = parse_set(text)
        sweep[name] = values
        origins[name] = f"--set {text}"
    comp = replace(comp, sweep=sweep)
    if executor is not None:  # by the rules the config's fields declare
        comp = replace(comp, executor=check_value(CompareConfig, "executor", executor, "--scheduler"))
    if workers is not None:
        comp = replace(comp, workers=int(workers))
    if traces is not None:
        comp = replace(comp, traces=check_value(CompareConfig, "traces", traces, "--traces"))
    if fail_above_um is not None:
        names = comp.controllers or tuple(cfg.gains)
        comp = replace(comp, thresholds={c: float(fail_above_um) for c in names})
    return replace(cfg, reference=reference, compare=comp), origins
