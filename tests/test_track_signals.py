"""Signals and kill -9 against a ``track`` subprocess on the mock device (virtual clock).

The tests never sleep before a signal: they wait for the loop's heartbeat in
its control block (mapped from ``$PIEZOCTL_CONTROL``) to pass a sample count
drawn from a seeded generator, then signal.
"""

from __future__ import annotations

import os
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
from piezoctl.io.stream import read_status
from piezoctl.session.control import C_SAMPLES, PHASE_DONE, PHASE_LOOP, ControlBlock

SLEW_STEP = 1.0  # default slew 1e4 V/s × ΔT 1e-4 s, V
RNG = np.random.default_rng(20261215)
#: Deadlock guard of the subprocess calls only (never a timing assertion), s.
HANG_S = 300.0


def start(tmp_path, duration=60):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(PAPER.read_text() + f"\ndevice: {{realtime: false, fault_latch: {tmp_path / 'latch'}}}\n")
    env = {**os.environ, "PIEZOCTL_MOCK_LOG": str(tmp_path / "ao"), "PIEZOCTL_CONTROL": str(tmp_path / "ctl"),
           "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "piezoctl", "track", str(cfg), "--device", "mock", "-q",
                          "--omega", "30", "--duration", str(duration), "--out", str(tmp_path / "run")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    line = p.stdout.readline()
    m = re.search(r"loop process pid (\d+)", line)
    assert m, line + p.stderr.read()
    return p, int(m.group(1)), ControlBlock(str(tmp_path / "ctl"))


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (an orphan is reaped by init once it exits)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def wait_for(cond, what: str, alive) -> None:
    """Poll ``cond`` (a shared-memory read) while ``alive()`` says the process that must make it true runs.

    No clock: the wait ends when the condition holds, or fails when that process
    has ended without making it hold (a session ends by itself after its duration).
    """
    while not cond():
        if not alive():
            assert cond(), f"the process ended before {what}"
            return
        time.sleep(0.002)


def wait_loop_samples(p, ctl: ControlBlock) -> int:
    """Wait until the loop has committed a seeded-random number of samples (in the loop phase)."""
    target = int(RNG.integers(500, 20_000))
    wait_for(lambda: ctl.phase == PHASE_LOOP and ctl.slots[C_SAMPLES] >= target, f"loop sample {target}",
             alive=lambda: p.poll() is None)
    return target


def check_ramp(tmp_path):
    w = MockHardware(str(tmp_path / "ao")).writes
    assert w.size > 100
    steps = np.abs(np.diff(w))
    assert steps.max() <= SLEW_STEP + 1e-3
    assert w[-1] == pytest.approx(0.0, abs=1e-3)
    return w


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_signal_ramps_safe_and_marks_interrupted(tmp_path, sig):
    p, child, ctl = start(tmp_path)
    target = wait_loop_samples(p, ctl)
    p.send_signal(sig)
    out, err = p.communicate(timeout=HANG_S)
    assert p.returncode == 128 + sig, out + err
    assert "status: interrupted" in out
    check_ramp(tmp_path)
    trace = tmp_path / "run" / "traces.h5"
    assert read_status(trace) == "interrupted"
    with h5py.File(trace) as f:
        g = f["runs/proposed_w30"]
        n = g["t"].shape[0]
        assert n == g.attrs["samples_flushed"] >= target and g.attrs["stop_signal"] == sig.name
        assert np.array_equal(g["t"][()], np.arange(n) * 1e-4)


def test_kill_9_of_the_loop_child_parent_drives_safe(tmp_path):
    p, child, ctl = start(tmp_path)
    wait_loop_samples(p, ctl)
    os.kill(child, signal.SIGKILL)
    out, err = p.communicate(timeout=HANG_S)
    assert p.returncode == 1, out + err
    assert "loop process died (SIGKILL)" in out and "supervisor ramped" in out
    check_ramp(tmp_path)
    assert read_status(tmp_path / "run" / "traces.h5").startswith("aborted: loop process died")


def test_kill_9_of_the_supervisor_the_loop_still_ramps_safe(tmp_path):
    """The loop process gets SIGTERM (PDEATHSIG) and ramps safe; the file stays ``running``.

    That every sample flushed before the kill is recoverable bit for bit is the
    journal's property (issue 15 item 7, the kill -9 battery in tests/test_faults*).
    """
    p, child, ctl = start(tmp_path)
    wait_loop_samples(p, ctl)
    p.kill()
    p.wait(timeout=HANG_S)
    wait_for(lambda: ctl.phase == PHASE_DONE, "the loop's shutdown ramp (PDEATHSIG)", alive=lambda: pid_alive(child))
    check_ramp(tmp_path)
    assert read_status(tmp_path / "run" / "traces.h5") == "running"
