"""``track`` sessions on the mock device, on its virtual clock: faults, late cycles, safe ramps, statuses,
the data on disk, latches."""

from __future__ import annotations

from dataclasses import replace

import h5py
import numpy as np
import pytest
from conftest import PAPER
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.config import dump_config, load_config
from piezoctl.devices.mock import Fault, MockDevice, MockHardware
from piezoctl.errors import ConfigError, LimitError
from piezoctl.session.latch import read_latch, reset_faults, write_latch
from piezoctl.session.supervisor import preflight, run_track

DT = 1e-4
SLEW_STEP = 1e4 * DT  # default slew limit × ΔT, V
RAMP_STEP = 100.0 * DT
AO_LSB = 20.0 / 65535
runner = CliRunner()


def cfg_for(tmp_path, reference=None, **device):
    cfg = load_config(PAPER)
    dev = dict(realtime=False, fault_latch=str(tmp_path / "fault.latch"))
    dev.update(device)
    cfg = replace(cfg, device=replace(cfg.device, **dev))
    return replace(cfg, reference=replace(cfg.reference, **reference)) if reference else cfg


def session(tmp_path, faults=(), duration=0.2, ctrl=None, name="run", controller="proposed", reference=None,
            **device):
    cfg = cfg_for(tmp_path, reference, **device)
    hw = MockHardware(str(tmp_path / f"{name}.ao"))
    dev = MockDevice(cfg, faults, hw)
    res = run_track(cfg, dump_config(cfg), controller, 30.0, duration, tmp_path / name, device=dev,
                    ctrl=ctrl, echo=lambda *a: None)
    with h5py.File(tmp_path / name / "traces.h5", "r") as f:
        g = f[f"runs/{controller}_w30"]
        data = {k: g[k][()] for k in g}
        attrs = dict(g.attrs)
        root_status = f.attrs["status"]
    assert root_status == attrs["status"] == res.status
    return res, data, attrs, hw.writes, cfg


def assert_safe_ramp(writes, safe=0.0, forced_last=False):
    steps = np.abs(np.diff(writes))
    body = steps[:-1] if forced_last else steps
    assert body.max() <= SLEW_STEP + AO_LSB
    assert writes[-1] == pytest.approx(safe, abs=AO_LSB)


def test_completes_with_u_inside_envelope_and_slew(tmp_path):
    res, data, attrs, writes, cfg = session(tmp_path, duration=0.3)
    assert res.status == "completed" and res.exit_code == 0 and res.samples == 3000
    assert data["t"].size == 3000 and attrs["samples_flushed"] == 3000
    lo, hi = cfg.device.envelope_v
    assert lo <= data["u_out"].min() and data["u_out"].max() <= hi
    assert np.abs(np.diff(data["u_out"])).max() <= SLEW_STEP + 1e-12
    assert_safe_ramp(writes)
    assert {"lateness", "compute", "t_wall", "written", "u1", "f_hat", "ramp_out_u"} <= set(data)
    assert data["written"].all() and not data["lateness"].any()  # the virtual clock: never late
    assert attrs["device_simulated"] and attrs["device_name"] == "mock"


def test_virtual_clock_session_is_bit_for_bit_reproducible(tmp_path):
    a = session(tmp_path, name="a")[1]
    b = session(tmp_path, name="b")[1]
    for k in ("x", "u", "u_out", "t_wall", "f_hat"):
        assert np.array_equal(a[k], b[k]), k


@pytest.mark.parametrize("fault, reason", [
    (Fault("read_error", 700), "sensor read failed at sample 700"),
    (Fault("timeout", 700), "timed out"),
    (Fault("rail", 700), "ADC rail"),
    (Fault("nan", 700), "NaN"),
])
def test_sensor_faults_abort_keep_samples_and_latch(tmp_path, fault, reason):
    res, data, attrs, writes, cfg = session(tmp_path, [fault])
    assert res.status.startswith("aborted:") and reason in res.status and res.exit_code == 1
    assert data["t"].size == 700 and np.array_equal(data["t"], np.arange(700) * DT)
    assert attrs["status"] == res.status
    assert_safe_ramp(writes)
    assert read_latch(cfg, "mock") is not None
    with pytest.raises(LimitError, match="a fault is latched for mock"):
        session(tmp_path, name="again")
    assert list(reset_faults(cfg)) == ["mock"] and read_latch(cfg, "mock") is None


def test_stuck_sensor_aborts(tmp_path):
    res, data, *_, writes, cfg = session(tmp_path, [Fault("stuck", 300)], duration=0.5, stuck_samples=50,
                                         stuck_du_v=0.05)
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


