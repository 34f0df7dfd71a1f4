"""``mock``: the virtual stage behind the PCI-1716's semantics, on a clock, with injectable faults.

The mock behaves like the card, driven by either clock (:mod:`piezoctl.devices.clock`):

* **Timed AI.** From :meth:`MockDevice.open` the card samples the sensor at
  ``t_open + i ΔT`` into a FIFO, as the PCI-1716's timed acquisition does.
  ``read_v`` returns the oldest sample not yet read, blocking (on the clock)
  until the next one is taken when the FIFO is empty; a loop that wakes late
  finds a backlog of correctly timed samples (:meth:`MockDevice.backlog`,
  :meth:`MockDevice.sample_time_ns`).  Each sample adds the sensor noise,
  scales the position to the sensor's volts (``sensor_um_per_v``,
  ``sensor_offset_v``), converts it to a code over the AI range and back
  (clipped at codes 0 and maxdata, the rails) and undoes the calibration.
* **Stage.** Between events (a sample, an output change) the stage advances
  by the elapsed clock time with the output held: exact zero-order hold over
  any interval (:class:`~piezoctl.devices.timed_stage.TimedStage`).
* **AO.** ``write_v`` converts the request to a code over the AO range as
  ``comedi_from_phys`` does, and back with ``comedi_to_phys``; the value
  reaches the E-505 ``latency_samples`` ΔT after the write (0: at once).  The
  E-505 clamps its input to −2..12 V and amplifies by 10 (output −30..130 V,
  clamped too); the stage sees the output / gain.
* **Faults.** :class:`Fault` entries fire at a read (or write) index counted
  from the start of a session phase (``ramp_in``, ``loop``, ``ramp_out``),
  optionally every N samples; a ``stall`` makes the loop wake that much late
  (the clock moves on, and the stage with it).

Device names: ``mock`` runs on a :class:`~piezoctl.devices.clock.VirtualClock`
(deterministic, independent of the machine's load); ``mock:realtime`` on the
host's monotonic clock (a dress rehearsal of a hardware session).  Faults can
be given after the name, comma-separated: ``mock:stall@5000/5000=0.002``
(a 2 ms stall at loop sample 5000 and every 5000 samples after it),
``mock:realtime,read_error@700``.

The output register and a log of every AO write, in order, live in shared
memory (:class:`MockHardware`), so another process can drive the output safe
after the loop's process died, and tests can read what left the card.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass

import numpy as np

from piezoctl.devices.base import Capabilities, DeviceError, DeviceLimits, register
from piezoctl.devices.clock import Clock, MonotonicClock, VirtualClock
from piezoctl.devices.guard import DacCodes
from piezoctl.devices.timed_stage import TimedStage
from piezoctl.errors import ConfigError
from piezoctl.models.stage import build_stage_physics
from piezoctl.shm import shared_floats
from piezoctl.units import UM_PER_V

#: Environment variable naming a file for the mock's shared output register and log.
LOG_ENV = "PIEZOCTL_MOCK_LOG"
LOG_CAPACITY = 1 << 20
#: Samples the mock card's acquisition buffer holds before it overflows (comedi's 64 KiB of 16-bit samples).
FIFO_SAMPLES = 1 << 15
_HEADER = 4  # float64: writes so far, last AO volts, last AO code, reserved
_FAULT_KINDS = ("read_error", "write_error", "nan", "rail", "stuck", "stall", "timeout")
_PHASES = ("ramp_in", "loop", "ramp_out")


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
        from then on), ``stall`` (the loop wakes ``seconds`` late for this
        sample: the clock and the stage move on meanwhile), ``timeout`` (the
        read raises a timeout).
    at : int
        Sample index within ``phase`` (reads, or writes for ``write_error``).
    phase : str
        ``ramp_in``, ``loop`` or ``ramp_out``.
    count : int
        Writes that fail (``write_error``).
    seconds : float
        Stall length, s.
    every : int
        Repeat every this many samples after ``at`` (0: once).
    """

    kind: str
    at: int
    phase: str = "loop"
    count: int = 1
    seconds: float = 0.0
    every: int = 0

    def __post_init__(self):
        if self.kind not in _FAULT_KINDS:
            raise ConfigError(f"mock fault kind {self.kind!r} unknown; allowed: {', '.join(_FAULT_KINDS)}")
        if self.phase not in _PHASES:
            raise ConfigError(f"mock fault phase {self.phase!r} unknown; allowed: {', '.join(_PHASES)}")
        if self.at < 0 or self.every < 0 or not 0.0 <= self.seconds <= 10.0:
            raise ConfigError(f"mock fault {self.kind}@{self.at}: needs at >= 0, every >= 0 and "
                              f"0 s <= seconds <= 10 s (got every {self.every}, {self.seconds:g} s)")

    def fires(self, k: int) -> bool:
        """Whether the fault fires at sample ``k`` of its phase."""
        if k < self.at:
            return False
        return k == self.at or (self.every > 0 and (k - self.at) % self.every == 0)

    @classmethod
    def parse(cls, text: str) -> Fault:
        """``KIND@AT[/EVERY][=SECONDS]`` (phase ``loop``), e.g. ``stall@5000/5000=0.002``."""
        try:
            kind, _, rest = text.partition("@")
            rest, _, seconds = rest.partition("=")
            at, _, every = rest.partition("/")
            return cls(kind.strip(), int(at), seconds=float(seconds or 0.0), every=int(every or 0))
        except ValueError:
            raise ConfigError(f"--device mock fault {text!r} not understood; allowed: KIND@SAMPLE[/EVERY][=SECONDS] "
                              f"with KIND one of {', '.join(_FAULT_KINDS)}, e.g. stall@5000=0.002") from None


