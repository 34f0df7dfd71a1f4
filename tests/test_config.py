"""Tests of piezoctl.config: loading, validation messages and dumping."""

from __future__ import annotations

import textwrap
from dataclasses import fields, replace
from pathlib import Path

import pytest
import yaml

from piezoctl.config import (
    CalibrationConfig,
    Config,
    DriftConfig,
    GainSet,
    HysteresisConfig,
    ModelParams,
    ReferenceConfig,
    StageConfig,
    config_to_dict,
    default_gains,
    dump_config,
    load_config,
    load_config_text,
    loader,
)
from piezoctl.config.yamlio import NumberLoader
from piezoctl.errors import ConfigError, PiezoctlError

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"
GAIN_FILE = ROOT / "configs" / "gains" / "table1-proposed.yaml"
MODEL_FILE = ROOT / "configs" / "models" / "paper-eq4.yaml"
BAD = "configs/bad.yaml"


def problems_of(text: str, source: str = BAD, base_dir: str | Path = ".") -> list[str]:
    """The problem lines of a config that must fail to load."""
    with pytest.raises(ConfigError) as info:
        load_config_text(textwrap.dedent(text), source=source, base_dir=base_dir)
    assert str(info.value) == "\n".join(info.value.problems)
    return info.value.problems


def only_problem(text: str, **kwargs) -> str:
    found = problems_of(text, **kwargs)
    assert len(found) == 1, found
    return found[0]


def strip(cfg: Config) -> Config:
    """The config without provenance (source, text), for comparisons."""
    return replace(
        cfg, source=None, text="",
        model=replace(cfg.model, source=None),
        gains={name: replace(g, source=None) for name, g in cfg.gains.items()},
        stage=replace(cfg.stage, model=replace(cfg.stage.model, source=None)),
    )


# -- the paper's set-up ------------------------------------------------------


def test_paper_yaml_has_the_papers_numbers():
    cfg = load_config(PAPER)
    assert cfg.source == str(PAPER)
    assert cfg.text == PAPER.read_text(encoding="utf-8")
    assert cfg.dt_s == 1.0e-4
    assert (cfg.model.a1, cfg.model.a2, cfg.model.b) == (6.50e2, 5.19e5, 5.53e5)  # eq 60's nominal a1
    assert cfg.model.source is None
    assert list(cfg.gains) == ["emk", "observer", "proposed"]
    assert cfg.gains["emk"] == GainSet("emk", lam=90.0, alpha=4130.0)
    assert cfg.gains["observer"] == GainSet("observer", lam=90.0, alpha=4130.0, k1=530.0)
    assert cfg.gains["proposed"] == GainSet("proposed", lam=90.0, alpha=4130.0, k1=530.0,
                                            kp=6000.0, kq=19.0, rho=1.0e5,
                                            learning_law="continuous")
    assert cfg.reference == ReferenceConfig("sine", 90.0, 0.0, (10.0, 30.0, 50.0), 5.0)
    stage = cfg.stage
    assert stage.model == ModelParams(a1=1650.0, a2=5.19e5, b=5.53e5)  # eq 60's plant
    assert stage.drift == DriftConfig(offset=1.0e5, amplitude=3.0e3, omega_rad_s=1.0e-3)
    assert (stage.hysteresis.operators, stage.hysteresis.loop_width_frac,
            stage.hysteresis.max_threshold_frac) == (12, 0.13, 0.9)
    assert (stage.noise_v, stage.seed, stage.adc_bits, stage.dac_bits) == (1.0e-3, 0, 16, 16)
    assert stage.adc_range_v == stage.dac_range_v == (-10.0, 10.0)
    assert stage.amplifier_input_v == (-2.0, 12.0)
    assert stage.travel_um == (0.0, 100.0)
    assert cfg.calibration == CalibrationConfig(1.0, 5, False, 0.05, "calibrated")


def test_paper_yaml_writes_out_the_defaults():
    assert strip(load_config(PAPER)) == strip(load_config_text("dt_s: 1.0e-4"))
    assert load_config_text("dt_s: 1.0e-4").gains == default_gains()


