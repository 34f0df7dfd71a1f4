"""Devices: the mock's chain semantics, the comedi backend's contract, and --device on the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER, ROOT
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.devices import DeviceError, open_device
from piezoctl.devices.base import Device, SessionDevice
from piezoctl.devices.mock import Fault, MockDevice, MockHardware, from_phys, to_phys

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
    v = dev.write_v(1.23456)
    assert abs(v - 1.23456) <= lsb / 2 and dev.hw.output_v == v
    assert dev.write_v(50.0) == 10.0  # AO range clips at the top code
    assert dev.pipe == [10.0]  # one sample of latency: the amplifier still sees 1.23 V
    x = dev.read_v()
    assert np.isclose((x + 10.0) / lsb, round((x + 10.0) / lsb))  # a 16-bit code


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
