"""Devices: the mock's chain semantics, the comedi backend's contract, and --device on the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER, ROOT
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.devices import DeviceError, open_device
from piezoctl.devices.base import Device, SessionDevice
from piezoctl.devices.clock import VirtualClock
from piezoctl.devices.mock import Fault, MockDevice, MockHardware, from_phys, to_phys
from piezoctl.errors import PiezoctlError

runner = CliRunner()


def test_mock_is_a_session_device_and_sim_a_device(paper_cfg):
    assert isinstance(open_device("mock", paper_cfg), SessionDevice)
    assert isinstance(open_device("sim", paper_cfg), Device)
    with pytest.raises(Exception, match="unknown"):
        open_device("nidaq", paper_cfg)


def test_mock_codes_latency_and_amplifier(paper_cfg):
    dev = MockDevice(paper_cfg, (), MockHardware(None))
    dev.open()
    lsb = 20.0 / 65535
    dev.read_v()
    v = dev.write_v(1.23456)
    assert abs(v - 1.23456) <= lsb / 2 and dev.hw.output_v == v
    assert [u for _, u in dev.pending] == [v] and dev.stage.g == 0.0  # one ΔT of latency: not applied yet
    x = dev.read_v()  # one ΔT later: it reached the E-505
    assert not dev.pending and dev.stage.g != 0.0
    assert dev.write_v(50.0) == 10.0  # AO range clips at the top code
    assert [u for _, u in dev.pending] == [10.0]
    assert np.isclose((x + 10.0) / lsb, round((x + 10.0) / lsb))  # a 16-bit code
    assert list(dev.hw.writes) == [v, 10.0]  # the AO log: every value written, in order


def test_mock_faults(paper_cfg):
    dev = MockDevice(paper_cfg, [Fault("read_error", 2), Fault("write_error", 1, count=2)], MockHardware(None))
    dev.open()
    dev.on_phase("loop")
    dev.read_v(), dev.read_v()
    with pytest.raises(DeviceError, match="injected"):
        dev.read_v()
    dev.write_v(0.0)
    for _ in range(2):
        with pytest.raises(DeviceError):
            dev.write_v(0.0)
    dev.write_v(0.0)


def test_mock_acquisition_is_a_timed_fifo_on_its_clock(paper_cfg):
    """A late reader finds every sample, timed t_open + i ΔT; the clock moved, the reads do not block."""
    clock = VirtualClock(5_000)
    dev = MockDevice(paper_cfg, (), MockHardware(None), clock=clock)
    dev.open()
    dt = 100_000
    dev.read_v()
    assert dev.sample_time_ns() == 5_000 and dev.backlog() == 0
    clock.stall(0.00125)  # 12.5 samples late
    assert dev.backlog() == 12
    times = []
    while dev.backlog():
        dev.read_v()
        times.append(dev.sample_time_ns())
    assert times == [5_000 + i * dt for i in range(1, 13)] and clock.now_ns() == 5_000 + 1_250_000
    dev.read_v()  # empty FIFO: waits (on the virtual clock: jumps) to the next sample
    assert clock.now_ns() == dev.sample_time_ns() == 5_000 + 13 * dt


def test_stage_zero_order_hold_over_any_interval_matches_scipy(paper_cfg):
    from scipy.linalg import expm

    from piezoctl.devices.timed_stage import TimedStage
    from piezoctl.models.stage import build_stage_physics

    phys = build_stage_physics(paper_cfg.stage, paper_cfg.dt_s, drift=False, noise=False)
    st = TimedStage(phys)
    st.warm()
    st.g = 0.7
    for t in (37_000, 100_000, 3_100_000, 3_163_000):  # inside a sample, to a tick, a stall, on
        st.advance(t)
    m = np.zeros((3, 3))
    m[:2, :2] = [[0.0, 1.0], [-phys.a2, -phys.a1]]
    m[1, 2] = 1.0
    want = expm(m * 3.163e-3) @ np.array([0.0, 0.0, phys.b * 0.7])
    assert st.xv == pytest.approx(want[:2], rel=1e-9, abs=1e-12)


def test_capabilities_are_declared_not_probed(paper_cfg):
    mock, rt = open_device("mock", paper_cfg), open_device("mock:realtime", paper_cfg)
    sim = open_device("sim", paper_cfg)
    assert mock.capabilities.paced and mock.capabilities.simulated and mock.clock.virtual and mock.name == "mock"
    assert rt.name == "mock:realtime" and not rt.clock.virtual
    assert not sim.capabilities.paced and sim.capabilities.simulated
    comedi = open_device("comedi:/dev/comedi7", paper_cfg)
    assert comedi.name == "comedi:/dev/comedi7" and not comedi.capabilities.simulated
    faulty = open_device("mock:realtime,stall@50/100=0.002", paper_cfg)
    assert faulty.faults == (Fault("stall", 50, seconds=0.002, every=100),)
    assert [k for k in range(400) if faulty.faults[0].fires(k)] == [50, 150, 250, 350]
    with pytest.raises(PiezoctlError, match="KIND@SAMPLE"):
        open_device("mock:stall@x", paper_cfg)


def test_clocks():
    from piezoctl.devices.clock import MonotonicClock

    c = VirtualClock()
    assert c.sleep_until(300) == 300 and c.sleep_until(100) == 300  # never backwards
    c.stall(1e-6)
    assert c.now_ns() == 1300
    m = MonotonicClock()
    t = m.now_ns() + 200_000
    assert m.sleep_until(t) >= t and m.now_ns() >= t


def test_conversions_match_comedilib_contract():
    pytest.importorskip("numpy")
    from piezoctl.devices.comedi import Conversion

    try:
        conv = Conversion.of_range(-10.0, 10.0, 65535)
    except DeviceError:
        pytest.skip("python3-comedilib not installed (`from comedi import comedi` failed)")
    for code in (0, 1, 12345, 32767, 32768, 65534, 65535):
        assert conv.to_phys(code) == pytest.approx(to_phys(code, -10.0, 10.0, 65535), abs=1e-12)
    rng = np.random.default_rng(0)
    for v in np.concatenate([rng.uniform(-12, 12, 2000), [-10, 10, 0, -10.00001, 10.00001, 1e-9]]):
        assert conv.from_phys(v) == from_phys(v, -10.0, 10.0, 65535), v
    amp = Conversion.of_range(-2.0, 12.0, 4095)
    for v in rng.uniform(-3, 13, 500):
        assert amp.from_phys(v) == from_phys(v, -2.0, 12.0, 4095)


def test_comedi_without_card_is_one_line(tmp_path):
    r = runner.invoke(app, ["track", str(PAPER), "--device", "comedi:/dev/comedi0", "--duration", "0.1",
                            "--out", str(tmp_path / "x")])
    assert r.exit_code != 0
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: comedi:/dev/comedi0:") and "Traceback" not in r.output, r.output
    assert not (tmp_path / "x").exists()


def test_track_refuses_unstable_gain_set_before_the_device(tmp_path):
    r = runner.invoke(app, ["track", str(ROOT / "configs" / "paper-literal-kp.yaml"), "--device",
                            "comedi:/dev/comedi0", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "unstable" in r.output and "refused before touching the device" in r.output


def test_calibrate_on_the_mock(tmp_path):
    r = runner.invoke(app, ["calibrate", str(PAPER), "--device", "mock", "--out", str(tmp_path / "cal")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "cal" / "hysteresis.h5").exists()
