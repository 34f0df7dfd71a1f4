"""Write a :class:`~piezoctl.config.schema.Config` back as YAML.

:func:`config_to_dict` gives plain data with the YAML key names (``lambda``,
not ``lam``), tuples as lists and referred files resolved inline, without the
provenance fields ``source`` and ``text``; the keys are those the schema
declares for a file (:mod:`piezoctl.config.inputs`), so the dump follows
the declarations.  :func:`dump_config` writes it as YAML text that
:func:`~piezoctl.config.load_config_text` reads back to an equal config
(apart from provenance).
"""

from __future__ import annotations

from dataclasses import is_dataclass
from typing import Any

import yaml

from piezoctl.config import inputs
from piezoctl.config.schema import Config, GainSet


def _plain(value: Any) -> Any:
    """Dataclasses to dicts (file keys only), tuples to lists, recursively."""
    if isinstance(value, GainSet):
        return gain_set_to_dict(value)
    if is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        return {key: _plain(getattr(value, name)) for name, key in inputs.file_keys(cls)}
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (tuple, list)):
        return [_plain(item) for item in value]
    return value


def gain_set_to_dict(gains: GainSet) -> dict:
    """The keys a gain set of its controller may have (the controller is its key), YAML names."""
    controller = gains.controller if gains.controller in ("emk", "observer", "proposed", "pid") else "proposed"
    allowed = inputs.gain_keys(controller)[0]
    plain = {key: getattr(gains, name) for name, key in inputs.file_keys(GainSet)}
    return {key: plain[key] for key in allowed}


def config_to_dict(cfg: Config) -> dict:
    """Plain-data form of a config, keyed as in the YAML file.

    Parameters
    ----------
    cfg : Config
        The configuration.

    Returns
    -------
    dict
        Sections in file order; referred gain-set and model files inline;
        ``source`` and ``text`` left out.
    """
    return _plain(cfg)


class _NoAliasDumper(yaml.SafeDumper):
    """Writes every value in full: no ``&id001`` anchors for values that happen to be shared."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def dump_config(cfg: Config) -> str:
    """YAML text of a config, readable by :func:`~piezoctl.config.load_config_text`.

    Parameters
    ----------
    cfg : Config
        The configuration.

    Returns
    -------
    str
        Block-style YAML with flow-style leaves (``travel_um: [0.0, 100.0]``).
    """
    return yaml.dump(config_to_dict(cfg), Dumper=_NoAliasDumper, sort_keys=False, default_flow_style=None,
                     allow_unicode=True, width=100)
