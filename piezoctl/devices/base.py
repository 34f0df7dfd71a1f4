"""The device interface every stage implements.

A device is the chain DAQ card → amplifier → stage → sensor seen from the
controller: it takes the amplifier's input voltage and returns the sensor
reading, once a sample.  Siblings implement it:

* ``sim``: the embedded virtual stage, unpaced (:mod:`piezoctl.devices.sim`);
* ``mock`` and ``comedi:/dev/comediN``: the real chain's semantics and the
  PCI-1716 card (registered by their own modules).

Physics and controllers know nothing of devices; experiments take a device.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from piezoctl.devices.guard import DacCodes
from piezoctl.errors import ConfigError, PiezoctlError

if TYPE_CHECKING:  # pragma: no cover
    from piezoctl.config.schema import Config
    from piezoctl.devices.clock import Clock


class DeviceError(PiezoctlError, OSError):
    """The device failed: it cannot be opened, a read or write returned an error, a timeout."""

    exit_code = 1


@dataclass(frozen=True)
class DeviceLimits:
    """What a device accepts and can measure.

    Attributes
    ----------
    u_min_v, u_max_v : float
        Envelope of the amplifier input the device lets out, V.
    x_min_v, x_max_v : float
        Sensor range, sensor V (1 V = 10 µm).
    """

    u_min_v: float
    u_max_v: float
    x_min_v: float
    x_max_v: float


@dataclass(frozen=True)
class Capabilities:
    """What a device can do, declared by the device (never probed from its name).

    Attributes
    ----------
    paced : bool
        True when ``read_v`` delivers the samples of a hardware-timed
        acquisition in order (a FIFO: it blocks until the next sample, and
        :meth:`SessionDevice.backlog` says how many more wait); False when the
        session paces itself on the device's clock.
    latency_samples : int
        Samples between an AO write and the amplifier seeing it (0: at once).
    simulated : bool
        No stage behind it (``sim``, ``mock``): a fault cannot hurt hardware,
        and the session's late-cycle policy defaults to the tolerant one.
    """

    paced: bool
    latency_samples: int = 0
    simulated: bool = False


@runtime_checkable
class Device(Protocol):
    """A stage driven through its amplifier input and read through its sensor.

    Attributes
    ----------
    identity : str
        Who the device is, for provenance (``sim``, ``mock``, the card's name ...).
    name : str
        Short, stable name of the device (``sim``, ``mock``, ``mock:realtime``,
        ``comedi:/dev/comedi0``): the key of its fault latch.
    capabilities : Capabilities
        What it can do (valid after :meth:`open`: a card may refuse the timed acquisition).
    dt_s : float
        Sample period, s.
    limits : DeviceLimits
    ao_codes : DacCodes
        The AO converter (range, codes) the output guard quantises to.
    """

    identity: str
    name: str
    capabilities: Capabilities
    dt_s: float
    limits: DeviceLimits
    ao_codes: DacCodes

    def open(self) -> None:
        """Acquire the device and bring it to its safe state."""

    def close(self) -> None:
        """Bring the device to its safe state and release it."""

    def read_v(self) -> float:
        """Sensor reading of the current sample, sensor V."""

    def write_v(self, u_v: float) -> float:
        """Apply ``u_v`` (amplifier-input V) for one sample; return what was applied."""

    def run_open_loop(self, u_cmd_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Play a waveform, one value a sample, and record the sensor.

        Returns ``(y_v, u_applied_v)``, each shape (K,), with ``y_v[k]`` read
        before ``u_cmd_v[k]`` is applied.
        """


@runtime_checkable
class OutputChannel(Protocol):
    """An output-only handle on a device's AO, opened by the session's supervisor.

    It drives the output safe after the loop's process died, so it must work
    from another process than the one that opened the device.
    """

    def write_v(self, u_v: float) -> float:
        """Write ``u_v`` (amplifier-input V); return what was written."""

    def close(self) -> None:
        """Release the handle (the output keeps its value)."""


@runtime_checkable
class SessionDevice(Device, Protocol):
    """A device a real-time ``track`` session can run on (``mock``, ``comedi``).

    After :meth:`open` returns, ``read_v`` and ``write_v`` run without
    compiling anything (numba kernels are warmed by ``open``), so that no
    watchdog is armed before the code it watches is ready.

    Attributes
    ----------
    clock : Clock
        The clock the device's samples are timed on; the session paces,
        timestamps and watches on it.
    ao_range_v : tuple of float
        The card's AO range, V (the guard's envelope must lie inside it).
    """

    clock: Clock
    ao_range_v: tuple[float, float]

    def backlog(self) -> int:
        """Samples acquired but not yet read (0 for a device that is not paced)."""

    def sample_time_ns(self) -> int:
        """When the sample ``read_v`` returned last was taken, on :attr:`clock`, ns."""

    def on_phase(self, phase: str) -> None:
        """The session enters ``ramp_in``, ``loop`` or ``ramp_out``."""

    def output_channel(self) -> OutputChannel:
        """A new output-only handle on the same AO (see :class:`OutputChannel`)."""


#: Device kinds by name: factory(cfg, address) -> Device.  Backends register here.
REGISTRY: dict[str, Callable[[Config, str], Device]] = {}


def register(kind: str):
    """Class/function decorator adding a device factory under ``kind``."""

    def deco(factory):
        REGISTRY[kind] = factory
        return factory

    return deco


def open_device(spec: str, cfg: Config) -> Device:
    """Make the device named by ``spec`` (``sim``, ``mock``, ``comedi:/dev/comedi0``).

    The device is returned closed; use it as ``with contextlib.closing(...)``
    after ``open()``, or through an experiment, which opens and closes it.
    """
    # Backends register on import; import the built-in ones lazily here so that a
    # missing optional dependency (comedilib) only matters when it is asked for.
    from piezoctl.devices import sim  # noqa: F401

    kind, _, address = spec.partition(":")
    if kind not in REGISTRY and kind in ("mock", "comedi"):
        __import__(f"piezoctl.devices.{kind}")  # comedi imports comedilib only when opened
    if kind not in REGISTRY:
        raise ConfigError(f"--device = {spec!r} unknown; allowed: {', '.join(sorted(REGISTRY))} "
                          f"(e.g. sim, mock, comedi:/dev/comedi0)")
    return REGISTRY[kind](cfg, address)
