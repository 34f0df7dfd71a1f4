"""The fused closed loop: virtual stage + composite controller, compiled whole.

This is the product's inner loop.  It calls the same numba kernels as the
step objects (:class:`~piezoctl.controllers.composite.CompositeController`,
:class:`~piezoctl.models.stage.VirtualStage`): the laws ``composite_pure`` (under
``composite_law``/``composite_step``) and ``pid_law`` (under ``pid_step``), and the
stage's ``measure``/``stage_advance`` (under ``stage_measure``/``stage_apply_drift``),
so a simulation and a sample-by-sample session compute the same numbers (tests/test_closed_loop.py checks it bit for
bit, tests/test_kernel_reference.py against a plain-Python chain).  Compiling the
loop as a whole removes the Python call overhead: `make bench` measures under
0.1 µs a step for the loop, against 0.65 µs for one call of the step object alone.
"""

from __future__ import annotations

import numpy as np

from piezoctl.controllers.law import PARTS, S_K, S_XPREV, S_Z, composite_pure
from piezoctl.controllers.pid import pid_law
from piezoctl.controllers.protocol import KERNEL_COMPOSITE, KERNEL_PID  # noqa: F401  (kernel_id values)
from piezoctl.jit import njit
from piezoctl.models.stage import P_DT, drift_term, measure, stage_advance
from piezoctl.models.static import phase_lookup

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
    non-finite u or a position beyond :data:`DIVERGED_V`); the outputs from that
    sample on are then unspecified (``u_out`` and ``ua_out`` serve as scratch).
    """
    n = xd.size
    dt = sp[P_DT]
    # What depends on time alone is evaluated for every sample first (the same calls on the same values
    # as inside the step): the drift's sine and, for the composite law, the hysteresis table read.  The
    # per-sample chain below is then the one a sample truly needs: x -> y -> u -> Γ[u] -> x.  They are
    # kept in ua_out and u_out, whose sample k is written only after it was read at step k: no array to
    # allocate (a fresh one costs a page fault per 4 KiB on first touch).
    drift = ua_out
    for k in range(n):
        drift[k] = drift_term(sp, k * dt)
    pid = kernel_id == KERNEL_PID
    h1 = u_out
    if not pid:
        for k in range(n):
            h1[k] = phase_lookup(table, phase[k])
    six = parts_out.shape[0] >= len(PARTS)  # (6, K) as documented; never written out of bounds
    # The stage's [x, x'] and the composite law's state live in registers for the whole loop (see
    # composite_pure), written back at the end; the PID's state stays in its array.
    x, v = xv[0], xv[1]
    z, x_prev, kc = cs[S_Z], cs[S_XPREV], int(cs[S_K])
    done = n
    for k in range(n):
        y = measure(sp, x, noise[k])
        if pid:
            u, p0, p1, p2, p3, p4, p5 = pid_law(cp, cs, y, xd[k])
        else:
            u, p0, p1, p2, p3, p4, p5, z = composite_pure(cp, z, x_prev, kc, mem, h1[k], y, xd[k], dxd[k], ddxd[k])
            x_prev, kc = y, kc + 1
        if not np.isfinite(u) or abs(x) > DIVERGED_V:
            done = k
            break
        xt = x
        ua, x, v = stage_advance(sp, x, v, play, weights, thresholds, u, drift[k])
        x_out[k] = y
        xt_out[k] = xt
        u_out[k] = u
        ua_out[k] = ua
        if six:  # the parts in PARTS order: u1, u2, u3, d̂, f̂, r
            parts_out[0, k] = p0
            parts_out[1, k] = p1
            parts_out[2, k] = p2
            parts_out[3, k] = p3
            parts_out[4, k] = p4
            parts_out[5, k] = p5
    xv[0], xv[1] = x, v
    if not pid:
        cs[S_Z], cs[S_XPREV], cs[S_K] = z, x_prev, kc
    return done
