"""Experiment configuration: typed schema, YAML loading/validation and dumping.

Every field is declared once, in :mod:`piezoctl.config.schema`; the allowed
keys, defaults, bounds, validation (pydantic), the JSON Schema
(``piezoctl schema``) and the dump derive from that declaration.  Use
:func:`load_config` to read a YAML file into a validated, frozen
:class:`Config`; :func:`dump_config` writes one back.
"""

from piezoctl.config.budget import check_run_size, run_bytes
from piezoctl.config.dumper import config_to_dict, dump_config, gain_set_to_dict
from piezoctl.config.loader import default_gains, gain_set, load_config, load_config_text
from piezoctl.config.schema import (
    CONTROLLERS,
    LEARNING_LAWS,
    REFERENCE_SHAPES,
    CalibrationConfig,
    CompareConfig,
    Config,
    DeviceConfig,
    DriftConfig,
    GainSet,
    HysteresisConfig,
    IdentificationConfig,
    ModelParams,
    ReferenceConfig,
    StageConfig,
)

__all__ = [
    "CONTROLLERS",
    "LEARNING_LAWS",
    "REFERENCE_SHAPES",
    "CalibrationConfig",
    "CompareConfig",
    "Config",
    "DeviceConfig",
    "DriftConfig",
    "GainSet",
    "HysteresisConfig",
    "IdentificationConfig",
    "ModelParams",
    "ReferenceConfig",
    "StageConfig",
    "check_run_size",
    "config_to_dict",
    "default_gains",
    "gain_set",
    "gain_set_to_dict",
    "dump_config",
    "load_config",
    "load_config_text",
    "run_bytes",
]
