"""Experiment configuration: typed schema, YAML loading/validation and dumping.

Use :func:`load_config` to read a YAML file into a validated, frozen
:class:`Config`; :func:`dump_config` writes one back.
"""

from piezoctl.config.dumper import config_to_dict, dump_config, gain_set_to_dict
from piezoctl.config.loader import default_gains, gain_set, load_config, load_config_text
from piezoctl.config.schema import (
    CONTROLLERS,
    LEARNING_LAWS,
    REFERENCE_SHAPES,
    CalibrationConfig,
    Config,
    DriftConfig,
    GainSet,
    HysteresisConfig,
    ModelParams,
    ReferenceConfig,
    StageConfig,
)

__all__ = [
    "CONTROLLERS",
    "LEARNING_LAWS",
    "REFERENCE_SHAPES",
    "CalibrationConfig",
    "Config",
    "DriftConfig",
    "GainSet",
    "HysteresisConfig",
    "ModelParams",
    "ReferenceConfig",
    "StageConfig",
    "config_to_dict",
    "default_gains",
    "gain_set",
    "gain_set_to_dict",
    "dump_config",
    "load_config",
    "load_config_text",
]
