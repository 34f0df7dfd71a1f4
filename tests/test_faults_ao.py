"""The AO-log battery: what left the mock card, for every command that drives it (issue 15, items 2 and 3).

The mock's AO log (:class:`MockHardware`) holds every value written to the
card, in order.  For each command and config below it must stay inside the
envelope and the slew limit at every step and end at the safe voltage; the
configs put the reference and the safe voltage away from 0 and narrow the
envelope.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import yaml
from conftest import PAPER
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.config import load_config
from piezoctl.devices.base import DeviceError
from piezoctl.devices.drive import drive_open_loop, guard_limits
from piezoctl.devices.guard import DacCodes
from piezoctl.devices.mock import Fault, MockDevice, MockHardware, from_phys, to_phys
from piezoctl.devices.sim import make_sim
from piezoctl.experiment.calibrate import calibrate

pytestmark = pytest.mark.faults
runner = CliRunner()

#: Fast variants: a 10 rad/s calibration loop, a 3-s sweep.
FAST = "calibration: {omega_rad_s: 10.0}\nidentification: {duration_s: 3.0, band_hz: [5, 2000]}\n"
CASES = {
    "offset-ref": "reference: {offset_um: 30, trip_um: 60}\n",
    "safe-5V": "device: {safe_v: 5.0}\n",
    "safe-5V-offset-ref-slow-slew": "reference: {offset_um: 30, trip_um: 60}\n"
                                    "device: {safe_v: 5.0, slew_v_per_s: 2000.0, ramp_v_per_s: 500.0}\n",
    "envelope-1-6": "reference: {offset_um: 10, trip_um: 40}\ndevice: {envelope_v: [-1, 6], safe_v: 2.0}\n",
}


def nearest_code(v: float, lo: float = -10.0, hi: float = 10.0, bits: int = 16) -> float:
    m = (1 << bits) - 1
    return to_phys(from_phys(v, lo, hi, m), lo, hi, m)


def assert_ao_log_safe(writes: np.ndarray, cfg) -> None:
    """Every step inside the envelope and the slew limit; the last value the safe voltage's code."""
    d = cfg.device
    assert writes.size > 10
    assert d.envelope_v[0] <= writes.min() and writes.max() <= d.envelope_v[1], (writes.min(), writes.max())
    steps = np.abs(np.diff(writes))
    assert steps.max() <= d.slew_v_per_s * cfg.dt_s, steps.max()
    lsb = 20.0 / 65535
    assert abs(writes[-1] - d.safe_v) <= lsb and writes[-1] == nearest_code(writes[-1])
    assert abs(writes[0] - d.safe_v) <= lsb  # it started there too


