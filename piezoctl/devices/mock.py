"""``mock``: the virtual stage behind the real chain's semantics, with injectable faults.

What the controller sees is what the PCI-1716 / E-505 / P-517.3CD chain would
give it:

* **AO.** ``write_v`` converts the request to a 16-bit code over the card's AO
  range exactly as ``comedi_from_phys`` does, and back with ``comedi_to_phys``;
  the E-505 clamps its input to −2..12 V and amplifies by 10 (output
  −30..130 V, clamped too); the stage sees the output / gain.
* **Latency.** The value written at sample k reaches the amplifier
  ``latency_samples`` samples later (default one sample).
* **AI.** ``read_v`` adds the sensor noise, scales the position to the
  sensor's volts (``sensor_um_per_v``, ``sensor_offset_v``), converts it to a
  code over the AI range and back (clipped at codes 0 and maxdata, the
  rails), and undoes the sensor calibration.
* **Faults.** :class:`Fault` entries fire at a sample index counted from
  the start of a session phase (``ramp_in``, ``loop``, ``ramp_out``).

The output register and a ring log of every AO write live in shared memory
(:class:`MockHardware`), so another process can drive the output safe after
the loop's process died, and tests can read what left the card.
"""

from __future__ import annotations

import math
import mmap
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from piezoctl.devices.base import DeviceError, DeviceLimits, register
from piezoctl.devices.guard import DacCodes
from piezoctl.models.stage import Converter, VirtualStage, build_stage_physics
from piezoctl.units import UM_PER_V

#: Environment variable naming a file for the mock's shared output register and log.
LOG_ENV = "PIEZOCTL_MOCK_LOG"
LOG_CAPACITY = 1 << 20
_HEADER = 4  # float64: writes so far, last AO volts, last AO code, reserved
_FAULT_KINDS = ("read_error", "write_error", "nan", "rail", "stuck", "stall", "timeout")


def to_phys(code: int, lo: float, hi: float, maxdata: int) -> float:
    """``comedi_to_phys`` with ``COMEDI_OOR_NUMBER``: code → V."""
    return lo + (hi - lo) * code / maxdata


def from_phys(v: float, lo: float, hi: float, maxdata: int) -> int:
    """``comedi_from_phys``: V → nearest code, clipped to 0..maxdata."""
    s = (v - lo) / (hi - lo) * maxdata
    if not s > 0.0:  # also NaN
        return 0
    if s > maxdata:
        return maxdata
    return int(math.floor(s + 0.5))


@dataclass(frozen=True)
class Fault:
    """A fault the mock injects.

    Attributes
    ----------
    kind : str
        ``read_error`` (the read raises), ``write_error`` (``count`` writes
        raise), ``nan`` (the read returns NaN), ``rail`` (the sensor sits at
        the top code from then on), ``stuck`` (the sensor repeats its value
        from then on), ``stall`` (the read takes ``seconds`` longer),
        ``timeout`` (the read raises a timeout).
    at : int
        Sample index within ``phase`` (reads, or writes for ``write_error``).
    phase : str
        ``ramp_in``, ``loop`` or ``ramp_out``.
    count : int
        Writes that fail (``write_error``).
    seconds : float
        Stall length, s.
    """

    kind: str
    at: int
    phase: str = "loop"
    count: int = 1
    seconds: float = 0.0

    def __post_init__(self):
        if self.kind not in _FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r} unknown; allowed: {', '.join(_FAULT_KINDS)}")


class MockHardware:
    """The mock card's output register and AO log, in memory shared across processes.

    Parameters
    ----------
    path : str, optional
        File to map (created at the right size); default anonymous shared memory.
    """

    def __init__(self, path: str | None = None):
        size = (_HEADER + LOG_CAPACITY) * 8
        if path:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                if os.fstat(fd).st_size < size:
                    os.ftruncate(fd, size)
                self._mm = mmap.mmap(fd, size, mmap.MAP_SHARED)
            finally:
                os.close(fd)
        else:
            self._mm = mmap.mmap(-1, size, mmap.MAP_SHARED)
        buf = np.frombuffer(self._mm, dtype=np.float64)
        self.header, self.log = buf[:_HEADER], buf[_HEADER:]

    def record(self, v: float, code: int) -> None:
        """Set the register to ``v`` (V, code ``code``) and log it."""
        n = int(self.header[0])
        self.log[n % LOG_CAPACITY] = v
        self.header[1] = v
        self.header[2] = code
        self.header[0] = n + 1

    @property
    def writes(self) -> np.ndarray:
        """Every AO value written (the last ``LOG_CAPACITY`` of them), V, oldest first."""
        n = int(self.header[0])
        if n <= LOG_CAPACITY:
            return self.log[:n].copy()
        i = n % LOG_CAPACITY
        return np.concatenate([self.log[i:], self.log[:i]])

    @property
    def output_v(self) -> float:
        """The value on the AO now, V (NaN before the first write)."""
        return float(self.header[1]) if self.header[0] > 0 else float("nan")


