"""The shell's conventions: -h, one-line usage errors with exit 2, completion, XDG folders, provenance."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.paths import cache_dir, git_commit, state_dir

ROOT = Path(__file__).resolve().parents[1]


def run(*args, **kwargs):
    return CliRunner().invoke(app, [str(a) for a in args], prog_name="piezoctl", **kwargs)


def test_dash_h_is_help_for_the_app_and_each_command():
    for args in ([], ["simulate"], ["compare"], ["schema"]):
        short, long = run(*args, "-h"), run(*args, "--help")
        assert short.exit_code == long.exit_code == 0
        assert short.output == long.output and "Usage: piezoctl" in short.output
        assert "-h, --help" in short.output


@pytest.mark.parametrize("args, says", [
    (["simulate", "--omega", "1e9"], "Invalid value for '--omega' / '-w': omega = 1e+09 rad/s outside"),
    (["simulate", "--controller", "lqr"], "Invalid value for '--controller' / '-c'"),
    (["compare", "--workers", "many"], "Invalid value for '--workers'"),
    (["simulate", "--bogus"], "No such option: --bogus"),
    (["simulaet"], "No such command 'simulaet'."),
    (["report"], "Missing argument"),
])
def test_every_usage_error_is_one_line_on_stderr_with_exit_2(args, says):
    result = run(*args)
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], result.stderr
    assert "-h')" in lines[0]  # where to look next


def test_report_of_a_missing_folder_is_one_line_with_exit_2():
    result = run("report", "/nonexistent")
    assert result.exit_code == 2
    assert result.stderr == "error: /nonexistent: run folder not found\n"


def test_a_config_error_is_also_one_line_with_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("dt_s: 1e-12\n")
    result = run("simulate", bad)
    assert result.exit_code == 2
    assert result.stderr == f"error: {bad}:1: dt_s = 1e-12 must be >= 1e-06; allowed: 1e-06 <= dt_s <= 0.01\n"


def test_the_console_script_gives_the_same_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "piezoctl", "report", str(tmp_path / "none")],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.returncode == 2 and p.stdout == "" and len(p.stderr.splitlines()) == 1, p.stderr


def test_install_completion_writes_the_script_for_the_shell(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    result = run("--install-completion", env={"HOME": str(home), "SHELL": "/bin/bash"})
    assert result.exit_code == 0, result.output
    assert "bash completion installed" in result.output
    script = next((home / ".bash_completions").iterdir())
    assert "_PIEZOCTL_COMPLETE=complete_bash" in script.read_text()
    assert str(script) in (home / ".bashrc").read_text()


@pytest.mark.parametrize("words, cword, expected", [
    ("piezoctl sim", "1", "simulate"),
    ("piezoctl simulate --contr", "2", "--controller"),
])
def test_completion_completes_commands_and_options(words, cword, expected):
    result = run(env={"_PIEZOCTL_COMPLETE": "complete_bash", "COMP_WORDS": words, "COMP_CWORD": cword})
    assert result.exit_code == 0 and result.output.split() == [expected]


# -- per-user folders ------------------------------------------------------------------------


def test_cache_and_state_folders_honour_piezoctl_then_xdg_then_home(monkeypatch, tmp_path):
    for var in ("PIEZOCTL_CACHE_DIR", "PIEZOCTL_STATE_DIR", "XDG_CACHE_HOME", "XDG_STATE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "piezoctl"
    assert state_dir() == tmp_path / "home" / ".local" / "state" / "piezoctl"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xc"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xs"))
    assert (cache_dir(), state_dir()) == (tmp_path / "xc" / "piezoctl", tmp_path / "xs" / "piezoctl")
    monkeypatch.setenv("XDG_STATE_HOME", "relative/state")  # invalid by the XDG spec: ignored
    assert state_dir() == tmp_path / "home" / ".local" / "state" / "piezoctl"
    monkeypatch.setenv("PIEZOCTL_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.setenv("PIEZOCTL_STATE_DIR", str(tmp_path / "s"))
    assert (cache_dir(), state_dir()) == (tmp_path / "c", tmp_path / "s")


def test_the_calibration_cache_lives_in_the_cache_folder(monkeypatch, tmp_path):
    from piezoctl.experiment.calibrate import default_cache_dir

    monkeypatch.delenv("PIEZOCTL_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "piezoctl"


def test_the_calibration_key_includes_the_version(monkeypatch, paper_cfg):
    from piezoctl.experiment import calibrate

    key = calibrate.calibration_key(paper_cfg)
    assert calibrate.calibration_key(paper_cfg) == key
    monkeypatch.setattr(calibrate, "__version__", "99.0.0")
    assert calibrate.calibration_key(paper_cfg) != key


# -- the commit in provenance ---------------------------------------------------------------


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture
def repo(tmp_path):
    if subprocess.run(["git", "--version"], capture_output=True).returncode != 0:
        pytest.skip("git not installed")
    path = tmp_path / "repo"
    path.mkdir()
    _git(path, "init", "-q", "-b", "main")
    (path / "f").write_text("x")
    _git(path, "add", "f")
    _git(path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    return path


def test_git_commit_reads_head_without_running_git(repo, tmp_path):
    git_commit.cache_clear()
    assert git_commit(str(repo)) == _git(repo, "rev-parse", "HEAD")
    _git(repo, "pack-refs", "--all")  # the branch now lives only in packed-refs
    git_commit.cache_clear()
    assert git_commit(str(repo)) == _git(repo, "rev-parse", "HEAD")
    _git(repo, "worktree", "add", "-q", "-b", "side", str(tmp_path / "wt"))
    assert git_commit(str(tmp_path / "wt")) == _git(tmp_path / "wt", "rev-parse", "HEAD")
    _git(repo, "checkout", "-q", "--detach")
    git_commit.cache_clear()
    assert git_commit(str(repo)) == _git(repo, "rev-parse", "HEAD")
    assert git_commit(str(tmp_path)) is None  # not a checkout


def test_provenance_records_the_commit(tmp_path):
    from piezoctl.io.traces import stamp_provenance

    git_commit.cache_clear()
    with h5py.File(tmp_path / "x.h5", "w") as f:
        stamp_provenance(f)
    with h5py.File(tmp_path / "x.h5") as f:
        assert f.attrs["piezoctl_commit"] == (git_commit() or "")
    if (ROOT / ".git").exists():
        assert len(git_commit()) == 40