def config_file(tmp_path, *overrides: str):
    """The paper's config with ``overrides`` (YAML mappings) merged into its sections."""
    doc = yaml.safe_load(PAPER.read_text())
    for text in overrides:
        for section, values in yaml.safe_load(text).items():
            doc[section] = {**(doc.get(section) or {}), **values}
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("command", ["calibrate", "identify"])
def test_open_loop_commands_stay_in_limits_and_end_safe(tmp_path, monkeypatch, command, case):
    cfg_path = config_file(tmp_path, FAST, CASES[case])
    monkeypatch.setenv("PIEZOCTL_MOCK_LOG", str(tmp_path / "ao"))
    r = runner.invoke(app, [command, str(cfg_path), "--device", "mock", "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert_ao_log_safe(MockHardware(str(tmp_path / "ao")).writes, load_config(cfg_path))


def test_calibrate_needing_more_than_the_envelope_is_refused_and_ends_safe(tmp_path, monkeypatch):
    # The repro: the default 90-µm trip needs up to 8.4 V; the envelope stops at 6 V.
    p = config_file(tmp_path, FAST, "device: {envelope_v: [-1, 6]}")
    monkeypatch.setenv("PIEZOCTL_MOCK_LOG", str(tmp_path / "ao"))
    r = runner.invoke(app, ["calibrate", str(p), "--device", "mock", "--out", str(tmp_path / "out")])
    assert r.exit_code == 2 and "outside device.envelope_v = [-1, 6] V" in r.output, r.output
    assert "Traceback" not in r.output and not (tmp_path / "out").exists()
    assert_ao_log_safe(MockHardware(str(tmp_path / "ao")).writes, load_config(p))


def fast_cfg(**device):
    cfg = load_config(PAPER)
    cfg = replace(cfg, calibration=replace(cfg.calibration, omega_rad_s=10.0),
                  identification=replace(cfg.identification, duration_s=1.0, band_hz=(5.0, 2000.0)))
    return replace(cfg, device=replace(cfg.device, **device))


@pytest.mark.parametrize("fault", [Fault("write_error", 3000, phase="ramp_in"),
                                   Fault("read_error", 2000, phase="ramp_in"),
                                   Fault("nan", 1500, phase="ramp_in")])
def test_a_device_fault_mid_calibration_still_ramps_to_safe(tmp_path, fault):
    cfg = fast_cfg(safe_v=3.0)
    hw = MockHardware(str(tmp_path / "ao"))
    dev = MockDevice(cfg, [fault], hw)
    if fault.kind == "nan":  # a NaN reading is data, not a write: calibration completes, through the guard
        calibrate(cfg, dev)
    else:
        with pytest.raises(DeviceError, match="injected"):
            calibrate(cfg, dev)
    assert_ao_log_safe(hw.writes, cfg)


class InterruptAt:
    """A mock whose k-th read raises KeyboardInterrupt (Ctrl-C mid-sweep)."""

    def __init__(self, dev, k):
        self.dev, self.k, self.n = dev, k, 0

    def __getattr__(self, name):
        return getattr(self.dev, name)

    def read_v(self):
        self.n += 1
        if self.n == self.k:
            raise KeyboardInterrupt
        return self.dev.read_v()


def test_ctrl_c_mid_identification_ramps_to_safe(tmp_path):
    cfg = fast_cfg(safe_v=-1.5)
    hw = MockHardware(str(tmp_path / "ao"))
    dev = InterruptAt(MockDevice(cfg, (), hw), 4000)
    with pytest.raises(KeyboardInterrupt):
        drive_open_loop(dev, np.full(10000, 4.0), guard_limits(cfg, dev))
    assert_ao_log_safe(hw.writes, cfg)
    assert hw.writes.max() > 3.9  # it got to the waveform before the interrupt


def test_every_output_of_the_drive_is_a_guarded_code(tmp_path):
    """A hostile waveform (steps of 20 V, beyond the envelope) reaches the card clamped and slew-limited."""
    cfg = fast_cfg(envelope_v=(-0.6, 6.0), safe_v=1.0, slew_v_per_s=5000.0)
    hw = MockHardware(str(tmp_path / "ao"))
    dev = MockDevice(cfg, (), hw)
    u = np.where(np.arange(4000) % 400 < 200, 15.0, -15.0)
    run = drive_open_loop(dev, u, guard_limits(cfg, dev))
    assert_ao_log_safe(hw.writes, cfg)
    assert run.clamped_n == u.size and np.array_equal(run.u_v, run.u_out_v)
    assert hw.writes.min() == nearest_code(-0.6 + 20.0 / 65535)  # the inner code, not -0.600137 V


def test_the_sim_device_input_passes_the_same_guard():
    """The sim keeps its one-call kernel; what it applies is what the (vectorised) guard let out."""
    cfg = fast_cfg(envelope_v=(-1.0, 6.0), safe_v=2.0, slew_v_per_s=5000.0)
    dev = make_sim(cfg)
    u = np.concatenate([np.full(500, 9.0), np.full(500, -3.0), np.linspace(-3, 9, 1000)])
    lim = guard_limits(cfg, dev)
    run = drive_open_loop(dev, u, lim)
    dac = DacCodes.of_bits(*cfg.stage.dac_range_v, cfg.stage.dac_bits)
    out = run.u_out_v
    assert out.min() >= -1.0 and out.max() <= 6.0 and np.abs(np.diff(out)).max() <= 0.5
    assert np.array_equal(out, dac.volts_of(dac.codes(out)))  # codes of the sim's DAC
    np.testing.assert_array_equal(run.u_v, out)  # the stage got exactly that
    per_sample = np.floor(0.01 / dac.lsb_v) * dac.lsb_v  # 100 V/s × 0.1 ms in whole codes
    assert abs(run.ramp_in_n - (6.0 - 2.0) / per_sample) <= 1 and run.ramp_out_n == run.ramp_in_n


# -- track sessions ----------------------------------------------------------------------------

class BangBang:
    """Wraps a controller; asks for ±50 V, flipping every 37 samples (the guard must cut every one)."""

    def __init__(self, ctrl):
        self.c, self.i = ctrl, 0
        self.parts, self.part_names = ctrl.parts, ctrl.part_names

    def reset(self):
        self.c.reset()
        self.i = 0

    def step(self, *a):
        self.c.step(*a)
        self.i += 1
        return 50.0 if (self.i // 37) % 2 else -50.0


def track_on_mock(tmp_path, controller=None, reference=None, **device):
    from piezoctl.config import dump_config
    from piezoctl.controllers.composite import make_controller
    from piezoctl.session.supervisor import run_track

    cfg = load_config(PAPER)
    dev = dict(pace=False, realtime=False, read_timeout_s=1.0, fault_latch=str(tmp_path / "fault.latch"))
    cfg = replace(cfg, device=replace(cfg.device, **{**dev, **device}),
                  reference=replace(cfg.reference, **(reference or {})))
    hw = MockHardware(str(tmp_path / "ao"))
    ctrl = make_controller(cfg.gains["proposed"], cfg.model, cfg.dt_s, 2 * np.pi / 30)
    res = run_track(cfg, dump_config(cfg), "proposed", 30.0, 0.2, tmp_path / "run", device=MockDevice(cfg, (), hw),
                    ctrl=controller(ctrl) if controller else ctrl, echo=lambda *a: None)
    return res, hw.writes, cfg


@pytest.mark.parametrize("envelope", [(-0.6, 6.0), (-1.0, 1.00008)])
def test_a_hostile_controller_never_gets_past_the_envelope_after_the_dac(tmp_path, envelope):
    res, writes, cfg = track_on_mock(tmp_path, BangBang, envelope_v=envelope)
    assert res.status.startswith("aborted: ")  # a watchdog (saturation, following error) ends it
    assert_ao_log_safe(writes, cfg)
    lsb = 20.0 / 65535
    assert writes.min() < envelope[0] + lsb and writes.max() > envelope[1] - lsb  # it was pushed to both limits


@pytest.mark.parametrize("reference, device", [
    pytest.param({"offset_um": 30.0, "trip_um": 60.0}, {}, id="offset-ref"),  # issue 15 item 1: the start-up ramp
    pytest.param({}, {"safe_v": 5.0}, id="safe-5V"),
    pytest.param({"offset_um": 10.0, "trip_um": 40.0}, {"envelope_v": (-1.0, 6.0), "safe_v": 2.0},
                 id="envelope-1-6"),
    pytest.param({}, {"envelope_v": (-1.0, 6.0)}, id="envelope-only"),
])
def test_track_sessions_stay_in_limits_and_end_safe(tmp_path, reference, device):
    res, writes, cfg = track_on_mock(tmp_path, reference=reference, **device)
    assert_ao_log_safe(writes, cfg)


# -- the comedi card, through a stand-in for comedilib -----------------------------------------

class FakeComedilib:
    """The few comedilib calls ComediDevice makes, on a 16-bit ±10 V AO and AI; logs every AO code."""

    COMEDI_SUBD_AI, COMEDI_SUBD_AO, COMEDI_OOR_NUMBER, AREF_GROUND, UNIT_volt = 1, 2, 0, 0, 0

    class comedi_range:  # noqa: N801 - comedilib's name
        min, max, unit = -10.0, 10.0, 0

    def __init__(self):
        self.codes: list[int] = []
        self.x = 0.0

    def comedi_open(self, path):
        return object()

    def comedi_close(self, h):
        return 0

    def comedi_get_board_name(self, h):
        return "pci-1716 (stand-in)"

    def comedi_get_subdevice_type(self, h, subd):
        return self.COMEDI_SUBD_AI if subd == 0 else self.COMEDI_SUBD_AO

    def comedi_get_n_channels(self, h, subd):
        return 16

    def comedi_get_maxdata(self, h, subd, chan):
        return 65535

    def comedi_get_range(self, h, subd, chan, rng):
        return self.comedi_range()

    def comedi_set_global_oor_behavior(self, b):
        return 0

    def comedi_to_phys(self, code, rng, maxdata):  # comedilib's own formula
        return code / maxdata * (rng.max - rng.min) + rng.min

    def comedi_from_phys(self, v, rng, maxdata):
        s = (v - rng.min) / (rng.max - rng.min) * maxdata
        return 0 if s < 0 else maxdata if s > maxdata else int(math.floor(s + 0.5))

    def comedi_get_cmd_generic_timed(self, *a):
        return -1  # no timed acquisition: the drive paces on the clock

    def comedi_data_write(self, h, subd, chan, rng, aref, code):
        self.codes.append(int(code))
        self.x = self.comedi_to_phys(code, self.comedi_range(), 65535)  # a sensor that follows u
        return 1

    def comedi_data_read(self, h, subd, chan, rng, aref):
        return 1, self.comedi_from_phys(self.x * 0.5, self.comedi_range(), 65535)

    def comedi_errno(self):
        return 0

    def comedi_strerror(self, e):
        return "stand-in error"


def test_comedi_open_loop_drive_obeys_the_limits_in_card_codes(tmp_path, monkeypatch):
    from piezoctl.devices import comedi

    fake = FakeComedilib()
    monkeypatch.setattr(comedi, "import_comedi", lambda: fake)
    card = tmp_path / "comedi0"
    card.touch()
    cfg = fast_cfg(envelope_v=(-0.6, 6.0), safe_v=2.5, slew_v_per_s=2000.0, ramp_v_per_s=1000.0)
    dev = comedi.ComediDevice(cfg, str(card))
    u = np.where(np.arange(1500) % 300 < 150, 9.0, -9.0)  # beyond both limits, steps of 18 V
    run = drive_open_loop(dev, u, guard_limits(cfg, dev))
    volts = np.array([fake.comedi_to_phys(c, fake.comedi_range(), 65535) for c in fake.codes])
    assert_ao_log_safe(volts, cfg)
    assert run.clamped_n == u.size and volts.min() < -0.6 + 20 / 65535


@pytest.mark.parametrize("at", [0, 700])
def test_a_non_finite_waveform_is_refused_before_anything_is_written(tmp_path, at):
    from piezoctl.devices.guard import OutputFault

    cfg = fast_cfg(safe_v=1.0)
    hw = MockHardware(str(tmp_path / "ao"))
    u = np.full(1000, 3.0)
    u[at] = np.nan  # a NaN first sample used to aim the ramp in at the envelope's low end
    dev = MockDevice(cfg, (), hw)
    with pytest.raises(OutputFault, match="not finite; nothing written"):
        drive_open_loop(dev, u, guard_limits(cfg, dev))
    assert hw.writes.size == 0
