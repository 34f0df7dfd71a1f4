"""``track`` sessions on the mock device: faults, safe ramps, statuses, the data on disk."""

from __future__ import annotations

from dataclasses import replace

import h5py
import numpy as np
import pytest
from conftest import PAPER

from piezoctl.config import dump_config, load_config
from piezoctl.devices.mock import Fault, MockDevice, MockHardware
from piezoctl.errors import LimitError
from piezoctl.session.supervisor import read_latch, reset_fault, run_track

SLEW_STEP = 1e4 * 1e-4  # default slew limit × ΔT, V
RAMP_STEP = 100.0 * 1e-4


def cfg_for(tmp_path, **device):
    cfg = load_config(PAPER)
    dev = dict(pace=False, realtime=False, fault_latch=str(tmp_path / "fault.latch"))
    dev.update(device)
    return replace(cfg, device=replace(cfg.device, **dev))


def session(tmp_path, faults=(), duration=0.2, ctrl=None, name="run", **device):
    cfg = cfg_for(tmp_path, **device)
    hw = MockHardware(str(tmp_path / f"{name}.ao"))
    dev = MockDevice(cfg, faults, hw)
    res = run_track(cfg, dump_config(cfg), "proposed", 30.0, duration, tmp_path / name, device=dev,
                    ctrl=ctrl, echo=lambda *a: None)
    with h5py.File(tmp_path / name / "traces.h5", "r") as f:
        g = f["runs/proposed_w30"]
        data = {k: g[k][()] for k in g}
        attrs = dict(g.attrs)
        root_status = f.attrs["status"]
    assert root_status == attrs["status"] == res.status
    return res, data, attrs, hw.writes, cfg


def assert_safe_ramp(writes, safe=0.0, forced_last=False):
    steps = np.abs(np.diff(writes))
    body = steps[:-1] if forced_last else steps
    assert body.max() <= SLEW_STEP + 1e-3  # one AO code of rounding
    assert writes[-1] == pytest.approx(safe, abs=1e-3)


def test_completes_with_u_inside_envelope_and_slew(tmp_path):
    res, data, attrs, writes, cfg = session(tmp_path, duration=0.3)
    assert res.status == "completed" and res.exit_code == 0 and res.samples == 3000
    assert data["t"].size == 3000 and attrs["samples_flushed"] == 3000
    lo, hi = cfg.device.envelope_v
    assert lo <= data["u_out"].min() and data["u_out"].max() <= hi
    assert np.abs(np.diff(data["u_out"])).max() <= SLEW_STEP + 1e-12
    assert_safe_ramp(writes)
    assert {"lateness", "compute", "t_wall", "u1", "f_hat", "ramp_out_u"} <= set(data)


@pytest.mark.parametrize("fault, reason", [
    (Fault("read_error", 700), "sensor read failed at sample 700"),
    (Fault("timeout", 700), "timed out"),
    (Fault("rail", 700), "ADC rail"),
    (Fault("nan", 700), "NaN"),
])
def test_sensor_faults_abort_keep_samples_and_latch(tmp_path, fault, reason):
    res, data, attrs, writes, cfg = session(tmp_path, [fault])
    assert res.status.startswith("aborted:") and reason in res.status and res.exit_code == 1
    assert data["t"].size == 700 and np.array_equal(data["t"], np.arange(700) * 1e-4)
    assert attrs["status"] == res.status
    assert_safe_ramp(writes)
    assert read_latch(cfg) is not None
    with pytest.raises(LimitError, match="a fault is latched"):
        session(tmp_path, name="again")
    assert reset_fault(cfg) is not None and read_latch(cfg) is None


def test_stuck_sensor_aborts(tmp_path):
    res, data, *_ , writes, cfg = session(tmp_path, [Fault("stuck", 300)], duration=0.5, stuck_samples=50, stuck_du_v=0.05)
    assert "sensor stuck" in res.status and 300 < data["t"].size < 1000
    assert_safe_ramp(writes)


class NanAt:
    """Wraps a controller; returns NaN at step k."""

    def __init__(self, ctrl, k):
        self.c, self.k, self.i = ctrl, k, 0
        self.parts, self.part_names = ctrl.parts, ctrl.part_names

    def reset(self):
        self.c.reset()
        self.i = 0

    def step(self, *a):
        self.i += 1
        return float("nan") if self.i == self.k + 1 else self.c.step(*a)


def test_nan_from_controller_holds_and_aborts(tmp_path):
    from piezoctl.controllers.composite import make_controller

    cfg = load_config(PAPER)
    ctrl = make_controller(cfg.gains["proposed"], cfg.model, cfg.dt_s, 2 * np.pi / 30)
    res, data, attrs, writes, _ = session(tmp_path, ctrl=NanAt(ctrl, 400))
    assert "not finite" in res.status and data["t"].size == 400
    assert_safe_ramp(writes)


def test_write_error_during_ramp_writes_safe_directly(tmp_path):
    res, data, attrs, writes, _ = session(tmp_path, [Fault("write_error", 5, phase="ramp_out")])
    assert res.exit_code == 3 and "shutdown ramp failed" in " ".join(res.notes + [str(attrs)]) or res.exit_code == 3
    assert any("written directly" in n for n in res.notes)
    assert_safe_ramp(writes, forced_last=True)


def test_stall_counts_overrun_and_aborts_past_budget(tmp_path):
    stall = Fault("stall", 1000, seconds=3e-4)
    res, data, *_ = session(tmp_path, [stall], duration=0.15, pace=True, overrun_budget=0, grace_s=0.0,
                            name="tight")
    assert res.overruns >= 1
    if "overrun budget exceeded" not in res.status:  # only if the machine overran earlier
        pytest.fail(res.status)
    assert data["t"].size <= 1001


def test_mae_reproduces_simulate(tmp_path):
    """Mock without latency vs simulate: same physics, noise and quantization."""
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.sim.tracking import run_tracking

    cfg = cfg_for(tmp_path, latency_samples=0, settle_s=0.0)
    table, _ = load_or_calibrate(cfg)
    sim = run_tracking(cfg, "proposed", 30.0, table, 1.0)
    dev = MockDevice(cfg, (), MockHardware(None))
    res = run_track(cfg, dump_config(cfg), "proposed", 30.0, 1.0, tmp_path / "m", device=dev,
                    hysteresis=table, echo=lambda *a: None)
    assert res.status == "completed"
    assert res.metrics.mae_um == pytest.approx(sim.metrics.mae_um, rel=0.1, abs=0.005)
