"""``piezoctl compare``: the paper's comparison, sweeps, resuming, thresholds and executors."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest
from conftest import PAPER
from typer.testing import CliRunner

from piezoctl.cli import app

runner = CliRunner()
SWEEP = ("-d", 0.2, "-w", "10,30", "--set", "proposed.kp=3000,6000", "--set", "stage.noise_v=0,1e-3")


def invoke(*args, report=False):
    """Run the CLI; the HTML report is left out unless asked for (it is tested on the paper compare)."""
    extra = [] if report or args[0] != "compare" else ["--no-report"]
    return runner.invoke(app, [str(a) for a in args] + extra)


def rows_of(folder):
    return json.loads((folder / "mae.json").read_text())["rows"]


@pytest.fixture(scope="module")
def paper_compare(tmp_path_factory):
    """The 3 x 3 paper comparison at the config's 5 s, on the default process pool."""
    out = tmp_path_factory.mktemp("cmp") / "paper"
    r = invoke("compare", PAPER, "--out", out, report=True)
    assert r.exit_code == 0, r.output
    return out, r.output


def test_paper_compare_writes_its_report(paper_compare):
    out, text = paper_compare
    assert (out / "report.html").is_file() and f"wrote {out / 'report.html'}" in text
    figures = {p.name for p in (out / "figures").iterdir()}
    assert {"compare-w10.png", "compare-w30.png", "compare-w50.png", "mae-vs-omega.png"} <= figures


def test_paper_compare_prints_both_tables(paper_compare):
    _, text = paper_compare
    assert "MAE over 5 s, µm, on the virtual stage" in text
    assert re.search(r"controller\s+10 rad/s\s+30 rad/s\s+50 rad/s", text)
    assert "Ours (virtual stage) beside the paper" in text
    for value in ("1.8525", "0.9135", "1.5036", "0.1607", "0.5228", "1.1927", "0.1418", "0.2885", "0.4274",
                  "0.0008", "0.0022", "0.0054", "0.0174"):
        assert value in text
    assert re.search(r"observer-based / proposed\s+ours", text) and re.search(r"EMK / proposed\s+ours", text)
    # the paper's own ratios, Section 5 and 6.2
    assert re.search(r"paper sim\s+2\.75\s+3\.22\s+–", text)
    assert re.search(r"paper exp\s+1\.13\s+1\.81\s+2\.79", text)


def test_paper_compare_rows_match_traces(paper_compare):
    out, text = paper_compare
    doc = json.loads((out / "mae.json").read_text())
    rows = doc["rows"]
    assert len(rows) == 9 and doc["n_failed"] == 0
    assert {(r["controller"], r["omega_rad_s"]) for r in rows} == {
        (c, w) for c in ("emk", "observer", "proposed") for w in (10.0, 30.0, 50.0)}
    with h5py.File(out / "traces.h5", "r") as f:
        assert f.attrs["kind"] == "compare" and "gains:" in f.attrs["config_yaml"]
        assert len(f["runs"]) == 9
        for r in rows:
            g = f["runs"][r["traces_group"]]
            assert r["traces_group"] == f"{r['controller']}_w{r['omega_rad_s']:g}"  # as simulate names it
            e = g["x"][()] - g["x_d"][()]
            assert r["mae_um"] == pytest.approx(np.mean(np.abs(e)), rel=1e-12)
            assert r["rmse_um"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
            assert r["u_max_v"] == pytest.approx(g["u"][()].max(), rel=1e-12)
            assert g.attrs["mae_um"] == r["mae_um"] and g.attrs["run_key"] == r["key"]
            assert g["x"].dims[0][0] == g["t"] and g["x"].attrs["units"] == "um"
            assert g["x"].compression == "gzip" and g["t"].shape == (50000,)
        # the printed table shows the same numbers
        for r in rows:
            assert f"{r['mae_um']:.4f}" in text
    mae = {(r["controller"], r["omega_rad_s"]): r["mae_um"] for r in rows}
    for w in (10.0, 30.0, 50.0):
        assert mae["proposed", w] < mae["observer", w] < mae["emk", w]


def test_paper_compare_files(paper_compare):
    from piezoctl.config import config_to_dict, load_config

    out, _ = paper_compare
    assert {"config.yaml", "traces.h5", "mae.csv", "mae.md", "mae.json", "parts"} <= {p.name for p in out.iterdir()}
    resolved = config_to_dict(load_config(out / "config.yaml"))
    base = config_to_dict(load_config(PAPER))
    resolved.pop("compare"), base.pop("compare")
    assert resolved == base
    csv_lines = (out / "mae.csv").read_text().splitlines()
    assert len(csv_lines) == 10 and csv_lines[0].startswith("controller,omega_rad_s,mae_um")
    md = (out / "mae.md").read_text()
    assert "| controller | 10 rad/s | 30 rad/s | 50 rad/s |" in md and "| EMK |" in md


def test_rerun_reuses_every_run(paper_compare):
    out, _ = paper_compare
    before = (out / "mae.json").read_bytes()
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "parts").iterdir()}
    r = invoke("compare", PAPER, "--out", out, "--json")
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["computed"] == 0 and report["reused"] == 9 and report["ok"]
    assert (out / "mae.json").read_bytes() == before
    assert {p.name: p.stat().st_mtime_ns for p in (out / "parts").iterdir()} == mtimes


