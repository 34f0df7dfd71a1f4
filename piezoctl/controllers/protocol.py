"""What every controller is: the :class:`Controller` protocol the loops rely on.

A controller is a pure step object (``reset()``, ``step(...) -> u``) that
knows nothing of devices.  Besides stepping in Python (hardware sessions,
tests), the fused simulation loop runs its numba kernel on its arrays
directly, and the stability analysis probes its state; the attributes they
use are declared here instead of being shared implicitly.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from piezoctl.config.schema import GainSet, ModelParams

#: ``kernel_id`` of the composite law (:func:`piezoctl.controllers.law.composite_step`).
KERNEL_COMPOSITE = 0
#: ``kernel_id`` of the PID baseline (:func:`piezoctl.controllers.pid.pid_step`).
KERNEL_PID = 1


@runtime_checkable
class Controller(Protocol):
    """A discrete controller, one sample at a time.

    Attributes
    ----------
    name : str
        ``emk``, ``observer``, ``proposed`` or ``pid``.
    gains : GainSet
    model : ModelParams
        Nominal model (sensor-volt units).
    dt_s, period_s : float
        Sampling period ΔT and reference period T, s.
    kernel_id : int
        :data:`KERNEL_COMPOSITE` or :data:`KERNEL_PID`: which kernel the fused loop runs.
    kernel : numba function
        That kernel, ``kernel(params, state, memory, table, x, xd, dxd, ddxd, phase, parts) -> u``.
    params, state, memory, table : ndarray
        The kernel's parameter vector, state (updated), memory (updated) and
        feedforward table, as passed to the kernel.
    parts : ndarray, shape (6,)
        After each step: u1, u2, u3 (V), d̂ (V/s^2), f̂ (V/s), r (V/s).
    part_names : tuple of str
        The parts this controller has.
    probe_indices : tuple of int
        Entries of ``state`` that are linear dynamic states (for the analysis).
    """

    name: str
    gains: GainSet
    model: ModelParams
    dt_s: float
    period_s: float
    kernel_id: int
    kernel: Any
    params: np.ndarray
    state: np.ndarray
    memory: np.ndarray
    table: np.ndarray
    parts: np.ndarray
    part_names: tuple[str, ...]
    probe_indices: tuple[int, ...]

    def reset(self) -> None:
        """Clear every state and memory: the next step is sample 0."""

    def set_steady(self) -> None:
        """Put the state past its start-up transient (for the linear analysis)."""

    def step(self, x_v: float, x_d_v: float, dx_d_v_s: float, ddx_d_v_s2: float, phase_rad: float) -> float:
        """u_k (amplifier-input V) from x_k (sensor V) and the reference (V, V/s, V/s^2, rad)."""
        ...
