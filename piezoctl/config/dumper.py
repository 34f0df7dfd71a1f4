"""Write a :class:`~piezoctl.config.schema.Config` back as YAML.

:func:`config_to_dict` gives plain data with the YAML key names (``lambda``,
not ``lam``), tuples as lists and referred files resolved inline, without the
provenance fields ``source`` and ``text``; :func:`dump_config` writes it as
YAML text that :func:`~piezoctl.config.load_config_text` reads back to an
equal config (apart from provenance).
"""

from __future__ import annotations

from dataclasses import fields, is_dataclass

import yaml

from piezoctl.config.loader import GAIN_KEYS
from piezoctl.config.schema import Config, GainSet

#: Dataclass field names whose YAML key differs.
_YAML_NAME = {"lam": "lambda"}
_PROVENANCE = ("source", "text")


def _plain(value):
    """Dataclasses to dicts, tuples to lists, recursively."""
    if isinstance(value, GainSet):
        return gain_set_to_dict(value)
    if is_dataclass(value):
        return {_YAML_NAME.get(f.name, f.name): _plain(getattr(value, f.name))
                for f in fields(value) if f.name not in _PROVENANCE}
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (tuple, list)):
        return [_plain(item) for item in value]
    return value


def gain_set_to_dict(gains: GainSet) -> dict:
    """The keys a gain set of its controller may have (the controller is its key), YAML names."""
    allowed = GAIN_KEYS.get(gains.controller, GAIN_KEYS["proposed"])
    plain = {_YAML_NAME.get(f.name, f.name): getattr(gains, f.name) for f in fields(gains)}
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
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None,
                          allow_unicode=True, width=100)
