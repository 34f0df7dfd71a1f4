"""``sim``: the embedded virtual stage as a device, unpaced."""

from __future__ import annotations

import numpy as np

from piezoctl.devices.base import DeviceLimits, register
from piezoctl.devices.guard import DacCodes
from piezoctl.models.stage import StagePhysics, VirtualStage, build_stage_physics


class SimDevice:
    """The virtual stage behind the :class:`~piezoctl.devices.base.Device` interface.

    Parameters
    ----------
    physics : StagePhysics
    seed : int
        Sensor-noise seed.
    """

    def __init__(self, physics: StagePhysics, seed: int = 0):
        self.stage = VirtualStage(physics, seed=seed)
        self.identity = "sim (piezoctl virtual stage)"
        self.dt_s = physics.dt_s
        lo, hi = physics.amplifier_input_v
        self.limits = DeviceLimits(max(lo, physics.dac.lo_v), min(hi, physics.dac.hi_v),
                                   physics.adc.lo_v, physics.adc.hi_v)
        self.ao_codes = DacCodes.of_bits(physics.dac.lo_v, physics.dac.hi_v, physics.dac.bits)

    def open(self) -> None:
        """Start from rest, demagnetised, at t = 0."""
        self.stage.reset()

    def close(self) -> None:
        """Nothing to release."""

    def read_v(self) -> float:
        """ADC reading now, sensor V."""
        return self.stage.read_v()

    def write_v(self, u_v: float) -> float:
        """Apply ``u_v`` for one sample."""
        return self.stage.write_v(u_v)

    def run_open_loop(self, u_cmd_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Play a waveform through the fused kernel."""
        return self.stage.run_open_loop(u_cmd_v)


@register("sim")
def make_sim(cfg, address: str = "", *, drift: bool = True, noise: bool = True) -> SimDevice:
    """The virtual stage of ``cfg.stage`` (``address`` unused)."""
    return SimDevice(build_stage_physics(cfg.stage, cfg.dt_s, drift=drift, noise=noise), seed=cfg.stage.seed)
