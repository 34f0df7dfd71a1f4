"""piezoctl tune: a tuned set beats the config's, passes check, and configs can refer to it."""

from __future__ import annotations

import dataclasses
import json

import pytest
from conftest import PAPER
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.config import load_config, load_config_text
from piezoctl.experiment.check import check_gain_set
from piezoctl.sim.tracking import run_tracking

runner = CliRunner()


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "run"
    r = runner.invoke(app, ["tune", str(PAPER), "-c", "proposed", "--budget", "40", "--omega", "50",
                            "--duration", "1", "--scheduler", "serial", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out, r.output


def test_tuned_set_improves_and_is_stable(tuned):
    out, text = tuned
    info = json.loads((out / "tune.json").read_text())
    assert info["mae_after_um"][0] < info["mae_before_um"][0]
    assert info["stable"] and info["spectral_radius"] < 1.0
    assert "STABLE" in text


def test_configs_can_refer_to_the_tuned_file(tuned, paper_cal):
    out, _ = tuned
    cfg = load_config_text("gains:\n  proposed: gains-proposed.yaml\n", base_dir=out)
    assert check_gain_set(cfg, "proposed").ok
    info = json.loads((out / "tune.json").read_text())
    paper = load_config(PAPER)
    cfg = dataclasses.replace(paper, gains={**paper.gains, "proposed": cfg.gains["proposed"]})
    mae = run_tracking(cfg, "proposed", 50.0, paper_cal.hysteresis, duration_s=1.0).metrics.mae_um
    assert mae == pytest.approx(info["mae_after_um"][0], rel=1e-9)  # same number the search saw


def test_tune_refuses_bad_input(tmp_path):
    r = runner.invoke(app, ["tune", str(PAPER), "-c", "proposed", "--budget", "5", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "budget" in r.output
    r = runner.invoke(app, ["tune", str(PAPER), "-c", "pid", "--omega", "abc", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "abc" in r.output