def test_types_are_exact():
    cfg = load_config(PAPER)
    assert type(cfg.stage.seed) is int and type(cfg.stage.hysteresis.operators) is int
    assert type(cfg.gains["emk"].lam) is float and type(cfg.reference.trip_um) is float
    assert isinstance(cfg.reference.omega_rad_s, tuple)
    assert isinstance(cfg.stage.travel_um, tuple)


# -- numbers -----------------------------------------------------------------


@pytest.mark.parametrize("text, value", [
    ("5e3", 5000.0), ("1e-4", 1e-4), ("5.19e5", 5.19e5), ("+1E+3", 1000.0),
    ("-2", -2.0), (".5", 0.5), ("1.0e-4", 1e-4), ("-3.5e-2", -0.035), ("1.e3", 1000.0),
])
def test_number_forms_people_write_are_numbers(text, value):
    cfg = load_config_text(f"stage:\n  drift:\n    offset: {text}\n")
    assert cfg.stage.drift.offset == value
    assert type(cfg.stage.drift.offset) is float


def test_number_loader_resolves_exponents_only_for_numbers():
    data = yaml.load("a: 5e3\nb: 1e-4\nc: e5\nd: 5e\ne: abc\nf: 12\n", Loader=NumberLoader)
    assert data == {"a": 5000.0, "b": 1e-4, "c": "e5", "d": "5e", "e": "abc", "f": 12}
    assert type(data["a"]) is float
    # plain PyYAML (YAML 1.1) would have read 5e3 as a string
    assert yaml.safe_load("a: 5e3") == {"a": "5e3"}


def test_integral_float_accepted_for_integer_fields():
    cfg = load_config_text("stage: {hysteresis: {operators: 12.0}, seed: 3.0}")
    assert cfg.stage.hysteresis.operators == 12 and type(cfg.stage.hysteresis.operators) is int
    assert cfg.stage.seed == 3 and type(cfg.stage.seed) is int
    big = 2**60 + 1
    assert load_config_text(f"stage: {{seed: {big}}}").stage.seed == big


def test_single_omega_becomes_a_tuple():
    assert load_config_text("reference: {omega_rad_s: 20}").reference.omega_rad_s == (20.0,)


# -- one message per class of error -----------------------------------------

