"""Signals and kill -9 against a ``track`` subprocess on the mock device."""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from conftest import PAPER, ROOT

from piezoctl.devices.mock import MockHardware
from piezoctl.io.stream import read_status, recover

SLEW_STEP = 1.0  # default slew 1e4 V/s × ΔT 1e-4 s, V


def start(tmp_path, duration=60):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(PAPER.read_text() + f"\ndevice: {{pace: false, realtime: false, read_timeout_s: 1.0, "
                                       f"fault_latch: {tmp_path / 'latch'}}}\n")
    env = {**os.environ, "PIEZOCTL_MOCK_LOG": str(tmp_path / "ao"), "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "piezoctl", "track", str(cfg), "--device", "mock",
                          "--omega", "30", "--duration", str(duration), "--out", str(tmp_path / "run")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    line = p.stdout.readline()
    m = re.search(r"loop process pid (\d+)", line)
    assert m, line + p.stderr.read()
    return p, int(m.group(1))


def check_ramp(tmp_path, forced_last=False):
    w = MockHardware(str(tmp_path / "ao")).writes
    assert w.size > 100
    steps = np.abs(np.diff(w))
    assert steps.max() <= SLEW_STEP + 1e-3
    assert w[-1] == pytest.approx(0.0, abs=1e-3)
    return w


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_signal_ramps_safe_and_marks_interrupted(tmp_path, sig):
    p, child = start(tmp_path)
    time.sleep(random.uniform(0.3, 1.2))
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, out + err
    assert "status: interrupted" in out
    check_ramp(tmp_path)
    trace = tmp_path / "run" / "traces.h5"
    assert read_status(trace) == "interrupted"
    with h5py.File(trace) as f:
        g = f["runs/proposed_w30"]
        n = g["t"].shape[0]
        assert n == g.attrs["samples_flushed"] > 0 and g.attrs["stop_signal"] == sig.name
        assert np.array_equal(g["t"][()], np.arange(n) * 1e-4)


def test_kill_9_of_the_loop_child_parent_drives_safe(tmp_path):
    p, child = start(tmp_path)
    time.sleep(random.uniform(0.3, 1.0))
    os.kill(child, signal.SIGKILL)
    out, err = p.communicate(timeout=60)
    assert p.returncode != 0
    assert "loop process died (SIGKILL)" in out and "supervisor ramped" in out
    check_ramp(tmp_path)
    assert read_status(tmp_path / "run" / "traces.h5").startswith("aborted: loop process died")


def test_kill_9_of_the_supervisor_leaves_a_recoverable_file(tmp_path):
    p, child = start(tmp_path)
    time.sleep(random.uniform(0.4, 1.0))
    p.kill()
    p.wait(timeout=10)
    for _ in range(200):  # the loop process gets SIGTERM (PDEATHSIG) and ramps safe
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    check_ramp(tmp_path)
    trace = tmp_path / "run" / "traces.h5"
    assert read_status(trace) == "running"
    kept = recover(trace)["proposed_w30"]
    with h5py.File(trace) as f:
        g = f["runs/proposed_w30"]
        assert f.attrs["status"] == "interrupted: recovered" and g["x"].shape[0] == kept
        assert np.array_equal(g["t"][()], np.arange(kept) * 1e-4)