class MockHardware:
    """The mock card's output register and AO log, in memory shared across processes.

    Parameters
    ----------
    path : str, optional
        File to map (created at the right size); default anonymous shared memory.
    """

    def __init__(self, path: str | None = None):
        self._mm, buf = shared_floats(_HEADER + LOG_CAPACITY, path)
        self.header, self.log = buf[:_HEADER], buf[_HEADER:]

    def record(self, v: float, code: int) -> None:
        """Set the register to ``v`` (V, code ``code``) and log it."""
        n = int(self.header[0])
        self.log[n % LOG_CAPACITY] = v
        self.header[1] = v
        self.header[2] = code
        self.header[0] = n + 1

    @property
    def n_writes(self) -> int:
        """AO writes so far (a heartbeat another process can watch)."""
        return int(self.header[0])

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
    """The virtual stage behind 16-bit codes, the E-505 and a timed acquisition, on ``clock``.

    Parameters
    ----------
    cfg : Config
        Uses ``stage`` (physics, noise, seed), ``dt_s`` and ``device``.
    faults : sequence of Fault
        Faults to inject.
    hardware : MockHardware, optional
        Shared register/log; default from ``$PIEZOCTL_MOCK_LOG`` or anonymous.
    clock : Clock, optional
        Default a new :class:`~piezoctl.devices.clock.VirtualClock`.
    drift : bool
        Simulate the thermal drift.
    """

    def __init__(self, cfg, faults=(), hardware: MockHardware | None = None, *, clock: Clock | None = None,
                 drift: bool = True):
        d = cfg.device
        self.clock = clock if clock is not None else VirtualClock()
        self.stage = TimedStage(build_stage_physics(cfg.stage, cfg.dt_s, drift=drift), seed=cfg.stage.seed)
        self.name = "mock" if self.clock.virtual else "mock:realtime"
        self.identity = (f"{self.name} (virtual P-517.3CD behind PCI-1716 {d.ai_bits}/{d.ao_bits}-bit codes, "
                         f"E-505 gain {d.amplifier_gain:g}, latency {d.latency_samples} sample(s), {self.clock!r})")
        self.capabilities = Capabilities(paced=True, latency_samples=d.latency_samples, simulated=True)
        self.dt_s = cfg.dt_s
        self.dt_ns = int(round(cfg.dt_s * 1e9))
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
        self.latency_ns = d.latency_samples * self.dt_ns
        self.phase = "ramp_in"
        self._reset_state()

    # -- state --------------------------------------------------------------------------

    def _reset_state(self) -> None:
        self.stage.reset()
        self.t_open_ns = self.t_acq_ns = self.clock.now_ns()  # the stage's origin; the acquisition's
        self.next_i = 0  # index of the next sample the card takes
        self.fifo: deque = deque()
        self.overflow_at = -1
        self.pending: deque = deque()  # (time, amplifier input) not yet reached
        self.last_i = -1
        self.k_read = self.k_write = 0
        self.last_x: float | None = None
        self._arm()

    def _arm(self) -> None:
        """Select the faults of the current phase."""
        self.read_faults = [f for f in self.faults if f.phase == self.phase and f.kind != "write_error"]
        self.write_faults = [f for f in self.faults if f.phase == self.phase and f.kind == "write_error"]
        self.rail = self.stuck = False
        self.failing_writes = 0

    def on_phase(self, phase: str) -> None:
        """The session enters ``phase``: fault indices count from here.

        At ``ramp_in`` the acquisition (re)starts now, as the session arms the
        card's timed acquisition only when its loop is ready: nothing piles up
        in the FIFO while the loop process sets itself up.
        """
        if phase == "ramp_in":
            self.fifo.clear()
            self.t_acq_ns, self.next_i, self.overflow_at = self.clock.now_ns(), 0, -1
        self.phase = phase
        self.k_read = self.k_write = 0
        self._arm()

    def _calibrated(self, raw_v: float) -> float:
        return (raw_v - self.offset) * self.scale

    def open(self) -> None:
        """Start from rest, the acquisition at the clock's now; compile the kernels first."""
        self.stage.warm()
        self.phase = "ramp_in"
        self._reset_state()

    def close(self) -> None:
        """Nothing to release (the session leaves the output safe)."""

    # -- the card's time line -------------------------------------------------------------

    def _advance_to(self, now_ns: int) -> None:
        """Take every sample and apply every output change due by ``now_ns``, in time order."""
        t0, dt = self.t_open_ns, self.dt_ns
        stage, fifo, pending = self.stage, self.fifo, self.pending
        t_tick = self.t_acq_ns + self.next_i * dt
        while True:
            if pending and pending[0][0] <= t_tick:
                if pending[0][0] > now_ns:
                    break
                t, u = pending.popleft()
                stage.advance(t - t0)
                stage.set_input(u)
                continue
            if t_tick > now_ns:
                break
            stage.advance(t_tick - t0)
            raw = (stage.x + stage.noise()) / self.scale + self.offset
            fifo.append((self.next_i, from_phys(raw, self.ai_lo, self.ai_hi, self.ai_max)))
            self.next_i += 1
            t_tick += dt
            if len(fifo) > FIFO_SAMPLES and self.overflow_at < 0:
                self.overflow_at = self.next_i - 1
                fifo.popleft()

    def backlog(self) -> int:
        """Samples taken but not yet read, now."""
        self._advance_to(self.clock.now_ns())
        return len(self.fifo)

    def sample_time_ns(self) -> int:
        """When the sample ``read_v`` returned last was taken, on :attr:`clock`, ns."""
        return self.t_acq_ns + self.last_i * self.dt_ns

    def read_v(self) -> float:
        """The oldest sample not read yet, model V (1 V = 10 µm); blocks until one is taken.

        Raises
        ------
        DeviceError
            An injected read error or timeout; the acquisition buffer overflowed.
        """
        k = self.k_read
        self.k_read = k + 1
        clock = self.clock
        t_next = self.t_acq_ns + self.next_i * self.dt_ns
        if not self.fifo and t_next > clock.now_ns():
            clock.sleep_until(t_next)  # the card has not taken the next sample yet
        fault = next((f for f in self.read_faults if f.fires(k)), None) if self.read_faults else None
        if fault is not None and fault.kind == "stall":
            clock.stall(fault.seconds)
        self._advance_to(clock.now_ns())
        if self.overflow_at >= 0:
            raise DeviceError(f"mock: AI acquisition buffer overflowed at sample {self.overflow_at} "
                              f"({FIFO_SAMPLES} samples not read)")
        self.last_i, code = self.fifo.popleft()
        if fault is not None:
            if fault.kind == "read_error":
                raise DeviceError(f"mock: AI read failed at {fault.phase} sample {k} (injected)")
            if fault.kind == "timeout":
                raise DeviceError(f"mock: AI read timed out at {fault.phase} sample {k} (injected)")
            if fault.kind == "nan":
                return float("nan")
            self.rail |= fault.kind == "rail"
            self.stuck |= fault.kind == "stuck"
        if self.stuck and self.last_x is not None:
            return self.last_x
        if self.rail:
            code = self.ai_max
        x = self._calibrated(to_phys(code, self.ai_lo, self.ai_hi, self.ai_max))
        self.last_x = x
        return x

    def _ao(self, u_v: float) -> float:
        code = from_phys(u_v, self.ao_lo, self.ao_hi, self.ao_max)
        v = to_phys(code, self.ao_lo, self.ao_hi, self.ao_max)
        self.hw.record(v, code)
        return v

    def write_v(self, u_v: float) -> float:
        """Write ``u_v`` (V) to the AO now; it reaches the amplifier ``latency_samples`` ΔT later.

        Returns the AO volts (the code's value).

        Raises
        ------
        DeviceError
            An injected write error (nothing is written).
        """
        k = self.k_write
        self.k_write = k + 1
        if self.write_faults and any(f.fires(k) for f in self.write_faults):
            self.failing_writes = next(f.count for f in self.write_faults if f.fires(k))
        if self.failing_writes > 0:
            self.failing_writes -= 1
            raise DeviceError(f"mock: AO write failed at {self.phase} sample {k} (injected)")
        v = self._ao(u_v)
        lo, hi = self.amp_in
        v_in = lo if v < lo else hi if v > hi else v
        out = min(max(self.gain * v_in, self.amp_out[0]), self.amp_out[1])
        now = self.clock.now_ns()
        self._advance_to(now)
        if self.latency_ns:
            self.pending.append((now + self.latency_ns, out / self.gain))
        else:  # the change applies now
            self.stage.advance(now - self.t_open_ns)
            self.stage.set_input(out / self.gain)
        return v

    def output_channel(self) -> MockOutput:
        """An output-only handle on the same AO, usable from another process."""
        return MockOutput(self)

    def run_open_loop(self, u_cmd_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Play a waveform one value a sample through the chain, timed by the acquisition;
        ``(y_v, u_applied_v)``, ``y_v[k]`` read before ``u_cmd_v[k]`` is written."""
        u_cmd = np.asarray(u_cmd_v, dtype=float)
        y, ua = np.empty_like(u_cmd), np.empty_like(u_cmd)
        for k, u in enumerate(u_cmd):
            y[k] = self.read_v()
            ua[k] = self.write_v(float(u))
        return y, ua


@register("mock")
def make_mock(cfg, address: str = "", faults=()) -> MockDevice:
    """The mock of ``cfg``: ``mock`` (virtual clock) or ``mock:realtime`` (monotonic clock),
    optionally followed by faults (``mock:realtime,stall@5000=0.002``)."""
    words = [w.strip() for w in address.split(",") if w.strip()]
    realtime = False
    parsed = list(faults)
    for w in words:
        if w in ("realtime", "virtual"):
            realtime = w == "realtime"
        elif "@" in w:
            parsed.append(Fault.parse(w))
        else:
            raise DeviceError(f"--device = mock:{address}: {w!r} not understood; allowed: mock, mock:realtime, "
                              "and faults KIND@SAMPLE[/EVERY][=SECONDS] after a comma")
    return MockDevice(cfg, parsed, clock=MonotonicClock() if realtime else VirtualClock())