def test_failed_shutdown_ramp_is_not_recorded_completed(tmp_path):
    res, data, attrs, writes, cfg = session(tmp_path, [Fault("write_error", 5, phase="ramp_out")])
    assert res.exit_code == 3 and any("written directly" in n for n in res.notes)
    assert res.status.startswith("aborted: shutdown ramp failed") and "safe value written directly" in res.status
    assert attrs["status"] == res.status and data["t"].size == 2000
    assert_safe_ramp(writes, forced_last=True)
    assert read_latch(cfg, "mock") is not None


def test_output_left_unsafe_is_exit_4_and_says_so(tmp_path):
    res, data, attrs, writes, _ = session(tmp_path, [Fault("write_error", 5, phase="ramp_out", count=10)])
    assert res.exit_code == 4 and "OUTPUT NOT SAFE" in res.status and attrs["status"] == res.status
    assert abs(writes[-1]) > 0.01  # honestly: it was not driven safe
    assert data["t"].size == 2000


def test_dead_trace_writer_stops_the_session_safely(tmp_path, monkeypatch):
    from piezoctl.io import stream

    calls = {"n": 0}
    append = stream.TraceStream.append

    def failing(self, block):
        calls["n"] += 1
        if calls["n"] > 1:
            raise OSError(28, "No space left on device")
        append(self, block)

    monkeypatch.setattr(stream.TraceStream, "append", failing)
    res, data, attrs, writes, _ = session(tmp_path, duration=30.0)
    assert res.exit_code == 1 and res.status.startswith("aborted: trace writer failed")
    assert "No space left" in res.status and attrs["status"] == res.status
    assert 0 < data["t"].size < 300_000 and np.array_equal(data["t"], np.arange(data["t"].size) * DT)
    assert_safe_ramp(writes)


@pytest.mark.parametrize("device", [{"safe_v": 5.0}, {}])
def test_start_up_ramp_keeps_the_slew_limit_and_the_ramp_rate(tmp_path, device):
    """Issue 15.1: the guard follows what was written; the ramp moves at ramp_v_per_s from safe_v."""
    res, data, attrs, writes, cfg = session(tmp_path, duration=0.05, reference={"offset_um": 30.0, "trip_um": 60.0},
                                            **device)
    safe = cfg.device.safe_v
    assert res.status == "completed"
    assert writes[0] == pytest.approx(safe, abs=AO_LSB)
    ramp = data["ramp_in_u"]
    u_start = 30.0 / 10.0 / cfg.model.static_gain
    step = np.floor(RAMP_STEP / AO_LSB) * AO_LSB  # the guard ramps in whole DAC codes (issue 15.3)
    n_ramp = int(np.ceil(abs(u_start - safe) / step))
    assert np.abs(np.diff(ramp)).max() <= RAMP_STEP + 1e-12  # the ramp rate, not the slew limit
    assert ramp[n_ramp] == pytest.approx(u_start, abs=AO_LSB) and np.all(ramp[n_ramp:] == ramp[n_ramp])
    assert np.abs(np.diff(writes)).max() <= SLEW_STEP + AO_LSB
    assert_safe_ramp(writes, safe)


def test_3ms_stall_misses_exactly_its_outputs_keeps_timestamps_and_no_dx_spike(tmp_path):
    k, stall = 1000, 3e-3
    base = session(tmp_path, name="base", duration=0.2)[1]
    res, data, attrs, writes, _ = session(tmp_path, [Fault("stall", k, seconds=stall)], duration=0.2)
    m = int(round(stall / DT))  # samples taken during the stall, each waiting for the loop
    assert res.status == "completed" and res.samples == 2000 and res.missed == m
    assert np.array_equal(data["t"], np.arange(2000) * DT)  # every sample, at its true time
    missed = np.flatnonzero(data["written"] == 0)
    assert np.array_equal(missed, np.arange(k, k + m))  # only the newest output of the backlog is written
    assert data["lateness"][k:k + m + 1] == pytest.approx(stall - np.arange(m + 1) * DT, abs=1e-9)
    assert not np.delete(data["lateness"], np.arange(k, k + m + 1)).any()
    assert np.all(data["u_out"][k:k + m] == data["u_out"][k - 1])  # the DAC held its value
    assert np.array_equal(data["x"][:k], base["x"][:k])
    dx = np.abs(np.diff(data["x"]))  # µm per sample: the stage moved while held, no jump between samples
    assert dx[k - 1:k + m + 5].max() <= 1.5 * np.abs(np.diff(base["x"]))[k - 50:k + 50].max() + 0.02
    assert np.abs(np.diff(data["u_out"])).max() <= SLEW_STEP + 1e-12


