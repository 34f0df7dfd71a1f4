"""The discrete composite control law of eq (17)-(23), (34)-(35) as one kernel.

The paper's three controllers are nested special cases of eq (17):

* observer-based (eq 62) is the proposed law with the learning term off
  (kq = 0);
* EMK (eq 61) is the observer-based law with the observer off (k1 = 0, so
  d̂ ≡ 0).

So one numba kernel, :func:`composite_step`, implements all three and is
shared by the step objects (hardware sessions, tests) and the fused
simulation loop.

Discretisation choices (eq 9 is a forward difference, which a causal
controller cannot evaluate on measured signals):

* δx_k = (x_k - x_{k-1}) / ΔT, a backward difference, with δx_0 = 0;
* δx_d, δ²x_d are the reference's analytic derivatives;
* r_k = δx_k - δx_d,k + α (x_k - x_d,k)  (eq 14);
* observer: d̂_k = z_k + k1 r_k, z_{k+1} = z_k + ΔT k1 [ ... - b u_k - d̂_k ]
  (eq 22-23, forward Euler of δz);
* learning (eq 34-35): f̂_k = Sat_ρ(f̂(t_k - T)) - κ_p r_k with κ_p = kp·ΔT
  (``continuous``, default) or κ_p = kp (``literal``), and f̂_k = -κ_p (t_k/T) r_k
  during the first period.  The memory delays by exactly one reference period
  T = N ΔT with N non-integer, by linear interpolation between the two stored
  samples around t_k - T.
* optional Q-filter (not in the paper): the delayed memory passes a symmetric
  FIR, ``Q[f̂](t_k - T) = Σ_j q_j f̂(t_k - T + j ΔT)``, j = -m..m.  It is
  zero-phase because the whole previous period is stored: the taps with j > 0
  reach samples after t_k - T, which are still in the past.
"""

from __future__ import annotations

import numpy as np

from piezoctl.jit import njit
from piezoctl.models.static import phase_lookup

# Parameter vector layout: scalars, then the 2m+1 Q-filter taps (m = p[C_QM]).
C_A1, C_A2, C_B, C_ALPHA, C_LAM, C_K1, C_KQ, C_KP, C_RHO, C_DT, C_N, C_KAPPA, C_QM = range(13)
N_CTRL_PARAMS = 13
# State vector layout.
S_XPREV, S_Z, S_K = range(3)
N_CTRL_STATE = 3
# Parts written by each step, in this order.
PARTS = ("u1", "u2", "u3", "d_hat", "f_hat", "r")
I_U1, I_U2, I_U3, I_DHAT, I_FHAT, I_R = range(6)


def memory_length(period_samples: float, q_half_width: int = 0) -> int:
    """Ring-buffer length: one period, the Q-filter's reach back and the interpolation neighbour."""
    return int(np.floor(period_samples)) + q_half_width + 3 if period_samples > 0 else 1


@njit(cache=True, inline="always")
def ring_index(i, m):
    """``i % m`` (Python's sign rule, m > 0) without a division when -m <= i < 2m.

    The per-sample indices of the ring buffer are nearly always in that range;
    an integer division costs more than the rest of the index arithmetic.
    """
    if i >= m:
        i -= m
        if i >= m:
            i %= m
    elif i < 0:
        i += m
        if i < 0:
            i %= m
    return i


@njit(cache=True, inline="always")
def interpolated(mem, slot, frac):
    """``(1 - frac) mem[slot] + frac mem[slot + 1]``, the second index wrapped around the ring."""
    nxt = slot + 1
    if nxt == mem.size:
        nxt = 0
    return (1.0 - frac) * mem[slot] + frac * mem[nxt]


@njit(cache=True, inline="always")
def composite_step(p, s, mem, table, x, xd, dxd, ddxd, phase, parts):
    """One sample of the composite law; returns u (amplifier-input V).

    Parameters
    ----------
    p : ndarray, shape (N_CTRL_PARAMS + 2m + 1,)
        Model, gains, ΔT, period in samples N (0: no learning), κ = Ain/Aout,
        the Q-filter half-width m (0: no filter) and its taps.
    s : ndarray, shape (N_CTRL_STATE,)
        State: previous x (V), observer z (V/s^2), sample index k.  Updated.
    mem : ndarray, shape (L,)
        Ring buffer of f̂ (sensor V/s), L = :func:`memory_length`.  Updated.
    table : ndarray, shape (M,)
        h1 over one period of the phase, sensor V.
    x : float
        Measured position, sensor V.
    xd, dxd, ddxd : float
        Reference position (V), velocity (V/s), acceleration (V/s^2).
    phase : float
        Reference phase ω t_k, rad.
    parts : ndarray, shape (6,)
        Receives u1, u2, u3 (V), d̂ (V/s^2), f̂ (V/s), r (V/s).
    """
    u, parts[I_U1], parts[I_U2], parts[I_U3], parts[I_DHAT], parts[I_FHAT], parts[I_R] = composite_law(
        p, s, mem, phase_lookup(table, phase), x, xd, dxd, ddxd)
    return u


