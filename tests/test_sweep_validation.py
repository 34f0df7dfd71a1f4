"""Sweep points are validated as data: the same configs and the same refusals as their YAML text."""

from __future__ import annotations

import dataclasses
import re

import pytest
import yaml

from piezoctl.batch.sweep import validate_tree, with_overrides
from piezoctl.config import config_to_dict, load_config_text
from piezoctl.config.loader import load_config_data
from piezoctl.errors import ConfigError

POINTS = [
    (),
    ((("gains", "proposed", "kp"), 3000.0), (("gains", "proposed", "k1"), 250.0)),
    ((("stage", "noise_v"), 0.0), (("reference", "trip_um"), 80.0), (("gains", "emk", "alpha"), 4000.0)),
    ((("gains", "proposed", "q_filter_hz"), 500.0), (("stage", "adc_bits"), 12)),
]
BAD = [
    ((("gains", "proposed", "kp"), -1.0),),
    ((("stage", "adc_bits"), 40), (("reference", "trip_um"), 0.0)),
    ((("reference", "offset_um"), 50.0),),  # the reference leaves the travel: a rule across fields
]


def _as_text(tree: dict) -> str:
    return yaml.safe_dump(tree, sort_keys=False, default_flow_style=None, allow_unicode=True, width=100)


@pytest.mark.parametrize("overrides", POINTS)
def test_data_and_its_yaml_text_give_the_same_config(paper_cfg, tmp_path, overrides):
    tree = with_overrides(config_to_dict(paper_cfg), overrides)
    before = repr(tree)
    from_data = load_config_data(tree, source="<x>", base_dir=tmp_path)
    from_text = load_config_text(_as_text(tree), source="<x>", base_dir=tmp_path)
    assert dataclasses.replace(from_data, text="") == dataclasses.replace(from_text, text="")
    assert repr(tree) == before  # the data given is not modified
    for path, value in overrides:
        node = config_to_dict(from_data)
        for key in path:
            node = node[key]
        assert node == value


@pytest.mark.parametrize("overrides", BAD)
def test_data_and_its_yaml_text_are_refused_with_the_same_lines(paper_cfg, tmp_path, overrides):
    tree = with_overrides(config_to_dict(paper_cfg), overrides)
    with pytest.raises(ConfigError) as by_data:
        load_config_data(tree, source="<x>", base_dir=tmp_path)
    with pytest.raises(ConfigError) as by_text:
        load_config_text(_as_text(tree), source="<x>", base_dir=tmp_path)

    def strip(lines):
        return sorted(re.sub(r"^<x>:\d+: ", "", line) for line in lines)

    assert strip(by_data.value.problems) == strip(by_text.value.problems)
    assert len(by_data.value.problems) == len(overrides)


def test_a_refused_sweep_point_names_its_origin_and_the_field(paper_cfg, tmp_path):
    tree = with_overrides(config_to_dict(paper_cfg), BAD[0])
    with pytest.raises(ConfigError) as exc:
        validate_tree(tree, "sweep point proposed.kp=-1", tmp_path)
    (line,) = exc.value.problems
    assert line.startswith("sweep point proposed.kp=-1: gains.proposed.kp = -1.0 ") and "allowed" in line