@pytest.mark.parametrize("device, reason", [
    ({"max_consecutive_missed": 10}, "11 consecutive outputs missed at sample 1010, limit 10"),
    ({"max_stall_ms": 1.0}, "stall: sample 1000 was picked up 3.000 ms after it was taken, limit 1 ms"),
    ({"max_missed_fraction": 0.01}, "21 outputs missed by sample 1020, more than 20"),
])
def test_late_cycle_policy_aborts_safely(tmp_path, device, reason):
    res, data, attrs, writes, _ = session(tmp_path, [Fault("stall", 1000, seconds=3e-3)], **device)
    assert res.exit_code == 1 and reason in res.status, res.status
    assert_safe_ramp(writes)


def test_hardware_default_policy_is_strict_and_mock_tolerant(paper_cfg):
    from piezoctl.session.policy import LatePolicy

    hw = LatePolicy.resolve(paper_cfg.device, False, DT)
    assert (hw.max_stall_ms, hw.max_consecutive_missed, hw.max_missed_fraction) == (pytest.approx(0.1), 0, 0.0)
    sim = LatePolicy.resolve(replace(paper_cfg.device, max_consecutive_missed=3), True, DT)
    assert sim.max_consecutive_missed == 3 and sim.max_stall_ms > 1.0 and "config, the rest" in sim.origin


def test_pid_tracks_on_the_mock_with_the_envelope_as_anti_windup(tmp_path):
    res, data, *_ = session(tmp_path, controller="pid", duration=0.3)
    assert res.status == "completed" and res.exit_code == 0
    assert np.mean(np.abs(data["e"][-1000:])) < 5.0


class _Named:
    name = "comedi:/dev/comedi0"
    ao_range_v = (-10.0, 10.0)


def test_a_mock_fault_never_blocks_hardware(tmp_path):
    cfg = cfg_for(tmp_path)
    write_latch(cfg, "mock", "aborted: injected", tmp_path)
    preflight(cfg, "proposed", 30.0, 0.1, _Named())  # no latch for the card
    with pytest.raises(LimitError, match="latched for mock: aborted: injected"):
        preflight(cfg, "proposed", 30.0, 0.1, MockDevice(cfg))
    r = runner.invoke(app, ["reset", str(_cfg_file(tmp_path, cfg)), "--device", "comedi:/dev/comedi0"])
    assert r.exit_code == 0 and "no fault latched for comedi:/dev/comedi0" in r.output
    r = runner.invoke(app, ["reset", str(_cfg_file(tmp_path, cfg))])
    assert r.exit_code == 0 and "cleared latched fault of mock: aborted: injected" in r.output
    assert read_latch(cfg, "mock") is None


def _cfg_file(tmp_path, cfg):
    p = tmp_path / "cfg.yaml"
    p.write_text(dump_config(cfg))
    return p


def test_a_foreign_latch_file_is_never_read_or_removed(tmp_path):
    important = tmp_path / "important.txt"
    important.write_text("do not delete\n")
    cfg = cfg_for(tmp_path, fault_latch=str(important))
    with pytest.raises(ConfigError, match="is not a piezoctl fault latch"):
        preflight(cfg, "proposed", 30.0, 0.1, MockDevice(cfg))
    r = runner.invoke(app, ["reset", str(_cfg_file(tmp_path, cfg))])
    assert r.exit_code == 2 and "not a piezoctl fault latch" in r.output and "do not delete" not in r.output
    assert important.read_text() == "do not delete\n"


def test_track_cli_on_the_mock_completes_with_plain_live_lines(tmp_path):
    cfg = cfg_for(tmp_path)
    r = runner.invoke(app, ["track", str(_cfg_file(tmp_path, cfg)), "--device", "mock", "--controller", "pid",
                            "--duration", "0.2", "--out", str(tmp_path / "cli")])
    assert r.exit_code == 0, r.output
    assert "status: completed" in r.output and "missed outputs 0" in r.output
    q = runner.invoke(app, ["track", str(_cfg_file(tmp_path, cfg)), "--device", "mock", "-q", "--duration", "0.2",
                            "--out", str(tmp_path / "quiet")])
    assert q.exit_code == 0 and "live:" not in q.output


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


