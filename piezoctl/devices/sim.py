"""``sim``: the embedded virtual stage as a device, unpaced, on a virtual clock."""

from __future__ import annotations

import numpy as np

from piezoctl.devices.base import Capabilities, DeviceError, DeviceLimits, register
from piezoctl.devices.clock import VirtualClock
from piezoctl.devices.guard import DacCodes
from piezoctl.models.stage import StagePhysics, VirtualStage, build_stage_physics


class SimDevice:
    """The virtual stage behind the :class:`~piezoctl.devices.base.SessionDevice` interface.

    Each ``write_v`` advances the stage one sample; a session paces it on its
    :class:`~piezoctl.devices.clock.VirtualClock`, so it runs as fast as it can.

    Parameters
    ----------
    physics : StagePhysics
    seed : int
        Sensor-noise seed.
    """

    name = "sim"
    capabilities = Capabilities(paced=False, latency_samples=0, simulated=True)

    def __init__(self, physics: StagePhysics, seed: int = 0):
        self.stage = VirtualStage(physics, seed=seed)
        self.identity = "sim (piezoctl virtual stage)"
        self.dt_s = physics.dt_s
        self.clock = VirtualClock()
        lo, hi = physics.amplifier_input_v
        self.limits = DeviceLimits(max(lo, physics.dac.lo_v), min(hi, physics.dac.hi_v),
                                   physics.adc.lo_v, physics.adc.hi_v)
        self.ao_codes = DacCodes.of_bits(physics.dac.lo_v, physics.dac.hi_v, physics.dac.bits)
        self.ao_range_v = (physics.dac.lo_v, physics.dac.hi_v)
        self._t_read = 0

    def open(self) -> None:
        """Start from rest at t = 0.

        Nothing is compiled here: the virtual stage is no session device (no
        watchdog waits on it), and its users play whole sequences through
        :meth:`run_open_loop`, whose ahead-of-time compiled copy needs no numba.
        ``read_v``/``write_v`` load their kernels on first call.
        """
        self.stage.reset()

    def close(self) -> None:
        """Nothing to release."""

    def read_v(self) -> float:
        """ADC reading now, sensor V."""
        self._t_read = self.clock.now_ns()
        return self.stage.read_v()

    def write_v(self, u_v: float) -> float:
        """Apply ``u_v`` for one sample."""
        return self.stage.write_v(u_v)

    def backlog(self) -> int:
        """Always 0: the stage waits for the session."""
        return 0

    def sample_time_ns(self) -> int:
        """When the last reading was taken, on :attr:`clock`, ns."""
        return self._t_read

    def on_phase(self, phase: str) -> None:
        """Nothing to do per phase."""

    def output_channel(self):
        """None to give: the virtual stage lives (and dies) with the loop process.

        Raises
        ------
        DeviceError
            Always.
        """
        raise DeviceError("sim: the virtual stage lived in the loop process; no output left to drive")

    def run_open_loop(self, u_cmd_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Play a waveform through the fused kernel."""
        return self.stage.run_open_loop(u_cmd_v)


@register("sim")
def make_sim(cfg, address: str = "", *, drift: bool = True, noise: bool = True) -> SimDevice:
    """The virtual stage of ``cfg.stage`` (``address`` unused)."""
    return SimDevice(build_stage_physics(cfg.stage, cfg.dt_s, drift=drift, noise=noise), seed=cfg.stage.seed)