# Each case: YAML text, expected line, path, value as shown, allowed text.
ERROR_CASES = {
    "below bound": ("""\
        dt_s: 1.0e-4
        gains:
          proposed:
            lambda: 90
            alpha: 4130
            k1: 530
            kp: -3
            kq: 19
        """, 7, "gains.proposed.kp", "-3.0", "must be >= 0; allowed: 0 <= kp"),
    "above bound": ("model: {a1: 1, a2: 2, b: 3}\ndt_s: 0.5\n", 2, "dt_s", "0.5",
                    "1e-06 <= dt_s <= 0.01"),
    "open bound": ("stage:\n  hysteresis:\n    loop_width_frac: 0.5\n", 3,
                   "stage.hysteresis.loop_width_frac", "0.5", "0 <= loop_width_frac < 0.5"),
    "quoted number": ("reference:\n  shape: sine\n  trip_um: '5e3'\n", 3, "reference.trip_um",
                      "'5e3'", "0 < trip_um"),
    "string number": ('calibration:\n  tolerance_um: "abc"\n', 2, "calibration.tolerance_um",
                      "'abc'", "0 < tolerance_um"),
    "boolean number": ("stage:\n  noise_v: true\n", 2, "stage.noise_v", "true",
                       "0 <= noise_v"),
    "nan": ("stage:\n  seed: 1\n  drift:\n    amplitude: .nan\n", 4, "stage.drift.amplitude",
            "nan", "must be finite; allowed: -1e+09 <= amplitude"),
    "inf": ("reference:\n  duration_s: .inf\n", 2, "reference.duration_s", "inf",
            "must be finite"),
    "minus inf": ("reference:\n  offset_um: -.inf\n", 2, "reference.offset_um", "-inf",
                  "must be finite"),
    "non-integer": ("stage:\n  hysteresis:\n    operators: 12.5\n", 3,
                    "stage.hysteresis.operators", "12.5", "1 <= operators <= 200"),
    "quoted integer": ("stage:\n  seed: '3'\n", 2, "stage.seed", "'3'",
                       "without quotes); allowed: an integer, 0 <= seed"),
    "integer bound": ("calibration:\n  periods: 1\n", 2, "calibration.periods", "1",
                      "2 <= periods"),
    "bits": ("stage:\n  dac_bits: 4\n", 2, "stage.dac_bits", "4",
             "dac_bits = 0 (off) or 8 <= dac_bits <= 24"),
    "not a boolean": ("calibration:\n  include_drift: 1\n", 2, "calibration.include_drift",
                      "1", "true or false"),
    "bad choice": ("gains:\n  proposed: {lambda: 90, alpha: 4130, k1: 530, kp: 1, kq: 1,\n"
                   "             learning_law: contnuous}\n", 3,
                   "gains.proposed.learning_law", "'contnuous'", "continuous, literal"),
    "bad shape": ("reference:\n  shape: square\n", 2, "reference.shape", "'square'", "sine"),
    "empty list": ("reference:\n  omega_rad_s: []\n", 2, "reference.omega_rad_s", "[]",
                   "0 < omega_rad_s"),
    "list element": ("reference:\n  omega_rad_s:\n    - 10\n    - -30\n", 4,
                     "reference.omega_rad_s[1]", "-30.0", "0 < omega_rad_s"),
    "pair length": ("stage:\n  adc_range_v: [-10, 0, 10]\n", 2, "stage.adc_range_v",
                    "[-10, 0, 10]", "[lo, hi]"),
    "pair order": ("stage:\n  amplifier_input_v: [12, -2]\n", 2, "stage.amplifier_input_v",
                   "[12.0, -2.0]", "lo < hi"),
    "not a mapping": ("stage:\n  seed: 0\n  drift: 3\n", 3, "stage.drift", "3",
                      "a mapping with keys offset, amplitude, omega_rad_s"),
    "model not a mapping": ("model: 42\n", 1, "model", "42", "a mapping, or a path"),
    "top level not a mapping": ("- 1\n- 2\n", 1, "top level", "[1, 2]",
                                "a mapping with keys dt_s, model, gains"),
    "gains empty": ("dt_s: 1.0e-4\ngains: {}\n", 2, "gains", "{}", "emk, observer, proposed"),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_each_error_names_file_line_path_value_and_allowed(case):
    text, line, path, value, allowed = ERROR_CASES[case]
    message = only_problem(text)
    assert message.startswith(f"{BAD}:{line}: {path} = {value} "), message
    assert "allowed: " in message
    assert allowed in message


@pytest.mark.parametrize("text, line, path, suggestion, allowed", [
    ("gains:\n  proposed:\n    lambda: 90\n    alpha: 4130\n    k1: 530\n    kp: 6000\n"
     "    kpp: 6000\n    kq: 19\n", 7, "gains.proposed.kpp", "did you mean kp?",
     "lambda, alpha, k1, kp, kq, rho, learning_law"),
    ("dt_s: 1.0e-4\nrefrence: {trip_um: 90}\n", 2, "refrence", "did you mean reference?",
     "dt_s, model, gains, reference, stage, calibration"),
    ("gains:\n  emk: {lambda: 90, alpha: 4130}\n  observr: {lambda: 90}\n", 3,
     "gains.observr", "did you mean observer?", "emk, observer, proposed"),
    ("stage:\n  drift: {offset: 1, amplitude: 2, omega: 3}\n", 2, "stage.drift.omega",
     "did you mean omega_rad_s?", "offset, amplitude, omega_rad_s"),
])
def test_unknown_keys_are_refused_with_a_suggestion(text, line, path, suggestion, allowed):
    message = only_problem(text)
    assert message.startswith(f"{BAD}:{line}: {path}: unknown"), message
    assert suggestion in message
    assert f"allowed: {allowed}" in message


def test_unknown_controller_is_named_as_such():
    message = only_problem("gains:\n  lqr: {lambda: 1, alpha: 1}\n")
    assert message.startswith(f"{BAD}:2: gains.lqr: unknown controller")


def test_emk_refuses_observer_gain():
    message = only_problem("gains:\n  emk: {lambda: 90, alpha: 4130, k1: 530}\n")
    assert message.startswith(f"{BAD}:2: gains.emk.k1: unknown key")
    assert "allowed: lambda, alpha" in message


def test_missing_key_points_at_the_line_of_its_parent_mapping():
    message = only_problem("""\
        dt_s: 1.0e-4
        gains:
          observer:
            lambda: 90
            alpha: 4130
        """)
    assert message.startswith(f"{BAD}:3: gains.observer.k1: missing required key")
    assert "required: lambda, alpha, k1" in message


def test_model_needs_all_coefficients():
    found = problems_of("model:\n  a1: 1.65e3\n")
    assert [m.split(": ")[1] for m in found] == ["model.a2", "model.b"]
    assert all(m.startswith(f"{BAD}:1: ") and "allowed: " in m for m in found)


def test_duplicate_key_refused():
    message = only_problem("dt_s: 1.0e-4\nstage:\n  seed: 1\n  seed: 2\n")
    assert message.startswith(f"{BAD}:4: stage.seed: duplicate key, first given on line 3")


def test_empty_file_refused():
    message = only_problem("# only a comment\n")
    assert message.startswith(f"{BAD}:1: file is empty")
    assert "allowed: a mapping with keys dt_s" in message


def test_yaml_syntax_error_is_one_line_with_file_and_line():
    message = only_problem("dt_s: 1.0e-4\nstage:\n  seed: 0\n  noise_v: [1, 2\n  adc_bits: 16\n")
    assert message.startswith(f"{BAD}:")
    assert "YAML syntax error" in message and "\n" not in message
    line = int(message.split(":")[1])
    assert 4 <= line <= 6


def test_reference_outside_travel_refused():
    message = only_problem("reference:\n  shape: sine\n  trip_um: 90\n  offset_um: 30\n")
    assert message.startswith(f"{BAD}:3: reference: spans 30.0..120.0 µm")
    assert "outside stage travel 0.0..100.0 µm" in message
    assert "allowed: 0.0 <= offset_um and offset_um + trip_um <= 100.0" in message


def test_reference_outside_shrunk_travel_refused():
    message = only_problem("stage:\n  travel_um: [0, 50]\n")
    assert message.startswith(f"{BAD}:2: reference: spans 0.0..90.0 µm")
    assert load_config_text("stage: {travel_um: [0, 50]}\nreference: {trip_um: 50}\n")


def test_several_problems_are_all_reported_in_line_order():
    found = problems_of("""\
        dt_s: 0
        stage:
          hysteresis: {operators: 0}
          adc_bits: 30
          noise_v: -1
        extra: 1
        calibration: {periods: 2.5}
        """)
    assert [int(m.split(":")[1]) for m in found] == [1, 3, 4, 5, 6, 7]
    paths = [m.split(": ")[1].split(" ")[0] for m in found]
    assert paths == ["dt_s", "stage.hysteresis.operators", "stage.adc_bits", "stage.noise_v",
                     "extra", "calibration.periods"]


def test_gains_lists_only_the_given_sets():
    cfg = load_config_text("gains:\n  emk: {lambda: 1, alpha: 2}\n")
    assert cfg.gains == {"emk": GainSet("emk", lam=1.0, alpha=2.0)}


def test_config_error_is_a_value_error():
    with pytest.raises(ValueError):
        load_config_text("dt_s: -1")
    error = ConfigError(["a", "b"])
    assert isinstance(error, PiezoctlError) and error.problems == ["a", "b"]


def test_missing_config_file_refused(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.yaml")


# -- referred files ----------------------------------------------------------


def test_referred_gain_and_model_files_load(tmp_path):
    (tmp_path / "gains").mkdir()
    (tmp_path / "gains" / "emk.yaml").write_text("lambda: 80\nalpha: 4000\n")
    config = tmp_path / "run.yaml"
    config.write_text(f"model: {MODEL_FILE}\ngains:\n  emk: gains/emk.yaml\n"
                      f"  proposed: {GAIN_FILE}\nstage:\n  model: {MODEL_FILE}\n")
    cfg = load_config(config)
    paper = load_config(PAPER)
    assert cfg.gains["emk"] == GainSet("emk", lam=80.0, alpha=4000.0,
                                       source=str(tmp_path / "gains" / "emk.yaml"))
    assert cfg.gains["proposed"] == replace(paper.gains["proposed"], source=str(GAIN_FILE))
    assert cfg.model == replace(paper.stage.model, source=str(MODEL_FILE))  # eq 4 = eq 60's plant
    assert cfg.stage.model == replace(paper.stage.model, source=str(MODEL_FILE))


def test_referred_files_in_configs_are_relative_to_the_config(tmp_path):
    config = ROOT / "configs" / "paper.yaml"
    text = config.read_text(encoding="utf-8").replace(
        "  proposed: {lambda: 90, alpha: 4130, k1: 530, kp: 6000, kq: 19, rho: 1.0e5, "
        "learning_law: continuous}", "  proposed: gains/table1-proposed.yaml")
    assert "gains/table1-proposed.yaml\n" in text
    cfg = load_config_text(text, source=str(config), base_dir=config.parent)
    assert cfg.gains["proposed"].source == str(GAIN_FILE)
    assert strip(cfg) == strip(load_config(PAPER))


def test_errors_in_referred_file_name_that_file(tmp_path):
    (tmp_path / "g.yaml").write_text("controller: proposed\nlambda: 90\nalpha: 4130\n"
                                     "k1: 530\nkp: -1\nkq: 19\nrhoo: 1\n")
    (tmp_path / "m.yaml").write_text("a1: 1\na2: 0\n")
    found = problems_of("gains:\n  proposed: g.yaml\nmodel: m.yaml\n", base_dir=tmp_path)
    g, m = str(tmp_path / "g.yaml"), str(tmp_path / "m.yaml")
    in_g = [p for p in found if p.startswith(f"{g}:")]
    in_m = [p for p in found if p.startswith(f"{m}:")]
    assert len(found) == len(in_g) + len(in_m) == 4, found
    assert in_g[0].startswith(f"{g}:5: gains.proposed.kp = -1.0 must be >= 0")
    assert in_g[1].startswith(f"{g}:7: gains.proposed.rhoo: unknown key; did you mean rho?")
    assert in_m[0].startswith(f"{m}:1: model.b: missing required key")
    assert in_m[1].startswith(f"{m}:2: model.a2 = 0.0 must be >= 1; allowed: 1 <= a2")


def test_referred_file_controller_must_match(tmp_path):
    (tmp_path / "g.yaml").write_text("# emk\ncontroller: observer\nlambda: 1\nalpha: 2\n")
    message = only_problem("gains: {emk: g.yaml}", base_dir=tmp_path)
    assert message.startswith(f"{tmp_path / 'g.yaml'}:2: gains.emk.controller = 'observer'")
    assert message.endswith("allowed: emk")


def test_missing_referred_file_is_named(tmp_path):
    message = only_problem("dt_s: 1.0e-4\ngains:\n  emk: gains/none.yaml\n", base_dir=tmp_path)
    assert message.startswith(f"{BAD}:3: gains.emk = 'gains/none.yaml' refers to a missing "
                              f"file {tmp_path / 'gains' / 'none.yaml'}")
    assert "allowed: a mapping, or a path" in message


def test_syntax_error_in_referred_file_names_it(tmp_path):
    (tmp_path / "m.yaml").write_text("a1: 1\na2: [2\n")
    message = only_problem("stage:\n  model: m.yaml\n", base_dir=tmp_path)
    assert message.startswith(f"{tmp_path / 'm.yaml'}:")
    assert "YAML syntax error" in message


def test_empty_referred_file_refused(tmp_path):
    (tmp_path / "m.yaml").write_text("\n")
    message = only_problem("model: m.yaml\n", base_dir=tmp_path)
    assert message.startswith(f"{tmp_path / 'm.yaml'}:1: model: file is empty")


# -- dumping -----------------------------------------------------------------


def test_config_to_dict_uses_yaml_names():
    data = config_to_dict(load_config(PAPER))
    assert list(data) == list(loader.TOP_KEYS)
    assert data["gains"]["proposed"]["lambda"] == 90.0
    assert "lam" not in data["gains"]["proposed"] and "controller" not in data["gains"]["emk"]
    assert set(data["gains"]["emk"]) == {"lambda", "alpha"}
    assert data["reference"]["omega_rad_s"] == [10.0, 30.0, 50.0]
    assert data["stage"]["travel_um"] == [0.0, 100.0]
    assert "source" not in data and "text" not in data and "source" not in data["model"]


def test_loader_knows_every_schema_field():
    """Guards against a schema field that the loader would not read."""
    def yaml_names(cls):
        names = [f.name for f in fields(cls) if f.name not in ("source", "text", "controller")]
        return ["lambda" if name == "lam" else name for name in names]

    assert yaml_names(Config) == list(loader.TOP_KEYS)
    assert yaml_names(ModelParams) == list(loader.MODEL_KEYS)
    # Every GainSet field is some controller's key, and every controller key is a field.
    assert set(yaml_names(GainSet)) == set().union(*loader.GAIN_KEYS.values())
    assert yaml_names(ReferenceConfig) == list(loader.REFERENCE_KEYS)
    assert yaml_names(StageConfig) == list(loader.STAGE_KEYS)
    assert yaml_names(DriftConfig) == list(loader.DRIFT_KEYS)
    assert yaml_names(HysteresisConfig) == list(loader.HYSTERESIS_KEYS)
    assert yaml_names(CalibrationConfig) == list(loader.CALIBRATION_KEYS)


def test_round_trip_of_the_paper():
    cfg = load_config(PAPER)
    again = load_config_text(dump_config(cfg))
    assert strip(again) == strip(cfg)
    assert config_to_dict(again) == config_to_dict(cfg)


def test_round_trip_of_a_changed_config(tmp_path):
    (tmp_path / "g.yaml").write_text("lambda: 70\nalpha: 3000\nk1: 400\nkp: 0\nkq: 0\n"
                                     "rho: 2.5e4\nlearning_law: literal\n")
    text = """\
        dt_s: 5e-5
        model: {a1: 0, a2: 1.5e5, b: 2e5}
        gains: {proposed: g.yaml, emk: {lambda: 1.0e-3, alpha: 7}}
        reference: {trip_um: 40, offset_um: 10.5, omega_rad_s: 3.3, duration_s: 0.25}
        stage:
          model: {a1: 1e-7, a2: 9e9, b: 1}
          drift: {offset: -2.5e4, amplitude: 0, omega_rad_s: 0}
          hysteresis: {operators: 200, loop_width_frac: 0, max_threshold_frac: 0.999}
          noise_v: 0
          seed: 123456789
          adc_bits: 0
          dac_bits: 24
          adc_range_v: [-5, 5]
          amplifier_input_v: [-0.5, 1.0e1]
          travel_um: [-10, 60]
        calibration: {omega_rad_s: 0.3, periods: 5, include_drift: true, tolerance_um: 1e-3}
        """
    cfg = load_config_text(textwrap.dedent(text), base_dir=tmp_path)
    assert cfg.gains["proposed"].learning_law == "literal"
    assert cfg.reference.omega_rad_s == (3.3,)
    dumped = dump_config(cfg)
    assert "g.yaml" not in dumped  # referred files are written inline
    again = load_config_text(dumped)
    assert strip(again) == strip(cfg)
    assert list(again.gains) == ["proposed", "emk"]


# -- hostile and unbounded input (issue 15, items 11-13) -----------------------


@pytest.mark.parametrize("text, path, allowed", [
    ("dt_s: 1e-12\n", "dt_s", "1e-06 <= dt_s <= 0.01"),
    ("reference: {duration_s: 1e7}\n", "reference.duration_s", "0 < duration_s <= 3600"),
    ("calibration: {periods: 1e9}\n", "calibration.periods", "2 <= periods <= 1000"),
    ("calibration: {omega_rad_s: 1e-9}\n", "calibration.omega_rad_s", "0.01 <= omega_rad_s <= 1000"),
    ("gains: {emk: {lambda: 1e300, alpha: 1}}\n", "gains.emk.lambda", "0 < lambda <= 1e+09"),
    ("model: {a1: 1, a2: 1e-300, b: 1}\n", "model.a2", "1 <= a2 <= 1e+12"),
    ("model: {a1: 1, a2: 1, b: 1e-300}\n", "model.b", "1e-06 <= b <= 1e+15"),
    ("stage: {seed: 1e29}\n", "stage.seed", "0 <= seed <= 9223372036854775807"),
    ("device: {max_missed_fraction: 2}\n", "device.max_missed_fraction", "0 <= max_missed_fraction <= 1"),
])
def test_values_beyond_physical_bounds_are_refused(text, path, allowed):
    message = only_problem(text)
    assert message.startswith(f"{BAD}:1: {path} = "), message
    assert f"allowed: {allowed}" in message or allowed in message


def test_a_run_too_large_to_allocate_is_refused_with_its_estimate(monkeypatch):
    from piezoctl.config import check_run_size, run_bytes

    # 1e-6 s for 3000 s is 3e9 samples: 32 arrays of 8 bytes each, ~715 GiB.
    assert run_bytes(3000.0, 1e-6) == (3_000_000_000 + 1) * 32 * 8
    message = only_problem("dt_s: 1e-6\nreference: {duration_s: 3000}\n")
    assert message.startswith(f"{BAD}:2: reference.duration_s: a tracking run of 3000 s at dt_s = 1e-06 s")
    assert "about 715 GiB" in message and "allowed: at most" in message
    # The limit is the user's to raise; a duration changed after loading is checked by the caller.
    monkeypatch.setenv("PIEZOCTL_MAX_RUN_BYTES", str(100 * 2**20))
    cfg = load_config_text("dt_s: 1e-4\nreference: {duration_s: 1}\n")  # 10 001 samples, 2.4 MiB
    with pytest.raises(ConfigError, match=r"a tracking run of 100 s .* about 0.238 GiB"):
        check_run_size(cfg, duration_s=100.0)
    check_run_size(cfg, duration_s=4.0)


def test_calibration_too_long_to_allocate_is_refused(monkeypatch):
    monkeypatch.setenv("PIEZOCTL_MAX_RUN_BYTES", str(2**30))
    # 1000 periods at 0.01 rad/s: 6.3e5 s, 6.3e9 samples at 1e-4 s.
    message = only_problem("calibration:\n  omega_rad_s: 0.01\n  periods: 1000\n")
    assert message.startswith(f"{BAD}:3: calibration.periods: the calibration of 628319 s")


def test_deep_nesting_is_one_line():
    message = only_problem("a: " + "[" * 20000 + "]" * 20000 + "\n")
    assert message.startswith(f"{BAD}:1: nesting deeper than 32 levels")


def test_large_document_is_refused_unread(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_text("# padding\n" * 200_000)
    with pytest.raises(ConfigError, match=r"big.yaml: file is 2000000 bytes; allowed: a config of at most 1048576"):
        load_config(big)
    assert only_problem("x" * (2 << 20)).startswith(f"{BAD}:1: document is 2097152 characters")


def _alias_bomb(levels: int = 9) -> str:
    lines = ["a0: &a0 [1, 2, 3, 4, 5, 6, 7, 8, 9]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "\n".join(lines) + f"\ncompare:\n  sweep:\n    proposed.kp: *a{levels - 1}\n"


def test_alias_bomb_is_refused_without_expanding_it():
    from piezoctl.config.yamlio import MAX_NODES, compose, expanded_size

    text = _alias_bomb()  # 9**9 = 387 M leaves once expanded
    with pytest.raises(ConfigError) as info:
        compose(text, BAD)
    assert info.value.problems == [f"{BAD}:1: document expands to more than {MAX_NODES} nodes (aliases counted "
                                   f"at each use); allowed: a config of at most {MAX_NODES} values"]
    # Counted on the graph: the count is exact for a small bomb, and capped (never built) for a big one.
    small = yaml.compose("a: &a [1, 2]\nb: [*a, *a, *a]\n")
    assert expanded_size(small) == 1 + (1 + 3) + (1 + 1 + 3 * 3)
    assert expanded_size(yaml.compose(text)) == MAX_NODES + 1


def test_aliases_within_the_limit_still_work_and_dump_expanded():
    cfg = load_config_text("compare:\n  sweep:\n    proposed.kp: &k [3000, 6000]\n    proposed.kq: *k\n")
    assert cfg.compare.sweep == {"proposed.kp": (3000, 6000), "proposed.kq": (3000, 6000)}
    dumped = dump_config(cfg)
    assert "&" not in dumped and "*" not in dumped  # no anchors: the dump is what it says
    assert load_config_text(dumped).compare.sweep == cfg.compare.sweep


SECRET = "root:$6$s3cr3t-hash:19000:0:99999:7:::"


@pytest.mark.parametrize("contents", [
    SECRET + "\n",                                  # not YAML mapping: a plain scalar
    "root: " + SECRET + "\ndaemon: x\n",            # a mapping, but not of gain-set keys
    "lambda: [" + SECRET + "\n",                    # a syntax error
])
def test_a_file_outside_the_config_folder_is_never_echoed(tmp_path, contents):
    secret = tmp_path / "etc" / "shadow"
    secret.parent.mkdir()
    secret.write_text(contents)
    folder = tmp_path / "configs"
    folder.mkdir()
    message = only_problem("gains:\n  emk: ../etc/shadow\n", base_dir=folder)
    assert message.startswith(f"{BAD}:2: gains.emk = '../etc/shadow' refers to {folder / '../etc/shadow'}")
    assert "outside the config's folder" in message
    assert "s3cr3t" not in message and "$6$" not in message and "daemon" not in message


def test_a_non_mapping_file_inside_the_folder_is_not_echoed(tmp_path):
    (tmp_path / "notes.yaml").write_text("private words\n")
    message = only_problem("model: notes.yaml\n", base_dir=tmp_path)
    assert "which is not a YAML mapping" in message and "private" not in message


def test_a_valid_model_file_outside_the_folder_is_read(tmp_path):
    cfg = load_config_text(f"model: {MODEL_FILE}\n", base_dir=tmp_path)
    assert cfg.model.source == str(MODEL_FILE) and cfg.model.a1 == 1.65e3


def test_fields_other_commands_need_are_declared():
    cfg = load_config_text("device: {max_stall_ms: 2.5, max_consecutive_missed: 3, max_missed_fraction: null}\n"
                           "calibration: {feedforward: off}\n")
    assert (cfg.device.max_stall_ms, cfg.device.max_consecutive_missed, cfg.device.max_missed_fraction) == (
        2.5, 3, None)
    assert cfg.calibration.feedforward == "off"  # YAML 1.1 reads `off` as false; it means the choice
    assert load_config_text("dt_s: 1.0e-4").calibration.feedforward == "calibrated"
    message = only_problem("calibration: {feedforward: nope.h5}\n")
    assert "calibration.feedforward = 'nope.h5' refers to a missing file" in message


def test_an_option_is_checked_by_the_rule_its_field_declares():
    from piezoctl.config import CompareConfig
    from piezoctl.config.loader import check_value

    assert check_value(CompareConfig, "traces", "first:3", "--traces") == "first:3"
    with pytest.raises(ConfigError) as info:
        check_value(CompareConfig, "traces", "sometimes", "--traces")
    # The same words as the config file's own message for compare.traces.
    in_file = only_problem("compare: {traces: sometimes}\n")
    assert str(info.value) == "--traces = 'sometimes' " + in_file.split("= 'sometimes' ", 1)[1]