def test_live_view_snapshot_is_computed_from_the_last_period(paper_cfg):
    from types import SimpleNamespace

    from piezoctl.io.stream import H_N, SharedRing
    from piezoctl.session.control import C_MISSED, C_PHASE, PHASE_LOOP, ControlBlock
    from piezoctl.session.live import LiveView, snapshot
    from piezoctl.session.loop import COLUMNS
    from piezoctl.session.policy import LatePolicy

    ring, ctl = SharedRing(len(COLUMNS), capacity=4096), ControlBlock(None)
    ctl.reset()
    col = {k: i for i, k in enumerate(COLUMNS)}
    rng = np.random.default_rng(3)
    n, period = 3000, 1000
    rows = rng.normal(size=(n, len(COLUMNS)))
    rows[:, col["lateness"]] = rng.uniform(0, 1e-3, n)
    for k in range(n):
        ring.data[k % ring.capacity] = rows[k]
    ring.header[H_N] = n
    ctl.slots[C_MISSED], ctl.slots[C_PHASE] = 7, PHASE_LOOP
    policy = LatePolicy.resolve(paper_cfg.device, True, DT)
    s = SimpleNamespace(cfg=paper_cfg, plan=SimpleNamespace(x_d=np.zeros(10_000), policy=policy),
                        ref=SimpleNamespace(period_s=period * DT), limits=SimpleNamespace(lo_v=-2.0, hi_v=10.0))
    rec = SimpleNamespace(ring=ring, ctl=ctl, col=col)
    sn = snapshot(rec, s)
    last = rows[-period:]
    e = np.abs(last[:, col["x"]] - last[:, col["x_d"]]) * 10.0
    assert sn.mae_um == pytest.approx(e.mean()) and sn.max_abs_e_um == pytest.approx(e.max())
    assert sn.u_lo_v == pytest.approx(last[:, col["u_out"]].min())
    assert sn.lateness_p99_ms == pytest.approx(np.percentile(last[:, col["lateness"]], 99) * 1e3)
    assert (sn.phase, sn.missed, sn.missed_budget) == ("tracking", 7, int(policy.max_missed_fraction * 10_000))
    assert sn.elapsed_s == pytest.approx(0.3) and sn.remaining_s == pytest.approx(0.7)
    lines = []
    LiveView(tty=False, echo=lines.append).update(rec, s)
    assert len(lines) == 1 and lines[0].startswith("live: tracking")
    assert f"missed outputs 7 of {sn.missed_budget}" in lines[0]


def test_unpaced_hardware_is_refused_before_the_device(tmp_path):
    from piezoctl.devices.base import Capabilities

    class Card(_Named):
        capabilities = Capabilities(paced=False, simulated=False)

        def open(self):
            raise AssertionError("opened")

    cfg = cfg_for(tmp_path, pace=False)
    with pytest.raises(LimitError, match="device.pace = false on comedi:/dev/comedi0"):
        run_track(cfg, dump_config(cfg), "proposed", 30.0, 0.1, tmp_path / "x", device=Card(), echo=lambda *a: None)
    assert not (tmp_path / "x").exists()


def test_rtcheck_verdict_by_the_hardware_policy(paper_cfg):
    from piezoctl.session.rtcheck import summarize

    n = 2000
    lat = np.full(n, 2_000)
    cyc = np.full(n, 20_000)
    ok = summarize(paper_cfg, {"latency_ns": lat, "cycle_ns": cyc, "late_ns": lat + cyc, "granted": "g"})
    assert ok.passed and ok.missed == 0 and ok.latency_us["p50"] == pytest.approx(2.0) and not ok.remedies
    lat2 = lat.copy()
    lat2[1500:1503] = 250_000  # three ticks woken 250 µs late: their work ends after the next tick
    bad = summarize(paper_cfg, {"latency_ns": lat2, "cycle_ns": cyc, "late_ns": lat2 + cyc, "granted": "g"})
    assert not bad.passed and bad.missed == 3 and bad.longest_run == 3 and "stall: sample 1500" in bad.broken
    assert bad.latency_us["max"] == pytest.approx(250.0) and bad.ok_dt_us == 300.0
    assert any("dt_s: 0.0003" in r for r in bad.remedies)
    lenient = replace(paper_cfg, device=replace(paper_cfg.device, max_stall_ms=1.0, max_consecutive_missed=5,
                                                max_missed_fraction=0.01))
    assert summarize(lenient, {"latency_ns": lat2, "cycle_ns": cyc, "late_ns": lat2 + cyc, "granted": "g"}).passed


def test_rtcheck_cli_exit_code_matches_its_verdict(tmp_path):
    r = runner.invoke(app, ["rtcheck", "--duration", "0.1"])
    assert r.exit_code in (0, 1), r.output
    assert ("verdict: PASS" in r.output) == (r.exit_code == 0)
    assert "wake-up latency over 1000 ticks: p50" in r.output and "p99.9" in r.output


def test_an_older_piezoctl_latch_holds_every_device_until_reset(tmp_path):
    import json

    from piezoctl.session.latch import LEGACY

    cfg = cfg_for(tmp_path)
    (tmp_path / "fault.latch").write_text(json.dumps({"reason": "aborted: old", "run": "r", "time_utc": "t"}))
    with pytest.raises(LimitError, match="latched for any device .*aborted: old"):
        preflight(cfg, "proposed", 30.0, 0.1, _Named())
    assert read_latch(cfg, "mock")["reason"] == "aborted: old"
    assert list(reset_faults(cfg, "comedi:/dev/comedi0")) == [LEGACY]
    assert read_latch(cfg, "mock") is None and not (tmp_path / "fault.latch").exists()
