"""compare's report drawn by a process forked at its start (cli/report_ahead.py).

The helper imports the report's modules while the runs compute, then writes
the report from the files; what it says comes back through a pipe and is
printed by the compare's process.  These tests check that the report really
is written by another process, that its progress and outcome reach the
compare's output, that a failing or dying helper costs a warning and never
the compare's data or exit code, and that no helper outlives its compare.
"""

from __future__ import annotations

import os

import pytest
from conftest import PAPER
from test_track_signals import pid_alive
from typer.testing import CliRunner

import piezoctl.report as report_pkg
from piezoctl.cli import app
from piezoctl.cli.report_ahead import ReportAhead, _can_fork
from piezoctl.errors import DataError

pytestmark = pytest.mark.skipif(not _can_fork(), reason="the helper needs fork and two cores")
SMALL = ("compare", str(PAPER), "-c", "emk,proposed", "-w", "30", "-d", "0.2", "--scheduler", "serial")


def test_the_report_is_written_by_the_helper_with_its_progress(tmp_path, monkeypatch):
    real = report_pkg.write_report
    pid_file = tmp_path / "writer.pid"

    def recording(folder, *args, **kwargs):  # inherited by the forked helper
        pid_file.write_text(str(os.getpid()))
        return real(folder, *args, **kwargs)

    monkeypatch.setattr(report_pkg, "write_report", recording)
    out = tmp_path / "cmp"
    r = CliRunner().invoke(app, [*SMALL, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert int(pid_file.read_text()) != os.getpid()  # drawn in another process
    assert (out / "report.html").stat().st_size > 10_000 and len(list((out / "figures").glob("*.png"))) >= 4
    assert f"wrote {out / 'report.html'}" in r.stdout
    assert "figures to do" in r.stderr and "ETA 0.0 s" in r.stderr  # the helper's progress, printed here


def test_quiet_prints_only_the_folder(tmp_path):
    out = tmp_path / "cmp"
    r = CliRunner().invoke(app, [*SMALL, "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out) and r.stderr == ""
    assert (out / "report.html").exists()


def test_a_failing_report_warns_and_keeps_the_compare(tmp_path, monkeypatch):
    def failing(folder, *args, **kwargs):
        raise DataError(f"{folder}: cannot write the report (No space left on device)")

    monkeypatch.setattr(report_pkg, "write_report", failing)
    out = tmp_path / "cmp"
    r = CliRunner().invoke(app, [*SMALL, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"warning: no report for {out}: {out}: cannot write the report (No space left on device)" in r.stderr
    assert (out / "traces.h5").exists() and (out / "mae.csv").exists() and not (out / "report.html").exists()


def test_a_helper_that_dies_is_one_warning(tmp_path, monkeypatch):
    monkeypatch.setattr(report_pkg, "write_report", lambda *a, **k: os._exit(3))
    out = tmp_path / "cmp"
    r = CliRunner().invoke(app, [*SMALL, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"warning: no report for {out}: its process ended without one; `piezoctl report {out}`" in r.stderr


def test_no_helper_outlives_a_compare_that_fails(tmp_path):
    with ReportAhead(quiet=True) as ahead:
        pid = ahead.pid
        assert pid is not None and pid_alive(pid)
    assert not pid_alive(pid)  # stopped and reaped without a folder to report on
    r = CliRunner().invoke(app, [*SMALL, "--out", str(tmp_path / "cmp"), "--set", "proposed.kp=-1"])
    assert r.exit_code == 2 and "error:" in r.output
    assert not (tmp_path / "cmp" / "report.html").exists()


def test_ctrl_c_while_the_report_is_drawn_is_exit_130_and_keeps_the_data(tmp_path, monkeypatch):
    def interrupted(self, folder):
        raise KeyboardInterrupt

    monkeypatch.setattr(ReportAhead, "_write", interrupted)
    out = tmp_path / "cmp"
    r = CliRunner().invoke(app, [*SMALL, "--out", str(out)])
    assert r.exit_code == 130, r.output
    assert f"interrupted: {out} is kept; `piezoctl report {out}` writes its report" in r.stderr
    assert (out / "traces.h5").exists() and (out / "mae.csv").exists()