class MockOutput:
    """An output-only handle on the mock's AO (for the supervisor after the loop died)."""

    def __init__(self, dev: MockDevice):
        self.dev = dev

    def write_v(self, u_v: float) -> float:
        """Write ``u_v`` to the AO register, V."""
        return self.dev._ao(u_v)

    def close(self) -> None:
        """Nothing to release."""


class MockDevice:
    """The virtual stage seen through 16-bit codes, the E-505 and a sample of latency.

    Parameters
    ----------
    cfg : Config
        Uses ``stage`` (physics, noise, seed), ``dt_s`` and ``device``.
    faults : sequence of Fault
        Faults to inject.
    hardware : MockHardware, optional
        Shared register/log; default from ``$PIEZOCTL_MOCK_LOG`` or anonymous.
    """

    paced = False

    def __init__(self, cfg, faults=(), hardware: MockHardware | None = None, *, drift: bool = True):
        d = cfg.device
        phys = build_stage_physics(cfg.stage, cfg.dt_s, drift=drift)
        wide = Converter(-1e9, 1e9, 0)  # the mock converts; the stage passes through
        self.stage = VirtualStage(replace(phys, adc=wide, dac=wide, amplifier_input_v=(-1e9, 1e9)),
                                  seed=cfg.stage.seed)
        self.dev_cfg = d
        self.identity = (f"mock (virtual P-517.3CD behind PCI-1716 {d.ai_bits}/{d.ao_bits}-bit codes, "
                         f"E-505 gain {d.amplifier_gain:g}, latency {d.latency_samples} sample(s))")
        self.dt_s = cfg.dt_s
        self.ai_lo, self.ai_hi = d.ai_range_v
        self.ao_lo, self.ao_hi = d.ao_range_v
        self.ai_max, self.ao_max = (1 << d.ai_bits) - 1, (1 << d.ao_bits) - 1
        self.scale = d.sensor_um_per_v / UM_PER_V  # sensor V per model V is 1/scale
        self.offset = d.sensor_offset_v
        self.gain = d.amplifier_gain
        self.amp_in, self.amp_out = d.amplifier_input_v, d.amplifier_output_v
        self.limits = DeviceLimits(max(d.envelope_v[0], self.ao_lo), min(d.envelope_v[1], self.ao_hi),
                                   self._calibrated(to_phys(0, self.ai_lo, self.ai_hi, self.ai_max)),
                                   self._calibrated(to_phys(self.ai_max, self.ai_lo, self.ai_hi, self.ai_max)))
        self.ao_range_v = (self.ao_lo, self.ao_hi)
        self.ao_codes = DacCodes(self.ao_lo, self.ao_hi, self.ao_max)  # what the guard quantises to
        self.faults = tuple(faults)
        self.hw = hardware or MockHardware(os.environ.get(LOG_ENV) or None)
        self.latency = d.latency_samples
        self.noise_v = phys.noise_v
        self.phase = "ramp_in"
        self._reset_state()

    def _reset_state(self) -> None:
        self.stage.reset()
        self.pipe = [0.0] * self.latency
        self.k_read = self.k_write = 0
        self.last_x = None
        self.noise = np.zeros(0)
        self.i_noise = 0
        self._arm()

    def _arm(self) -> None:
        """Index the faults of the current phase by sample."""
        self.read_faults = {f.at: f for f in self.faults if f.phase == self.phase and f.kind != "write_error"}
        self.write_faults = {f.at: f for f in self.faults if f.phase == self.phase and f.kind == "write_error"}
        self.rail = self.stuck = False
        self.failing_writes = 0

    def on_phase(self, phase: str) -> None:
        """The session enters ``phase``: fault indices count from here."""
        self.phase = phase
        self.k_read = self.k_write = 0
        self._arm()

    def _calibrated(self, raw_v: float) -> float:
        return (raw_v - self.offset) * self.scale

    def open(self) -> None:
        """Start from rest at t = 0; the output starts at the safe value."""
        self._reset_state()
        self.phase = "ramp_in"
        self._arm()

    def close(self) -> None:
        """Nothing to release (the session leaves the output safe)."""

    def _next_noise(self) -> float:
        if self.noise_v == 0.0:
            return 0.0
        if self.i_noise >= self.noise.size:
            self.noise, self.i_noise = self.stage.noise(4096), 0
        n = self.noise[self.i_noise]
        self.i_noise += 1
        return n

    def read_v(self) -> float:
        """The sensor reading of this sample, model V (1 V = 10 µm).

        Raises
        ------
        DeviceError
            An injected read error or timeout.
        """
        k = self.k_read
        self.k_read = k + 1
        f = self.read_faults.get(k)
        if f is not None:
            if f.kind == "read_error":
                raise DeviceError(f"mock: AI read failed at {f.phase} sample {k} (injected)")
            if f.kind == "timeout":
                raise DeviceError(f"mock: AI read timed out at {f.phase} sample {k} (injected)")
            if f.kind == "nan":
                return float("nan")
            if f.kind == "stall":
                end = time.perf_counter() + f.seconds
                while time.perf_counter() < end:
                    pass
            self.rail |= f.kind == "rail"
            self.stuck |= f.kind == "stuck"
        if self.stuck and self.last_x is not None:
            return self.last_x
        if self.rail:
            code = self.ai_max
        else:
            raw = (self.stage.xv[0] + self._next_noise()) / self.scale + self.offset
            code = from_phys(raw, self.ai_lo, self.ai_hi, self.ai_max)
        x = self._calibrated(to_phys(code, self.ai_lo, self.ai_hi, self.ai_max))
        self.last_x = x
        return x

    def _ao(self, u_v: float) -> float:
        code = from_phys(u_v, self.ao_lo, self.ao_hi, self.ao_max)
        v = to_phys(code, self.ao_lo, self.ao_hi, self.ao_max)
        self.hw.record(v, code)
        return v

    def write_v(self, u_v: float) -> float:
        """Write ``u_v`` (V) to the AO and advance the stage one sample; return the AO volts.

        Raises
        ------
        DeviceError
            An injected write error (nothing is written).
        """
        k = self.k_write
        self.k_write = k + 1
        f = self.write_faults.get(k)
        if f is not None:
            self.failing_writes = f.count
        if self.failing_writes > 0:
            self.failing_writes -= 1
            raise DeviceError(f"mock: AO write failed at {self.phase} sample {k} (injected)")
        v = self._ao(u_v)
        if self.latency:
            self.pipe.append(v)
            v_amp = self.pipe.pop(0)
        else:
            v_amp = v
        lo, hi = self.amp_in
        v_in = lo if v_amp < lo else hi if v_amp > hi else v_amp
        out = self.gain * v_in
        out = min(max(out, self.amp_out[0]), self.amp_out[1])
        self.stage.write_v(out / self.gain)
        return v

    def output_channel(self) -> MockOutput:
        """An output-only handle on the same AO, usable from another process."""
        return MockOutput(self)

    def run_open_loop(self, u_cmd_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Play a waveform sample by sample through the chain; ``(y_v, u_applied_v)``."""
        u_cmd = np.asarray(u_cmd_v, dtype=float)
        y, ua = np.empty_like(u_cmd), np.empty_like(u_cmd)
        for k, u in enumerate(u_cmd):
            y[k] = self.read_v()
            ua[k] = self.write_v(float(u))
        return y, ua


@register("mock")
def make_mock(cfg, address: str = "", faults=()) -> MockDevice:
    """The mock device of ``cfg`` (``address`` unused)."""
    if address:
        raise DeviceError(f"--device = mock:{address}: the mock takes no address; allowed: mock")
    return MockDevice(cfg, faults)
