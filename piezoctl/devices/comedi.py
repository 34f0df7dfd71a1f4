"""``comedi:/dev/comediN``: the Advantech PCI-1716 through comedilib.

Facts this backend builds on:

* mainline Linux's ``adv_pci1710`` driver does not list the PCI-1716; the
  out-of-tree Comedi built with DKMS does: AI subdevice 0 (16-bit, ±10 V and
  smaller ranges), AO subdevice 1 (16-bit, software-updated only);
* Debian's ``python3-comedilib`` installs the SWIG module as
  ``comedi/comedi.py`` without ``__init__.py`` under the system's
  ``dist-packages``: the import is ``from comedi import comedi``, and a venv
  needs that folder on its path (appended, so the venv's packages win);
* comedilib reports errors as return codes (``None``, −1), not exceptions:
  every call is checked and turned into a one-line :class:`DeviceError`
  carrying ``comedi_strerror(comedi_errno())``.

Conversions use ``comedi_get_range``, ``comedi_get_maxdata``,
``comedi_to_phys`` (with ``COMEDI_OOR_NUMBER``, so the rails read as the
range's ends) and ``comedi_from_phys``.  comedilib is imported only when a
comedi device is opened (or its conversions asked for).

Pacing: :meth:`ComediDevice.open` asks the AI subdevice for a timed
acquisition (a comedi command, one scan per ΔT, never stopping); when the
driver accepts it, ``read_v`` blocks on the card's FIFO and wakes once a
sample (``capabilities.paced``): a late loop finds the samples it missed in
the buffer (:meth:`ComediDevice.backlog`, ``comedi_get_buffer_contents``),
each timed ``t_start + i ΔT`` on the host's monotonic clock.  Otherwise
reads are single instructions and the session paces itself on that clock.
"""

from __future__ import annotations

import os
import select
import struct
import sys
from typing import Any

from piezoctl.devices.base import Capabilities, DeviceError, DeviceLimits, register
from piezoctl.devices.clock import MonotonicClock
from piezoctl.devices.guard import DacCodes
from piezoctl.units import UM_PER_V

SYSTEM_DIST_PACKAGES = "/usr/lib/python3/dist-packages"
_AREFS = {"ground": "AREF_GROUND", "common": "AREF_COMMON", "diff": "AREF_DIFF", "other": "AREF_OTHER"}


def import_comedi():
    """``from comedi import comedi``, with the system's dist-packages appended to the path if needed.

    Raises
    ------
    DeviceError
        comedilib's Python binding is not installed.
    """
    try:
        from comedi import comedi as c
        return c
    except ImportError:
        pass
    if SYSTEM_DIST_PACKAGES not in sys.path and os.path.isdir(SYSTEM_DIST_PACKAGES):
        sys.path.append(SYSTEM_DIST_PACKAGES)
        sys.modules.pop("comedi", None)
        try:
            from comedi import comedi as c
            return c
        except ImportError:
            pass
    raise DeviceError("comedi: the comedilib Python binding is not installed "
                      "(apt-get install python3-comedilib; `from comedi import comedi` failed)")


class Conversion:
    """Code ↔ volts of one channel through comedilib (``comedi_to_phys``/``comedi_from_phys``).

    Parameters
    ----------
    c : module
        The ``comedi`` SWIG module.
    rng : comedi_range
        The channel's range (``comedi_get_range``).
    maxdata : int
        The channel's largest code (``comedi_get_maxdata``).
    """

    def __init__(self, c, rng, maxdata: int):
        self.c, self.rng, self.maxdata = c, rng, int(maxdata)
        self.lo_v, self.hi_v = float(rng.min), float(rng.max)
        c.comedi_set_global_oor_behavior(c.COMEDI_OOR_NUMBER)

    @classmethod
    def of_range(cls, lo_v: float, hi_v: float, maxdata: int) -> Conversion:
        """A conversion over a range given by hand (tests, no card)."""
        c = import_comedi()
        rng = c.comedi_range()
        rng.min, rng.max, rng.unit = float(lo_v), float(hi_v), c.UNIT_volt
        return cls(c, rng, maxdata)

    def to_phys(self, code: int) -> float:
        """Code → V."""
        return self.c.comedi_to_phys(int(code), self.rng, self.maxdata)

    def from_phys(self, v: float) -> int:
        """V → code (comedilib clips to 0..maxdata)."""
        return int(self.c.comedi_from_phys(float(v), self.rng, self.maxdata))


