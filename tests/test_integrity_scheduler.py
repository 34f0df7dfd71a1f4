"""A config alone never points compare at a remote Dask scheduler (issue 15, 15).

Dask exchanges pickles: a config from someone else naming ``tcp://their-host``
would make piezoctl unpickle what that host sends.  A remote scheduler is
taken from ``--scheduler`` only.
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.errors import ConfigError

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


class Contacted(Exception):
    pass


@pytest.fixture
def scheduler_calls(monkeypatch):
    """Replace the Dask executor: record every address piezoctl would contact, contact none."""
    import piezoctl.batch.executors as executors

    calls = []

    class Recorder:
        def __init__(self, address=None, workers=0, timeout_s=None):
            calls.append(address)
            raise executors.ExecutorError(f"--scheduler = {address}: not contacted in this test")

    monkeypatch.setattr(executors, "DaskExecutor", Recorder)
    return calls


@pytest.mark.parametrize("address", ["tcp://198.51.100.7:8786", "tls://scheduler.example:8786"])
def test_config_naming_a_remote_scheduler_is_refused(tmp_path, scheduler_calls, address):
    cfg = tmp_path / "hostile.yaml"
    cfg.write_text(f"compare: {{executor: '{address}'}}\n")
    r = invoke("compare", cfg, "-c", "emk", "-w", 10, "-d", 0.05, "--no-report", "--out", tmp_path / "out")
    assert r.exit_code == 2, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output
    assert f"compare.executor = '{address}'" in errors[0] and str(cfg) in errors[0]
    assert "allowed in a config: processes, serial, local" in errors[0] and "--scheduler" in errors[0]
    assert scheduler_calls == []  # never contacted
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_remote_scheduler_from_the_command_line_is_used(tmp_path, scheduler_calls):
    cfg = tmp_path / "hostile.yaml"
    cfg.write_text("compare: {executor: 'tcp://198.51.100.7:8786'}\n")
    r = invoke("compare", cfg, "-c", "emk", "-w", 10, "-d", 0.05, "--no-report", "--out", tmp_path / "out",
               "--scheduler", "tcp://127.0.0.1:8786")
    assert scheduler_calls == ["tcp://127.0.0.1:8786"]  # the command line's, not the config's
    assert r.exit_code == 2 and "not contacted in this test" in r.output


def test_command_line_can_override_a_hostile_config_with_a_local_executor(tmp_path, scheduler_calls):
    cfg = tmp_path / "hostile.yaml"
    cfg.write_text("compare: {executor: 'tcp://198.51.100.7:8786'}\n")
    r = invoke("compare", cfg, "-c", "emk", "-w", 10, "-d", 0.05, "--no-report", "--out", tmp_path / "out",
               "--scheduler", "serial")
    assert r.exit_code == 0, r.output
    assert scheduler_calls == []


def test_library_refuses_remote_unless_told_it_came_from_the_command_line(scheduler_calls):
    from piezoctl.batch.executors import make_executor

    with pytest.raises(ConfigError, match="never taken from a config"):
        make_executor("tcp://198.51.100.7:8786")
    assert scheduler_calls == []
    with pytest.raises(Exception, match="not contacted"):
        make_executor("tcp://198.51.100.7:8786", remote_ok=True)
    assert scheduler_calls == ["tcp://198.51.100.7:8786"]
