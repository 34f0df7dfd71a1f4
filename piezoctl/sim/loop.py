"""The fused closed loop: virtual stage + composite controller, compiled whole.

This is the product's inner loop.  It calls the same numba kernels as the
step objects (:class:`~piezoctl.controllers.composite.CompositeController`,
:class:`~piezoctl.models.stage.VirtualStage`), so a simulation and a
sample-by-sample session compute the same numbers; compiling the loop as a
whole removes the Python call overhead: `make bench` measures about 0.12 µs a
step for the loop, against 0.65 µs for one call of the step object alone.
"""

from __future__ import annotations

import numpy as np

from piezoctl.controllers.law import composite_step
from piezoctl.controllers.pid import pid_step
from piezoctl.controllers.protocol import KERNEL_COMPOSITE, KERNEL_PID  # noqa: F401  (kernel_id values)
from piezoctl.jit import njit
from piezoctl.models.stage import P_DT, stage_apply, stage_measure

# Controller kernels by ``kernel_id`` (defined once, in controllers.protocol).  An integer switch,
# not a function-typed argument: numba's on-disk cache index cannot hold function types safely.

#: Position magnitude (sensor V) beyond which a run is declared diverged.
DIVERGED_V = 1.0e3


#: The fused loop's signature, for its ahead-of-time compiled copy (:mod:`piezoctl.jit.aot`).
CLOSED_LOOP_SIGNATURE = "i8(i8, " + ", ".join(["f8[::1]"] * 17) + ", f8[:, ::1], f8[::1])"


@njit(cache=True, aot=CLOSED_LOOP_SIGNATURE)
def closed_loop(kernel_id, sp, weights, thresholds, xv, play, noise,
                cp, cs, mem, table, xd, dxd, ddxd, phase,
                x_out, u_out, ua_out, parts_out, xt_out):
    """Run the closed loop over ``xd.size`` samples with the controller ``kernel_id``.

    ``kernel_id`` selects :func:`~piezoctl.controllers.law.composite_step`
    (:data:`KERNEL_COMPOSITE`) or :func:`~piezoctl.controllers.pid.pid_step`
    (:data:`KERNEL_PID`); both have the same signature.

    Writes the ADC reading ``x_out[k]`` (V), the controller output
    ``u_out[k]`` (V), the voltage that reached the amplifier ``ua_out[k]`` (V)
    and the controller parts ``parts_out[:, k]``, and the true (noise-free,
    unquantised) position ``xt_out[k]`` (sensor V) that reading was taken of.  Returns the number of
    samples completed; fewer than ``xd.size`` means the run diverged (a
    non-finite u or a position beyond :data:`DIVERGED_V`).
    """
    dt = sp[P_DT]
    parts = np.zeros(parts_out.shape[0])
    for k in range(xd.size):
        y = stage_measure(sp, xv, noise[k])
        xt = xv[0]
        if kernel_id == KERNEL_PID:
            u = pid_step(cp, cs, mem, table, y, xd[k], dxd[k], ddxd[k], phase[k], parts)
        else:
            u = composite_step(cp, cs, mem, table, y, xd[k], dxd[k], ddxd[k], phase[k], parts)
        if not np.isfinite(u) or abs(xv[0]) > DIVERGED_V:
            return k
        ua = stage_apply(sp, xv, play, weights, thresholds, u, k * dt)
        x_out[k] = y
        xt_out[k] = xt
        u_out[k] = u
        ua_out[k] = ua
        for j in range(parts.size):
            parts_out[j, k] = parts[j]
    return xd.size
