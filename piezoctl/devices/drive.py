"""Open-loop drives through the output guard (``calibrate`` and ``identify`` on a device).

Every value an open-loop experiment writes passes one :class:`OutputGuard`,
in the code space of the device's DAC, and every drive ends at the safe
voltage, whatever happens:

1. **ramp in**: the output starts at ``device.safe_v`` and ramps (at
   ``device.ramp_v_per_s``) to the waveform's first value;
2. **waveform**: each sample is clamped to ``device.envelope_v`` and
   slew-limited to ``device.slew_v_per_s`` (recorded);
3. **ramp out**: back to ``device.safe_v`` at ``device.ramp_v_per_s``,
   also after a device error, a guard fault or Ctrl-C (then re-raised).  A
   failed ramp write is followed by writing the safe value directly.

The sensor is read once a sample in the ramp in and the waveform (a paced
card's acquisition stays in step); the ramp out only writes.  The ``sim``
device plays the whole guarded sequence through its fused kernel (the guard
vectorised, :meth:`OutputGuard.apply`); the others are driven sample by
sample, the ``comedi`` card paced by its timed acquisition or a monotonic
clock, the ``mock`` as fast as it goes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from piezoctl.config.schema import Config
from piezoctl.devices.base import Device, DeviceError
from piezoctl.devices.guard import GuardLimits, OutputFault, OutputGuard, check_limits
from piezoctl.devices.sim import SimDevice
from piezoctl.errors import LimitError


@dataclass
class OpenLoopRun:
    """What a guarded open-loop drive recorded.

    Attributes
    ----------
    y_v : ndarray, shape (K,)
        Sensor readings, sensor V; ``y_v[k]`` read before sample k's output.
    u_v : ndarray, shape (K,)
        The output as the device reports it applied, V.
    u_out_v : ndarray, shape (K,)
        What the guard let out for each requested sample, V.
    ramp_in_n, ramp_out_n : int
        Samples of the ramps to and from the safe voltage (not recorded).
    clamped_n : int
        Samples the envelope cut.
    """

    y_v: np.ndarray
    u_v: np.ndarray
    u_out_v: np.ndarray
    ramp_in_n: int
    ramp_out_n: int
    clamped_n: int


def guard_limits(cfg: Config, device: Device) -> GuardLimits:
    """The output limits of ``cfg.device`` checked against ``device``'s AO and amplifier ranges.

    Raises
    ------
    LimitError
        One line per problem (see :func:`piezoctl.devices.guard.check_limits`).
    """
    d = cfg.device
    dac = device.ao_codes
    amp = device.stage.physics.amplifier_input_v if isinstance(device, SimDevice) else d.amplifier_input_v
    return check_limits(d.envelope_v, d.safe_v, d.slew_v_per_s, d.ramp_v_per_s, device.dt_s,
                        tuple(amp), (dac.lo_v, dac.hi_v), dac=dac)


def refuse_outside(u_cmd_v: np.ndarray, limits: GuardLimits, what: str) -> None:
    """Refuse a waveform that leaves the envelope (before the device is touched).

    Raises
    ------
    LimitError
        ``what`` needs u outside ``device.envelope_v``: value, limit, unit.
    """
    u = np.asarray(u_cmd_v, dtype=float)
    if u.size and not (np.all(np.isfinite(u)) and limits.lo_v <= u.min() and u.max() <= limits.hi_v):
        raise LimitError(f"{what} needs u = {np.nanmin(u):.3f}..{np.nanmax(u):.3f} V, outside device.envelope_v = "
                         f"[{limits.lo_v:g}, {limits.hi_v:g}] V; allowed: a waveform inside the envelope")


def drive_open_loop(device: Device, u_cmd_v: np.ndarray, limits: GuardLimits) -> OpenLoopRun:
    """Open ``device``, play ``u_cmd_v`` through the guard between ramps from and to safe, close it.

    Parameters
    ----------
    device : Device
        Closed; opened and closed here.
    u_cmd_v : ndarray, shape (K,)
        Requested waveform, V.
    limits : GuardLimits
        From :func:`guard_limits`.

    Returns
    -------
    OpenLoopRun

    Raises
    ------
    DeviceError, OutputFault, KeyboardInterrupt
        Re-raised after the output was ramped (or written) to the safe voltage.
    """
    u = np.ascontiguousarray(u_cmd_v, dtype=float).ravel()
    guard = OutputGuard(limits, dac=device.ao_codes)
    bad = np.flatnonzero(~np.isfinite(u))
    if bad.size:  # refused before the device is touched
        raise OutputFault(f"open-loop waveform u = {u[bad[0]]} V at sample {bad[0]} is not finite; nothing written")
    device.open()
    try:
        if isinstance(device, SimDevice):
            return _play_sequence(device, guard, u)
        return _play_samples(device, guard, u)
    finally:
        device.close()


def _play_sequence(device: SimDevice, guard: OutputGuard, u: np.ndarray) -> OpenLoopRun:
    """The virtual stage: the guarded sequence (ramp in, waveform, ramp out) in one kernel call."""
    ramp_in = guard.ramp_values(u[0]) if u.size else np.zeros(0)  # from safe_v to the first value
    body = guard.apply(u)
    ramp_out = guard.ramp_values(guard.safe)
    y, ua = device.run_open_loop(np.concatenate([ramp_in, body, ramp_out]))
    a, b = ramp_in.size, ramp_in.size + u.size
    return OpenLoopRun(y[a:b], ua[a:b], body, a, ramp_out.size, int(np.count_nonzero((u > guard.hi) | (u < guard.lo))))


class _Clock:
    """Busy-waits for sample ticks on a monotonic clock, or not at all."""

    def __init__(self, dt_s: float, enabled: bool):
        self.dt_ns, self.enabled, self.t0 = int(round(dt_s * 1e9)), enabled, time.perf_counter_ns()

    def wait(self, k: int) -> None:
        if self.enabled:
            due = self.t0 + k * self.dt_ns
            while time.perf_counter_ns() < due:
                pass


def _clock_paced(device: Device) -> bool:
    """Whether the drive must pace a card itself: a comedi card without a timed acquisition."""
    from piezoctl.devices.comedi import ComediDevice

    return isinstance(device, ComediDevice) and not device.paced


def _play_samples(device: Device, guard: OutputGuard, u: np.ndarray) -> OpenLoopRun:
    """A device driven one read and one write a sample; ramps out on every way out."""
    clock = _Clock(device.dt_s, _clock_paced(device))
    read, write = device.read_v, device.write_v
    y, ua, out = np.empty_like(u), np.empty_like(u), np.empty_like(u)
    i = n_in = clamped = 0
    try:
        read()
        write(guard.safe)  # the output starts at the safe value
        prev = guard.last_v
        for v in guard.ramp(u[0] if u.size else guard.safe):  # each value committed as it is pulled
            i += 1
            clock.wait(i)
            read()
            try:
                write(v)
            except DeviceError:
                guard.last_v = prev  # not written: the previous value holds
                raise
            prev = v
            n_in += 1
        for k in range(u.size):
            i += 1
            clock.wait(i)
            y[k] = read()
            v = guard.propose(u[k])
            ua[k] = write(v)
            guard.commit(v)
            out[k] = v
            clamped += u[k] > guard.hi or u[k] < guard.lo
    except BaseException:
        _ramp_out(device, guard, clock, i)  # raises only when the output could not be driven safe
        raise
    n_out, problem = _ramp_out(device, guard, clock, i)
    if problem:
        raise DeviceError(problem)
    return OpenLoopRun(y, ua, out, n_in, n_out, int(clamped))


def _ramp_out(device: Device, guard: OutputGuard, clock: _Clock, i: int) -> tuple[int, str]:
    """Ramp the output to the safe value (writes only); on a failed write, write safe directly.

    Returns
    -------
    n : int
        Ramp samples written.
    problem : str
        Why the ramp failed (the safe value was then written directly), or ``""``.

    Raises
    ------
    DeviceError
        The output could not be driven safe.
    """
    n, prev = 0, guard.last_v
    try:
        for v in guard.ramp(guard.safe):
            i += 1
            clock.wait(i)
            device.write_v(v)
            prev = v
            n += 1
        return n, ""
    except DeviceError as exc:
        guard.last_v = prev
        failed = exc
    problem = f"shutdown ramp failed at {prev:.3f} V ({failed}); safe value {guard.safe:.3f} V written directly"
    for _ in range(3):
        try:
            device.write_v(guard.safe)
            guard.last_v = guard.safe
            return n, problem
        except DeviceError as exc:
            failed = exc
    raise DeviceError(f"COULD NOT DRIVE THE OUTPUT SAFE after the open-loop drive: the shutdown ramp "
                      f"failed at {prev:.3f} V and so did writing the safe {guard.safe:.3f} V ({failed})") from None


__all__ = ["OpenLoopRun", "OutputFault", "drive_open_loop", "guard_limits", "refuse_outside"]
