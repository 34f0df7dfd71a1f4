"""Load and validate a piezoctl YAML configuration.

:func:`load_config` turns a YAML file into a :class:`~piezoctl.config.schema.Config`,
checking every field against the rules of the schema and collecting *all*
problems into one :class:`~piezoctl.errors.ConfigError` (one line per
problem, each naming file, line, field path, value and what is allowed).

A gain set under ``gains:``, the nominal ``model:`` and ``stage.model:`` may
each be given inline as a mapping or as a string: the path, relative to the
config file's directory, of a YAML file holding that mapping.  Such a file is
validated the same way and its problems name that file.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import yaml

from piezoctl.config.reader import (
    ANY,
    NO_VALUE,
    NON_NEGATIVE,
    POSITIVE,
    Interval,
    OffOrRange,
    Reader,
    Section,
)
from piezoctl.config.schema import (
    CONTROLLERS,
    FEEDFORWARD_MODES,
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
from piezoctl.config.sections import (  # noqa: F401  (the key lists are part of this module's API)
    COMPARE_KEYS,
    DEVICE_KEYS,
    IDENTIFICATION_KEYS,
    _compare,
    _device,
    _identification,
)
from piezoctl.config.yamlio import compose, line_of, read_text
from piezoctl.errors import ConfigError

#: Keys of each mapping, in the order :func:`~piezoctl.config.dump_config` writes them.
TOP_KEYS = ("dt_s", "model", "gains", "reference", "stage", "calibration", "device", "identification",
            "compare")
MODEL_KEYS = ("a1", "a2", "b")
#: Keys a model file (e.g. ``model.yaml`` from ``piezoctl identify``) may carry besides
#: MODEL_KEYS: provenance and uncertainty, read and checked but not used by the controllers.
MODEL_FILE_KEYS = ("a1_se", "a2_se", "b_se", "delay_s", "delay_se_s", "order", "zeros", "num",
                   "den", "num_se", "den_se", "fit_percent", "frf_fit_percent", "worst_coherence",
                   "band_hz", "dt_s", "data", "device", "identified_utc", "piezoctl_version")
GAIN_KEYS = {
    "emk": ("lambda", "alpha"),
    "observer": ("lambda", "alpha", "k1"),
    "proposed": ("lambda", "alpha", "k1", "kp", "kq", "rho", "learning_law", "q_filter_hz"),
    "pid": ("kp", "ki", "kd", "tau_c_s", "d_filter_ratio", "notch_hz", "notch_q"),
}
GAIN_REQUIRED = {
    "emk": ("lambda", "alpha"),
    "observer": ("lambda", "alpha", "k1"),
    "proposed": ("lambda", "alpha", "k1", "kp", "kq"),
    "pid": (),
}
REFERENCE_KEYS = ("shape", "trip_um", "offset_um", "omega_rad_s", "duration_s", "smoothing_frac", "file")
DRIFT_KEYS = ("offset", "amplitude", "omega_rad_s")
HYSTERESIS_KEYS = ("operators", "loop_width_frac", "max_threshold_frac", "design_trip_um")
STAGE_KEYS = ("model", "drift", "hysteresis", "noise_v", "seed", "adc_bits", "adc_range_v",
              "dac_bits", "dac_range_v", "amplifier_input_v", "travel_um")
CALIBRATION_KEYS = ("omega_rad_s", "periods", "include_drift", "tolerance_um", "feedforward")

_DT = Interval(lo=0, hi=0.01, lo_open=True)
_SMOOTHING = Interval(lo=0, hi=1, lo_open=True)
_BITS = OffOrRange(8, 24)
_REFERRED = "a mapping, or a path (relative to the config file) of a YAML file holding one"


def default_gains() -> dict[str, GainSet]:
    """The three gain sets of Table 1, used when a config has no ``gains:``.

    Returns
    -------
    dict of str to GainSet
        ``emk``, ``observer`` and ``proposed``.
    """
    return {
        "emk": GainSet("emk", lam=90.0, alpha=4130.0),
        "observer": GainSet("observer", lam=90.0, alpha=4130.0, k1=530.0),
        "proposed": GainSet("proposed", lam=90.0, alpha=4130.0, k1=530.0,
                            kp=6000.0, kq=19.0),
    }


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
        With one line per problem found.
    """
    root = compose(text, source)
    if root is None:
        raise ConfigError(f"{source}:1: file is empty; allowed: a mapping with keys "
                          + ", ".join(TOP_KEYS))
    reader = Reader(source)
    config = _config(reader, root, Path(base_dir))
    if reader.problems:
        raise ConfigError(reader.problems.lines)
    return replace(config, source=source, text=text)


