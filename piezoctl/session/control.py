"""The loop process's control block: a few numbers in shared memory, read by the supervisor.

The loop writes its heartbeat, phase, the value on the output and its
late-cycle counters; the supervisor reads them (watchdog, live view, driving
the output safe after the loop died) and may ask the loop to stop
(:data:`C_STOP`, e.g. when the trace writer died).  Tests and tools may map
the same block from a file (``$PIEZOCTL_CONTROL``) to wait for the loop's
heartbeat instead of sleeping.
"""

from __future__ import annotations

import os

from piezoctl.shm import shared_floats

#: Slots (float64).
C_BEAT, C_PHASE, C_LAST_U, C_STOP, C_MISSED, C_OVERRUNS, C_SAMPLES, C_PID = range(8)
N_SLOTS = 8
#: Phases written to ``C_PHASE``.
PHASE_START, PHASE_RAMP_IN, PHASE_LOOP, PHASE_RAMP_OUT, PHASE_DONE = range(5)
#: Stop requests written to ``C_STOP`` by the supervisor.
STOP_WRITER_FAILED = 1.0
#: Environment variable naming a file to map the control block from.
CONTROL_ENV = "PIEZOCTL_CONTROL"


class ControlBlock:
    """``N_SLOTS`` float64 shared between the loop process and its supervisor.

    Parameters
    ----------
    path : str, optional
        File to map (created, truncated to size); default ``$PIEZOCTL_CONTROL``, else anonymous.
    """

    def __init__(self, path: str | None = None):
        path = path if path is not None else os.environ.get(CONTROL_ENV) or None
        self._mm, self.slots = shared_floats(N_SLOTS, path)

    def reset(self) -> None:
        """All zero, no output known."""
        self.slots[:] = 0.0
        self.slots[C_LAST_U] = float("nan")

    @property
    def beat(self) -> int:
        """Heartbeat: bumped at every output written and every loop sample."""
        return int(self.slots[C_BEAT])

    @property
    def phase(self) -> int:
        """One of the ``PHASE_*`` values."""
        return int(self.slots[C_PHASE])