class ComediOutput:
    """An output-only handle of its own on the card's AO (for the supervisor)."""

    def __init__(self, path: str, cfg):
        self.dev = ComediDevice(cfg, path)
        self.dev._open_handle()
        self.dev._setup_ao()

    def write_v(self, u_v: float) -> float:
        """Write ``u_v`` (V) to the AO."""
        return self.dev.write_v(u_v)

    def close(self) -> None:
        """Close this handle; the output keeps its value."""
        self.dev._close_handle()


class ComediDevice:
    """The PCI-1716 (or any comedi card with an AI and an AO subdevice).

    Parameters
    ----------
    cfg : Config
        Uses ``dt_s`` and ``device`` (subdevices, channels, ranges, aref, sensor calibration).
    path : str
        Device file, default ``/dev/comedi0``.
    """

    def __init__(self, cfg, path: str = ""):
        self.cfg = cfg
        self.d = cfg.device
        self.path = path or "/dev/comedi0"
        self.dt_s = cfg.dt_s
        self.name = self.identity = f"comedi:{self.path}"
        self.clock = MonotonicClock()
        self.paced = False
        self._i = -1
        self._t_start = self._t_read = 0
        self.ao_range_v = tuple(self.d.ao_range_v)
        self.ao_codes = DacCodes.of_bits(self.ao_range_v[0], self.ao_range_v[1], self.d.ao_bits)  # the card's once open
        self.limits = DeviceLimits(*self.d.envelope_v, *self.d.ai_range_v)
        self.c: Any = None
        self.handle: Any = None
        self.scale = self.d.sensor_um_per_v / UM_PER_V
        self._fd = None

    # -- comedilib calls, every return code checked ---------------------------------

    def _fail(self, what: str) -> DeviceError:
        c = self.c
        why = c.comedi_strerror(c.comedi_errno()) if c is not None else "unknown error"
        return DeviceError(f"comedi:{self.path}: {what} failed ({why})")

    def _check(self, ret, what: str):
        if ret is None or (isinstance(ret, int) and ret < 0):
            raise self._fail(what)
        return ret

    def _open_handle(self) -> None:
        if not os.path.exists(self.path):
            raise DeviceError(f"comedi:{self.path}: no such device file; is the card installed and the "
                              "Comedi driver loaded? (see README, Hardware: comedi_board_info)")
        self.c = import_comedi()
        handle = self.c.comedi_open(self.path)
        if handle is None:
            raise self._fail("comedi_open")
        self.handle = handle

    def _close_handle(self) -> None:
        if self.handle is not None:
            h, self.handle = self.handle, None
            self._check(self.c.comedi_close(h), "comedi_close")

    def _channel(self, subd: int, chan: int, rng_index: int, want_type, want_range, what: str) -> Conversion:
        c, h = self.c, self.handle
        kind = self._check(c.comedi_get_subdevice_type(h, subd), f"{what} comedi_get_subdevice_type")
        if kind != want_type:
            raise DeviceError(f"comedi:{self.path}: subdevice {subd} has type {kind}, not {what} "
                              f"(device.{what.lower()}_subdevice)")
        n = self._check(c.comedi_get_n_channels(h, subd), f"{what} comedi_get_n_channels")
        if not 0 <= chan < n:
            raise DeviceError(f"comedi:{self.path}: {what} channel {chan} outside 0 <= channel <= {n - 1}")
        maxdata = self._check(c.comedi_get_maxdata(h, subd, chan), f"{what} comedi_get_maxdata")
        if maxdata == 0:
            raise self._fail(f"{what} comedi_get_maxdata")
        rng = c.comedi_get_range(h, subd, chan, rng_index)
        if rng is None:
            raise self._fail(f"{what} comedi_get_range (range {rng_index})")
        lo, hi = want_range
        if abs(rng.min - lo) > 1e-6 * (hi - lo) or abs(rng.max - hi) > 1e-6 * (hi - lo):
            raise DeviceError(f"comedi:{self.path}: {what} range {rng_index} is {rng.min:g}..{rng.max:g} V, "
                              f"config says {lo:g}..{hi:g} V (device.{what.lower()}_range_v)")
        return Conversion(c, rng, maxdata)

    def _setup_ao(self) -> None:
        d = self.d
        self.ao = self._channel(d.ao_subdevice, d.ao_channel, d.ao_range, self.c.COMEDI_SUBD_AO,
                                d.ao_range_v, "AO")
        self.aref = getattr(self.c, _AREFS[d.aref])

    def _try_timed_ai(self) -> bool:
        """Start a timed acquisition of one AI channel, one scan per ΔT; False if refused."""
        c, h, d = self.c, self.handle, self.d
        try:
            cmd = c.comedi_cmd_struct()
            ns = int(round(self.dt_s * 1e9))
            if c.comedi_get_cmd_generic_timed(h, d.ai_subdevice, cmd, 1, ns) < 0:
                return False
            chans = c.chanlist(1)
            chans[0] = c.cr_pack(d.ai_channel, d.ai_range, self.aref)
            cmd.chanlist, cmd.chanlist_len = chans, 1
            cmd.stop_src, cmd.stop_arg = c.TRIG_NONE, 0
            for _ in range(2):
                if c.comedi_command_test(h, cmd) < 0:
                    return False
            if cmd.scan_begin_arg != ns or c.comedi_command(h, cmd) < 0:
                return False
        except (AttributeError, TypeError):
            return False
        self._chans = chans  # keep the chanlist alive while the command runs
        self._t_start, self._i = self.clock.now_ns(), -1
        self._fd = c.comedi_fileno(h)
        flags = self._check(c.comedi_get_subdevice_flags(h, d.ai_subdevice), "comedi_get_subdevice_flags")
        self._fmt = "<I" if flags & c.SDF_LSAMPL else "<H"
        self._size = struct.calcsize(self._fmt)
        return True

    # -- the Device protocol ----------------------------------------------------------

    def open(self) -> None:
        """Open the card, check subdevices, channels and ranges, start the timed AI if possible.

        Raises
        ------
        DeviceError
            One line: no device file, comedilib missing, a failed call, a range
            that differs from the config.
        """
        self._open_handle()
        try:
            d = self.d
            self.identity = f"comedi:{self.path} ({self.c.comedi_get_board_name(self.handle)})"
            self._setup_ao()
            self.ai = self._channel(d.ai_subdevice, d.ai_channel, d.ai_range, self.c.COMEDI_SUBD_AI,
                                    d.ai_range_v, "AI")
            self.limits = DeviceLimits(d.envelope_v[0], d.envelope_v[1], self._cal(self.ai.to_phys(0)),
                                       self._cal(self.ai.to_phys(self.ai.maxdata)))
            self.ao_range_v = (self.ao.lo_v, self.ao.hi_v)
            self.ao_codes = DacCodes(self.ao.lo_v, self.ao.hi_v, self.ao.maxdata)
            self.paced = self._try_timed_ai()
        except BaseException:
            self._close_handle()
            raise

    def close(self) -> None:
        """Stop the acquisition and close the card (the session leaves the output safe first)."""
        if self.handle is not None and self._fd is not None:
            self.c.comedi_cancel(self.handle, self.d.ai_subdevice)
            self._fd = None
        self._close_handle()

    def _cal(self, raw_v: float) -> float:
        return (raw_v - self.d.sensor_offset_v) * self.scale

    @property
    def capabilities(self) -> Capabilities:
        """Paced when the card accepted the timed acquisition (known after :meth:`open`)."""
        return Capabilities(paced=self.paced, latency_samples=0, simulated=False)

    def backlog(self) -> int:
        """Samples in the acquisition buffer not read yet (0 without a timed acquisition)."""
        if self._fd is None:
            return 0
        n = self._check(self.c.comedi_get_buffer_contents(self.handle, self.d.ai_subdevice),
                        "comedi_get_buffer_contents")
        return int(n) // self._size

    def sample_time_ns(self) -> int:
        """When the last sample read was taken: ``t_start + i ΔT`` (timed), else the read's time, ns."""
        if self._fd is None:
            return self._t_read
        return self._t_start + self._i * int(round(self.dt_s * 1e9))

    def read_v(self) -> float:
        """The sensor now (timed: the next sample of the acquisition), model V."""
        if self._fd is not None:
            ready, _, _ = select.select([self._fd], [], [], self.d.read_timeout_s)
            if not ready:
                raise DeviceError(f"comedi:{self.path}: AI sample timed out after {self.d.read_timeout_s:g} s")
            try:
                raw = os.read(self._fd, self._size)
            except OSError as exc:
                raise DeviceError(f"comedi:{self.path}: AI read failed ({exc.strerror})") from None
            if len(raw) != self._size:
                raise DeviceError(f"comedi:{self.path}: AI read returned {len(raw)} bytes, not {self._size}")
            code = struct.unpack(self._fmt, raw)[0]
            self._i += 1
        else:
            self._t_read = self.clock.now_ns()
            d = self.d
            res = self.c.comedi_data_read(self.handle, d.ai_subdevice, d.ai_channel, d.ai_range, self.aref)
            ret, code = (res[0], res[1]) if isinstance(res, (list, tuple)) else (res, None)
            if ret is None or ret < 0 or code is None:
                raise self._fail("AI comedi_data_read")
        return self._cal(self.ai.to_phys(code))

    def write_v(self, u_v: float) -> float:
        """Write ``u_v`` (V) to the AO; return the volts of the code written."""
        d = self.d
        code = self.ao.from_phys(u_v)
        ret = self.c.comedi_data_write(self.handle, d.ao_subdevice, d.ao_channel, d.ao_range, self.aref, code)
        if ret is None or ret < 0:
            raise self._fail("AO comedi_data_write")
        return self.ao.to_phys(code)

    def on_phase(self, phase: str) -> None:
        """At ``ramp_in``, restart the timed acquisition now (a fresh buffer, nothing stale in it).

        Raises
        ------
        DeviceError
            The card refused to restart it (the session then ramps out).
        """
        if phase == "ramp_in" and self._fd is not None:
            self._check(self.c.comedi_cancel(self.handle, self.d.ai_subdevice), "comedi_cancel")
            self._fd = None
            if not self._try_timed_ai():
                raise DeviceError(f"comedi:{self.path}: the timed acquisition could not be restarted")

    def output_channel(self) -> ComediOutput:
        """A fresh handle on the AO, for the supervisor process."""
        return ComediOutput(self.path, self.cfg)

    def run_open_loop(self, u_cmd_v):
        """Play a waveform sample by sample, paced by the card or a monotonic clock."""
        import time

        import numpy as np

        u_cmd = np.asarray(u_cmd_v, dtype=float)
        y, ua = np.empty_like(u_cmd), np.empty_like(u_cmd)
        dt_ns, t0 = int(round(self.dt_s * 1e9)), time.perf_counter_ns()
        for k, u in enumerate(u_cmd):
            while not self.paced and time.perf_counter_ns() < t0 + k * dt_ns:
                pass
            y[k] = self.read_v()
            ua[k] = self.write_v(float(u))
        return y, ua


@register("comedi")
def make_comedi(cfg, address: str = "") -> ComediDevice:
    """The comedi device at ``address`` (default ``/dev/comedi0``); nothing is opened yet."""
    return ComediDevice(cfg, address)