def _config(reader: Reader, root: yaml.Node, base_dir: Path) -> Config:
    top = reader.mapping(root, "", TOP_KEYS)
    if top is None:
        raise ConfigError(reader.problems.lines)
    default = Config()
    # Problems are listed by file and line when raised, whatever the reading order.
    dt_s = top.number("dt_s", default.dt_s, _DT)
    model = _model(top, "model", base_dir, default.model)
    gains = _gains(top, base_dir)
    reference_section = top.section("reference", REFERENCE_KEYS)
    reference = _reference(reference_section, base_dir)
    stage_section = top.section("stage", STAGE_KEYS)
    stage = _stage(stage_section, base_dir)
    _check_span(reader, reference, stage, reference_section, stage_section, top)
    calibration = _calibration(top.section("calibration", CALIBRATION_KEYS), base_dir)
    device = _device(top.section("device", DEVICE_KEYS))
    identification = _identification(top.section("identification", IDENTIFICATION_KEYS))
    compare = _compare(top.section("compare", COMPARE_KEYS))
    return Config(dt_s=dt_s, model=model, gains=gains, reference=reference, stage=stage,
                  calibration=calibration, device=device, identification=identification,
                  compare=compare)


def _mapping_or_file(section: Section, key: str, base_dir: Path, allowed: tuple[str, ...],
                     required: tuple[str, ...], file_only: tuple[str, ...] = ()
                     ) -> tuple[Section | None, str | None]:
    """Read ``section[key]`` as an inline mapping or a referred file.

    Returns the checked mapping (None after a problem) and the referred
    file's path (None when inline).  ``file_only`` keys are allowed only in a
    referred file.
    """
    node = section.nodes[key]
    path = section.sub(key)
    reader = section.reader
    if isinstance(node, yaml.MappingNode):
        return section.section(key, allowed, required), None
    rel = reader.value(node, path)
    if rel is NO_VALUE:
        return None, None
    if not isinstance(node, yaml.ScalarNode) or not isinstance(rel, str) or not rel:
        reader.report(line_of(node), path, "expected a mapping or a file path", _REFERRED, rel)
        return None, None
    name = str(base_dir / rel)
    if not Path(name).is_file():
        reader.report(line_of(node), path, f"refers to a missing file {name}", _REFERRED, rel)
        return None, name
    try:
        text = read_text(name)
    except ConfigError as exc:
        reader.report(line_of(node), path, f"cannot be read ({exc})", _REFERRED, rel)
        return None, name
    try:
        root = compose(text, name)
    except ConfigError as exc:
        for line in exc.problems:
            reader.problems.add(name, 0, line)
        reader.failed.add(path)
        return None, name
    inner = reader.sibling(name)
    if root is None:
        inner.report(1, path, "file is empty", _REFERRED)
        return None, name
    return inner.mapping(root, path, allowed + file_only, required), name


def _model(section: Section, key: str, base_dir: Path, default: ModelParams) -> ModelParams:
    if key not in section.nodes:
        return default
    inline = isinstance(section.nodes[key], yaml.MappingNode)
    model, source = _mapping_or_file(section, key, base_dir, MODEL_KEYS,
                                     MODEL_KEYS if inline else (), file_only=MODEL_FILE_KEYS)
    if model is None:
        return default
    if source is not None and not _model_file(model):
        return default
    return ModelParams(
        a1=model.number("a1", default.a1, NON_NEGATIVE),
        a2=model.number("a2", default.a2, POSITIVE),
        b=model.number("b", default.b, POSITIVE),
        source=source,
    )


def _gains(top: Section, base_dir: Path) -> dict[str, GainSet]:
    if "gains" not in top.nodes:
        return default_gains()
    section = top.section("gains", CONTROLLERS, unknown="unknown controller")
    if section is None:
        return {}
    node = top.nodes["gains"]
    if isinstance(node, yaml.MappingNode) and not node.value:
        top.reader.report(line_of(node), "gains", "must list at least one gain set",
                          ", ".join(CONTROLLERS), {})
    return {name: _gain_set(section, name, base_dir) for name in section.nodes}