def test_rerun_with_another_config_is_refused(paper_compare):
    out, _ = paper_compare
    before = sorted(p.name for p in (out / "parts").iterdir())
    r = invoke("compare", PAPER, "--out", out, "--set", "stage.noise_v=0")
    assert r.exit_code == 2 and "different config" in r.output and "sweep" in r.output
    assert len(r.output.strip().splitlines()) == 1
    r = invoke("compare", PAPER, "--out", out, "-w", "10,30")
    assert r.exit_code == 2 and "reference.omega_rad_s" in r.output
    assert sorted(p.name for p in (out / "parts").iterdir()) == before


def test_folder_of_something_else_is_refused(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    r = invoke("compare", PAPER, "-d", 0.1, "-w", 10, "--out", tmp_path)
    assert r.exit_code == 2 and "already exists" in r.output
    assert [p.name for p in tmp_path.iterdir()] == ["precious.txt"]


@pytest.fixture(scope="module")
def sweep_serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "serial"
    r = invoke("compare", PAPER, *SWEEP, "--scheduler", "serial", "--traces", "first:3", "--out", out)
    assert r.exit_code == 0, r.output
    return out, r.output


def test_sweep_expands_per_controller(sweep_serial):
    out, text = sweep_serial
    rows = rows_of(out)
    count = {c: sum(r["controller"] == c for r in rows) for c in ("emk", "observer", "proposed")}
    assert count == {"emk": 4, "observer": 4, "proposed": 8}  # kp applies to proposed only
    assert len({r["key"] for r in rows}) == 16
    assert all(r["proposed.kp"] is None for r in rows if r["controller"] != "proposed")
    assert {(r["proposed.kp"], r["stage.noise_v"]) for r in rows if r["controller"] == "proposed"} == {
        (3000.0, 0.0), (3000.0, 0.001), (6000.0, 0.0), (6000.0, 0.001)}
    assert re.search(r"proposed\s+3000\s+0\s+\d", text)
    with h5py.File(out / "traces.h5", "r") as f:  # --traces first:3
        assert len(f["runs"]) == 3
        assert sorted(f["runs"]) == sorted(r["traces_group"] for r in rows if r["traces_group"])


def test_swept_values_reach_the_runs(sweep_serial, paper_cfg):
    """A row's MAE is what run_tracking gives on the config with that value written in."""
    from piezoctl.batch.sweep import with_overrides
    from piezoctl.config import config_to_dict, dump_config, load_config_text
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.sim.tracking import run_tracking

    out, _ = sweep_serial
    row = next(r for r in rows_of(out) if r["controller"] == "proposed" and r["proposed.kp"] == 3000.0
               and r["stage.noise_v"] == 0.0 and r["omega_rad_s"] == 30.0)
    tree = with_overrides(config_to_dict(paper_cfg), [(("gains", "proposed", "kp"), 3000.0),
                                                      (("stage", "noise_v"), 0.0)])
    tree.pop("compare")
    import yaml

    cfg = load_config_text(yaml.safe_dump(tree))
    assert cfg.gains["proposed"].kp == 3000.0 and cfg.stage.noise_v == 0.0
    table, _ = load_or_calibrate(cfg)
    result = run_tracking(cfg, "proposed", 30.0, table, 0.2)
    assert row["mae_um"] == result.metrics.mae_um  # bit for bit
    assert dump_config(cfg)  # (the config the run used is a valid config)


def test_dask_cluster_gives_identical_tables(sweep_serial, tmp_path):
    """The same sweep on a real Dask cluster (worker processes) and on the process pool: same bytes."""
    distributed = pytest.importorskip("distributed")
    out, _ = sweep_serial
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask_out = tmp_path / "dask"
        r = invoke("compare", PAPER, *SWEEP, "--scheduler", cluster.scheduler_address, "--traces", "first:3",
                   "--out", dask_out, "--json")
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["executor"] == f"dask {cluster.scheduler_address}"
    assert (dask_out / "mae.json").read_bytes() == (out / "mae.json").read_bytes()
    pool_out = tmp_path / "pool"
    r = invoke("compare", PAPER, *SWEEP, "--workers", 2, "--traces", "first:3", "--out", pool_out, "--quiet")
    assert r.exit_code == 0 and r.stdout.strip() == str(pool_out)
    assert (pool_out / "mae.json").read_bytes() == (out / "mae.json").read_bytes()
    with h5py.File(dask_out / "traces.h5", "r") as a, h5py.File(out / "traces.h5", "r") as b:
        assert sorted(a["runs"]) == sorted(b["runs"])
        for name in b["runs"]:
            for trace in ("x", "u", "e"):
                np.testing.assert_array_equal(a["runs"][name][trace][()], b["runs"][name][trace][()])


def test_scheduler_local_starts_a_cluster(tmp_path):
    pytest.importorskip("distributed")
    r = invoke("compare", PAPER, "-c", "emk", "-w", 10, "-d", 0.1, "--scheduler", "local", "--workers", 1,
               "--out", tmp_path / "o", "--json")
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["executor"] == "dask LocalCluster" and report["computed"] == 1


def test_resolved_config_reproduces_the_sweep(sweep_serial):
    out, _ = sweep_serial
    r = invoke("compare", out / "config.yaml", "--out", out, "--json")  # config.yaml holds the sweep
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["n_runs"] == 16 and report["computed"] == 0 and report["reused"] == 16


def test_fail_above(sweep_serial, tmp_path):
    out, _ = sweep_serial
    rows = [r for r in rows_of(out) if r["controller"] == "proposed"]
    maes = sorted(r["mae_um"] for r in rows)
    limit = (maes[0] + maes[-1]) / 2
    common = ("-c", "proposed", "-d", 0.2, "-w", "10,30", "--set", "proposed.kp=3000,6000",
              "--set", "stage.noise_v=0,1e-3", "--scheduler", "serial", "--out", tmp_path / "p")
    r = invoke("compare", PAPER, *common, "--fail-above", maes[-1] * 1.01)
    assert r.exit_code == 0, r.output
    r = invoke("compare", PAPER, *common, "--fail-above", limit, "--json")  # same folder: reused, re-judged
    assert r.exit_code == 1
    report = json.loads(r.stdout)
    assert report["computed"] == 0 and not report["ok"]
    above = {a["key"] for a in report["above_threshold"]}
    assert above == {r["key"] for r in rows if r["mae_um"] > limit} and 0 < len(above) < len(rows)
    doc = json.loads((tmp_path / "p" / "mae.json").read_text())
    assert doc["n_above_threshold"] == len(above)


def test_thresholds_from_config(tmp_path):
    cfg = tmp_path / "t.yaml"
    cfg.write_text("reference: {omega_rad_s: [10], duration_s: 0.2}\n"
                   "compare: {controllers: [emk, proposed], executor: serial, thresholds: {emk: 0.5}}\n")
    r = invoke("compare", cfg, "--out", tmp_path / "o")
    assert r.exit_code == 1 and "above their MAE threshold" in r.output
    assert re.search(r"emk at 10 rad/s: MAE \d+\.\d+ µm > 0\.5 µm", r.output)
    rows = rows_of(tmp_path / "o")
    assert [r["above_threshold"] for r in rows] == [True, False]


def test_saturated_runs_are_recorded_and_fail(tmp_path, paper_cfg, paper_cal):
    from piezoctl.io.hysteresis_file import save_hysteresis

    table = tmp_path / "h.h5"
    save_hysteresis(table, paper_cal.hysteresis)
    r = invoke("compare", PAPER, "-c", "emk", "-w", 30, "-d", 0.3, "--scheduler", "serial",
               "--set", "stage.amplifier_input_v=[-2, 12],[-2, 6]", "--hysteresis", table, "--out", tmp_path / "o")
    assert r.exit_code == 1
    assert "1 run(s) failed" in r.output and "saturated: u at the amplifier rail (-2 or 6 V)" in r.output
    rows = rows_of(tmp_path / "o")
    assert [r["status"] for r in rows] == ["ok", "saturated"]
    assert rows[1]["saturated_frac"] > 0.05 and rows[1]["mae_um"] > rows[0]["mae_um"]


@pytest.mark.parametrize("args, needle", [
    (("--set", "proposed.kpp=1,2"), "did you mean kp"),
    (("--set", "proposed.kp=abc"), "expected a number"),
    (("--set", "proposed.kp=-5"), "must be >= 0"),
    (("--set", "stage.noise_v=1e-3,-1"), "stage.noise_v = -1.0 must be >= 0"),
    (("--set", "stage=1"), "is a section"),
    (("--set", "reference.omega_rad_s=10"), "use --omega"),
    (("--set", "kp"), "expected PATH=VALUES"),
    (("--set", "emk.k1=1"), "allowed: lambda, alpha"),
    (("-w", "10,abc"), "'abc' is not a number"),
    (("-w", "10,-3"), "out of range"),
    (("-w", ""), "is not a number"),
    (("-c", "emk,pidd"), "did you mean pid"),
    (("-c", "observer", "--set", "proposed.kp=1"), "not compared"),
    (("--scheduler", "nowhere"), "not a known executor"),
    (("--traces", "some"), "not a traces policy"),
])
def test_bad_options_one_line_exit_2(tmp_path, args, needle):
    r = invoke("compare", PAPER, "-d", 0.1, *args, "--out", tmp_path / "x")
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_bad_sweep_in_config_names_the_config(tmp_path):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("compare: {sweep: {proposed.kp: [1, oops]}}\n")
    r = invoke("compare", cfg, "--out", tmp_path / "x")
    assert r.exit_code == 2 and "compare.sweep.proposed.kp (oops)" in r.output and "expected a number" in r.output


def test_unreachable_scheduler_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr("piezoctl.batch.executors.CONNECT_TIMEOUT_S", 1.0)
    r = invoke("compare", PAPER, "-d", 0.1, "-w", 10, "-c", "emk", "--scheduler", "tcp://127.0.0.1:9",
               "--out", tmp_path / "x")
    assert r.exit_code == 2 and "cannot start or reach the Dask cluster" in r.output
    assert "Traceback" not in r.output


def test_compare_runs_the_check_first(tmp_path):
    literal = PAPER.parent / "paper-literal-kp.yaml"
    r = invoke("compare", literal, "-c", "proposed,observer", "-w", 30, "-d", 0.2, "--scheduler", "serial",
               "--out", tmp_path / "lit")
    assert "warning: proposed is unstable" in r.output and "spectral radius 5.318" in r.output
    assert "warning: observer" not in r.output
