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

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol, runtime_checkable

import numpy as np

from piezoctl.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from piezoctl.config.schema import Config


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


@runtime_checkable
class Device(Protocol):
    """A stage driven through its amplifier input and read through its sensor.

    Attributes
    ----------
    identity : str
        Who the device is, for provenance (``sim``, ``mock``, the card's name ...).
    dt_s : float
        Sample period, s.
    limits : DeviceLimits
    """

    identity: str
    dt_s: float
    limits: DeviceLimits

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


#: Device kinds by name: factory(cfg, address) -> Device.  Backends register here.
REGISTRY: dict[str, Callable[["Config", str], Device]] = {}


def register(kind: str):
    """Class/function decorator adding a device factory under ``kind``."""

    def deco(factory):
        REGISTRY[kind] = factory
        return factory

    return deco


def open_device(spec: str, cfg: "Config") -> Device:
    """Make the device named by ``spec`` (``sim``, ``mock``, ``comedi:/dev/comedi0``).

    The device is returned closed; use it as ``with contextlib.closing(...)``
    after ``open()``, or through an experiment, which opens and closes it.
    """
    # Backends register on import; import the built-in ones lazily here so that a
    # missing optional dependency (comedilib) only matters when it is asked for.
    from piezoctl.devices import sim  # noqa: F401

    kind, _, address = spec.partition(":")
    if kind not in REGISTRY:
        try:
            __import__(f"piezoctl.devices.{kind}")
        except ImportError:
            pass
    if kind not in REGISTRY:
        raise ConfigError(f"--device = {spec!r} unknown; allowed: {', '.join(sorted(REGISTRY))} "
                          f"(e.g. sim, mock, comedi:/dev/comedi0)")
    return REGISTRY[kind](cfg, address)