def _gain_set(gains: Section, name: str, base_dir: Path) -> GainSet:
    default = GainSet(name, lam=0.0, alpha=0.0)
    entry, source = _mapping_or_file(gains, name, base_dir, GAIN_KEYS[name],
                                     GAIN_REQUIRED[name], file_only=("controller",))
    if entry is None:
        return replace(default, source=source)
    if "controller" in entry.nodes:
        node = entry.nodes["controller"]
        value = entry.reader.value(node, entry.sub("controller"))
        if value != name:
            entry.reader.report(line_of(node), entry.sub("controller"),
                                f"does not match the key gains.{name} it is referred from",
                                name, value)
    return GainSet(
        controller=name,
        lam=entry.number("lambda", default.lam, POSITIVE),
        alpha=entry.number("alpha", default.alpha, POSITIVE),
        k1=entry.number("k1", default.k1, POSITIVE),
        kp=entry.number("kp", default.kp, NON_NEGATIVE),
        kq=entry.number("kq", default.kq, NON_NEGATIVE),
        rho=entry.number("rho", default.rho, POSITIVE),
        learning_law=entry.choice("learning_law", default.learning_law, LEARNING_LAWS),
        q_filter_hz=entry.number("q_filter_hz", default.q_filter_hz, NON_NEGATIVE),
        ki=entry.number("ki", default.ki, NON_NEGATIVE),
        kd=entry.number("kd", default.kd, NON_NEGATIVE),
        tau_c_s=entry.number("tau_c_s", default.tau_c_s, POSITIVE),
        d_filter_ratio=entry.number("d_filter_ratio", default.d_filter_ratio, POSITIVE),
        notch_hz=entry.number("notch_hz", default.notch_hz, NON_NEGATIVE),
        notch_q=entry.number("notch_q", default.notch_q, POSITIVE),
        source=source,
    )


def _reference(section: Section | None, base_dir: Path) -> ReferenceConfig:
    default = ReferenceConfig()
    if section is None:
        return default
    shape = section.choice("shape", default.shape, REFERENCE_SHAPES)
    file = _file_path(section, "file", base_dir)
    if shape == "file" and file is None and "file" not in section.nodes:
        section.reader.report(section.key_line("shape"), section.sub("file"),
                              "missing: reference.shape = file needs a file",
                              "a CSV or HDF5 file with one period of x_um")
    return ReferenceConfig(
        shape=shape,
        trip_um=section.number("trip_um", default.trip_um, POSITIVE),
        offset_um=section.number("offset_um", default.offset_um, ANY),
        omega_rad_s=section.numbers("omega_rad_s", default.omega_rad_s, POSITIVE),
        duration_s=section.number("duration_s", default.duration_s, POSITIVE),
        smoothing_frac=section.number("smoothing_frac", default.smoothing_frac, _SMOOTHING),
        file=file,
    )


def _file_path(section: Section, key: str, base_dir: Path) -> str | None:
    """A path (relative to the config's folder) that must name an existing file."""
    if key not in section.nodes:
        return None
    node = section.nodes[key]
    value = section.reader.value(node, section.sub(key))
    if value is NO_VALUE or value is None:  # `file: null`, as dump_config writes an unset path
        return None
    if not isinstance(value, str) or not value:
        section.reader.report(line_of(node), section.sub(key), "expected a file path",
                              "a path relative to the config file", value)
        return None
    name = str(base_dir / value)
    if not Path(name).is_file():
        section.reader.report(line_of(node), section.sub(key), f"refers to a missing file {name}",
                              "an existing file", value)
        return None
    # Absolute, so that the resolved config written into a run folder still finds it.
    return str(Path(name).resolve())


def _stage(section: Section | None, base_dir: Path) -> StageConfig:
    default = StageConfig()
    if section is None:
        return default
    return StageConfig(
        model=_model(section, "model", base_dir, default.model),
        drift=_drift(section.section("drift", DRIFT_KEYS)),
        hysteresis=_hysteresis(section.section("hysteresis", HYSTERESIS_KEYS)),
        noise_v=section.number("noise_v", default.noise_v, NON_NEGATIVE),
        seed=section.integer("seed", default.seed, NON_NEGATIVE),
        adc_bits=section.integer("adc_bits", default.adc_bits, _BITS),
        adc_range_v=section.pair("adc_range_v", default.adc_range_v),
        dac_bits=section.integer("dac_bits", default.dac_bits, _BITS),
        dac_range_v=section.pair("dac_range_v", default.dac_range_v),
        amplifier_input_v=section.pair("amplifier_input_v", default.amplifier_input_v),
        travel_um=section.pair("travel_um", default.travel_um),
    )


def _drift(section: Section | None) -> DriftConfig:
    default = DriftConfig()
    if section is None:
        return default
    return DriftConfig(
        offset=section.number("offset", default.offset, ANY),
        amplitude=section.number("amplitude", default.amplitude, ANY),
        omega_rad_s=section.number("omega_rad_s", default.omega_rad_s, NON_NEGATIVE),
    )