@njit(cache=True, inline="always")
def composite_law(p, s, mem, h1, x, xd, dxd, ddxd):
    """:func:`composite_step` with the phase table already read: ``h1 = H(x, t_k, ω)`` (eq 6), sensor V.

    Returns ``(u, u1, u2, u3, d̂, f̂, r)`` (the parts in :data:`PARTS` order after u).
    The table read depends on the reference alone, so the fused loop does all of
    them in a pass of its own before the samples (same values, same order of
    operations), which leaves the per-sample chain shorter; the parts come back
    as values, not through an array argument (an array handed to an inlined
    kernel costs a reference-count increment and decrement, atomic, every sample).
    The state ``s`` is read and written here; the law itself is :func:`composite_pure`.
    """
    k = int(s[S_K])
    u, u1, u2, u3, d_hat, f_hat, r, z = composite_pure(p, s[S_Z], s[S_XPREV], k, mem, h1, x, xd, dxd, ddxd)
    s[S_Z] = z
    s[S_XPREV] = x
    s[S_K] = k + 1
    return u, u1, u2, u3, d_hat, f_hat, r


@njit(cache=True, inline="always")
def composite_pure(p, z, x_prev, k, mem, h1, x, xd, dxd, ddxd):
    """One sample of the law with its state as values: ``(u, u1, u2, u3, d̂, f̂, r, z_next)``.

    ``z`` is the observer state (V/s^2), ``x_prev`` the previous reading (V)
    and ``k`` the sample index; the next state is ``(z_next, x, k + 1)``.  Only
    the learning memory ``mem`` is an array (its slot one period back is read,
    this sample's written).  The fused loop keeps the state in registers: held
    in an array, every sample stored it and loaded it back on the loop's
    critical path (the arrays may alias as far as the compiler knows), ~7 %
    of a 5-s run.
    """
    a1, a2, b = p[C_A1], p[C_A2], p[C_B]
    alpha, lam, k1, kq, kp = p[C_ALPHA], p[C_LAM], p[C_K1], p[C_KQ], p[C_KP]
    dt, nper, kappa = p[C_DT], p[C_N], p[C_KAPPA]
    dx = 0.0 if k == 0 else (x - x_prev) / dt  # eq 9's δx, as a backward difference (causal)
    e = x - xd  # eq 10
    r = dx - dxd + alpha * e  # eq 14 with eq 11: r = δe + α e
    d_hat = z + k1 * r  # eq 22
    # The model-based terms shared by eq 17, 19 and 23: a1 δx + a2 x - α δx + α δx_d + δ²x_d.
    base = a1 * dx + a2 * x - alpha * dx + alpha * dxd + ddxd
    h_ff = b * kappa * h1  # eq 7: h = b |Ain|/|Aout| H(x, t_k, ω), H of eq 6

    f_hat = 0.0
    if nper > 0.0:  # the learning law of eq 34 (proposed only)
        m = mem.size
        if k <= nper:
            f_hat = -kp * (k / nper) * r  # eq 34, first case: t_k <= NΔT
            slot = ring_index(k, m)
        else:
            qm = int(p[C_QM])
            pos = k - nper  # t_k - NΔT in samples
            i0 = int(np.floor(pos))
            s0 = ring_index(i0, m)  # the one modulo of the step; the other slots are offsets from it
            if qm == 0:
                f_del = interpolated(mem, s0, pos - i0)  # f̂(x, t_k - NΔT)
            else:  # Q[f̂](t_k - NΔT): the optional zero-phase Q-filter (not in the paper); taps before
                # sample 0 land on slots never written, which read 0 (the ring is longer than the reach back)
                f_del = 0.0
                for j in range(-qm, qm + 1):
                    pj = pos + j
                    ij = int(np.floor(pj))
                    f_del += p[N_CTRL_PARAMS + qm + j] * interpolated(mem, ring_index(s0 + (ij - i0), m), pj - ij)
            rho = p[C_RHO]
            if f_del > rho:  # eq 35: Sat_ρ
                f_del = rho
            elif f_del < -rho:
                f_del = -rho
            f_hat = f_del - kp * r  # eq 34, second case: t_k > NΔT
            slot = ring_index(s0 + (k - i0), m)  # k mod m, from i0's slot
        mem[slot] = f_hat

    u1 = (base - d_hat - lam * r) / b  # eq 19
    u2 = -h_ff / b  # eq 20: -|Ain|/|Aout| H
    u3 = kq * f_hat / b  # eq 21
    u = u1 + u2 + u3  # eq 18 (= eq 17)
    z += dt * k1 * (base - h_ff - b * u - d_hat)  # eq 23: z_{k+1} = z_k + ΔT δz_k (forward Euler)
    return u, u1, u2, u3, d_hat, f_hat, r, z
