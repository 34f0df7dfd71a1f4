"""The command line, as a user meets it: exit codes, messages, files."""

from __future__ import annotations

import re
import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import PAPER, ROOT
from typer.testing import CliRunner

from piezoctl import __version__
from piezoctl.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_version_and_help():
    r = invoke("--version")
    assert r.exit_code == 0 and __version__ in r.output
    for cmd in ("calibrate", "simulate", "check"):
        r = invoke(cmd, "--help")
        assert r.exit_code == 0 and "Usage" in r.output


def test_python_dash_m():
    r = subprocess.run([sys.executable, "-m", "piezoctl", "--version"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and __version__ in r.stdout


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run"
    r = invoke("simulate", PAPER, "--controller", "proposed", "--omega", 30, "--duration", 2, "--out", out)
    assert r.exit_code == 0, r.output
    return out, r.output


def test_simulate_prints_mae_equal_to_traces(sim_run):
    out, text = sim_run
    mae = float(re.search(r"MAE = ([0-9.]+) µm", text).group(1))
    with h5py.File(out / "traces.h5", "r") as f:
        g = f["runs"][next(iter(f["runs"]))]
        recomputed = np.mean(np.abs(g["x"][()] - g["x_d"][()]))
        assert g.attrs["controller"] == "proposed" and g.attrs["omega_rad_s"] == 30.0
    assert mae == pytest.approx(recomputed, abs=1e-4)


def test_trace_layout(sim_run):
    out, _ = sim_run
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "figures", "hysteresis.h5", "report.html",
                                                     "traces.h5"]
    with h5py.File(out / "traces.h5", "r") as f:
        assert f.attrs["piezoctl_version"] == __version__
        assert "gains:" in f.attrs["config_yaml"] and "created_utc" in f.attrs
        g = f["runs/proposed_w30"]
        units = {k: g[k].attrs["units"] for k in g}
        assert units["t"] == "s" and units["x"] == "um" and units["x_d"] == "um" and units["e"] == "um"
        assert units["u"] == "V" and units["u1"] == "V" and units["u3"] == "V"
        assert {"d_hat", "f_hat", "u2"} <= set(g)
        assert g["t"].shape == (20000,)
        assert g["x"].dims[0][0] == g["t"]  # t attached as dimension scale
        assert g["x"].compression == "gzip" and g["x"].shuffle
        np.testing.assert_allclose(g["e"][()], g["x"][()] - g["x_d"][()], atol=1e-12)


def test_config_yaml_is_the_resolved_config_and_reloads(sim_run):
    from piezoctl.config import config_to_dict, load_config

    out, _ = sim_run
    assert config_to_dict(load_config(out / "config.yaml")) == config_to_dict(load_config(PAPER))


def test_default_config_runs_embedded_stage(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = invoke("simulate", "--controller", "emk", "--omega", 10, "--duration", 0.5, "--no-report")
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "runs").iterdir())) == 1


def test_calibrate_writes_table(tmp_path):
    r = invoke("calibrate", PAPER, "--out", tmp_path / "cal")
    assert r.exit_code == 0, r.output
    assert "model (8) vs stage loop" in r.output
    assert (tmp_path / "cal" / "hysteresis.h5").exists()
    # ... and simulate can use it.
    r = invoke("simulate", PAPER, "-c", "observer", "-w", 10, "-d", 0.5,
               "--hysteresis", tmp_path / "cal" / "hysteresis.h5", "--out", tmp_path / "sim", "--no-report")
    assert r.exit_code == 0, r.output


def test_bad_config_one_line_per_problem(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("dt_s: 1e-4\ngains:\n  proposed: {lambda: 90, alpha: 4130, k1: 530, kpp: 6000, kq: 19}\n"
                   "reference:\n  omega_rad_s: [10, .nan]\n")
    r = invoke("simulate", bad, "-c", "proposed", "-w", 10, "--out", tmp_path / "x")
    assert r.exit_code == 2
    assert "Traceback" not in r.output
    assert re.search(r"bad\.yaml:3: .*kpp.*did you mean kp", r.output)
    assert re.search(r"bad\.yaml:5: .*omega_rad_s.*finite", r.output)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("args, needle", [
    (("-c", "pi", "-w", 10), "pi"),
    (("-c", "emk", "-w", -3), "-3"),
    (("-c", "emk", "-w", 10, "-d", 0), "0"),
])
def test_bad_options_are_refused(tmp_path, args, needle):
    r = invoke("simulate", PAPER, *args, "--out", tmp_path / "x")
    assert r.exit_code == 2
    assert needle in r.output and "Traceback" not in r.output


def test_missing_config_file(tmp_path):
    r = invoke("simulate", tmp_path / "nope.yaml", "-c", "emk", "-w", 10)
    assert r.exit_code == 2 and "nope.yaml" in r.output and "not found" in r.output


def test_existing_out_folder_is_not_touched(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    r = invoke("simulate", PAPER, "-c", "emk", "-w", 10, "-d", 0.2, "--out", out)
    assert r.exit_code == 2 and "already exists" in r.output
    assert (out / "precious.txt").read_text() == "keep me" and len(list(out.iterdir())) == 1


def test_reference_outside_travel_is_one_line(tmp_path):
    cfg = tmp_path / "far.yaml"
    cfg.write_text("reference: {trip_um: 90, offset_um: 30}\n")
    r = invoke("simulate", cfg, "-c", "emk", "-w", 10, "--out", tmp_path / "x")
    assert r.exit_code == 2 and "travel" in r.output and "Traceback" not in r.output


def test_xarray_opens_traces(sim_run):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    out, _ = sim_run
    with xr.open_dataset(out / "traces.h5", group="runs/proposed_w30", engine="h5netcdf") as ds:
        assert ds["x"].dims == ("t",) and ds["x"].attrs["units"] == "um"
        assert float(ds["t"][-1]) == pytest.approx(2.0 - 1e-4)
        assert float(abs(ds.x - ds.x_d).mean()) == pytest.approx(ds.attrs["mae_um"], rel=1e-12)