def _hysteresis(section: Section | None) -> HysteresisConfig:
    default = HysteresisConfig()
    if section is None:
        return default
    return HysteresisConfig(
        operators=section.integer("operators", default.operators, Interval(lo=1, hi=200)),
        loop_width_frac=section.number("loop_width_frac", default.loop_width_frac,
                                       Interval(lo=0, hi=0.5, hi_open=True)),
        max_threshold_frac=section.number("max_threshold_frac", default.max_threshold_frac,
                                          Interval(lo=0, hi=1, lo_open=True, hi_open=True)),
        design_trip_um=section.number("design_trip_um", default.design_trip_um, POSITIVE),
    )


def _calibration(section: Section | None, base_dir: Path) -> CalibrationConfig:
    default = CalibrationConfig()
    if section is None:
        return default
    return CalibrationConfig(
        omega_rad_s=section.number("omega_rad_s", default.omega_rad_s, POSITIVE),
        periods=section.integer("periods", default.periods, Interval(lo=2)),
        include_drift=section.boolean("include_drift", default.include_drift),
        tolerance_um=section.number("tolerance_um", default.tolerance_um, POSITIVE),
        feedforward=_feedforward(section, base_dir, default.feedforward),
    )


def _feedforward(section: Section, base_dir: Path, default: str) -> str:
    """``calibration.feedforward``: calibrated, off (YAML's bare ``off`` is false), or a hysteresis.h5."""
    if "feedforward" not in section.nodes:
        return default
    node, path = section.nodes["feedforward"], section.sub("feedforward")
    value = section.reader.value(node, path)
    if value is NO_VALUE:
        return default
    if value is False:
        return "off"
    if value in FEEDFORWARD_MODES:
        return value
    allowed = "calibrated, off, or the path (relative to the config) of a hysteresis.h5"
    if not isinstance(value, str) or not value:
        section.reader.report(line_of(node), path, "expected calibrated, off or a file path", allowed, value)
        return default
    name = base_dir / value
    if not name.is_file():
        section.reader.report(line_of(node), path, f"refers to a missing file {name}", allowed, value)
        return default
    return str(name.resolve())


def _check_span(reader: Reader, reference: ReferenceConfig, stage: StageConfig,
                reference_section: Section | None, stage_section: Section | None,
                top: Section) -> None:
    """Refuse a reference whose span leaves the stage travel."""
    involved = {"reference", "reference.trip_um", "reference.offset_um",
                "stage", "stage.travel_um"}
    if involved & reader.failed:
        return
    lo = reference.offset_um
    hi = reference.offset_um + reference.trip_um
    t_lo, t_hi = stage.travel_um
    if t_lo <= lo and hi <= t_hi:
        return
    if reference_section is not None and reference_section.nodes.keys() & {"trip_um",
                                                                            "offset_um"}:
        key = "trip_um" if "trip_um" in reference_section.nodes else "offset_um"
        line = line_of(reference_section.nodes[key])
    elif stage_section is not None and "travel_um" in stage_section.nodes:
        line = line_of(stage_section.nodes["travel_um"])
    else:
        line = top.line
    reader.report(line, "reference", f"spans {lo!r}..{hi!r} µm (offset_um..offset_um + "
                  f"trip_um), outside stage travel {t_lo!r}..{t_hi!r} µm",
                  f"{t_lo!r} <= offset_um and offset_um + trip_um <= {t_hi!r} "
                  "(stage.travel_um)")


def _model_file(model: Section) -> bool:
    """Check the optional keys of a model file; False if it cannot give eq 4's a1, a2, b."""
    for key in ("a1_se", "a2_se", "b_se", "delay_s", "delay_se_s"):
        model.number(key, 0.0, NON_NEGATIVE)
    for key in ("fit_percent", "frf_fit_percent"):
        model.number(key, 0.0, Interval(hi=100))
    model.number("worst_coherence", 0.0, Interval(lo=0, hi=1))
    model.number("dt_s", 1e-4, POSITIVE)
    model.pair("band_hz", (1.0, 2.0))
    for key in ("num", "den", "num_se", "den_se"):
        model.numbers(key, (0.0,))
    order = model.integer("order", 2, Interval(lo=1))
    zeros = model.integer("zeros", 0, Interval(lo=0))
    if (order, zeros) != (2, 0):
        line = model.key_line("order" if "order" in model.nodes else "zeros")
        model.reader.report(line, model.sub("order"), f"holds an order-{order} model with {zeros} "
                            "zeros; the controllers need eq 4's b/(s^2 + a1 s + a2)",
                            "order 2 with 0 zeros (piezoctl identify --order 2 --zeros 0)")
        return False
    missing = [key for key in MODEL_KEYS if key not in model.nodes]
    for key in missing:
        model.reader.report(model.line, model.sub(key), "missing required key",
                            "a mapping with keys " + ", ".join(MODEL_KEYS + MODEL_FILE_KEYS)
                            + " (required: " + ", ".join(MODEL_KEYS) + ")")
    return True
