"""The operator's live view of a running session, drawn by the supervisor (never the loop).

:func:`snapshot` computes what is shown from the shared ring and the control
block; :class:`LiveView` draws it: a rich panel on a terminal at most 10
times a second, or a plain log line a second when stdout is not a terminal.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from piezoctl.io.stream import H_N
from piezoctl.session.control import C_MISSED, C_OVERRUNS, PHASE_LOOP, PHASE_RAMP_IN, PHASE_RAMP_OUT
from piezoctl.units import UM_PER_V

_PHASES = {PHASE_RAMP_IN: "ramp in", PHASE_LOOP: "tracking", PHASE_RAMP_OUT: "ramp out"}


@dataclass(frozen=True)
class Snapshot:
    """The session now (µm, V, s).

    Attributes
    ----------
    phase : str
    elapsed_s, remaining_s : float
        Loop time done and to go, s.
    mae_um, max_abs_e_um : float
        Over the last reference period, µm (NaN before the loop).
    u_lo_v, u_hi_v : float
        Range of the output over the last period, V.
    envelope_v : tuple of float
    lateness_p99_ms : float
        Over the last period, ms.
    missed, overruns : int
    missed_budget : int
        Missed outputs the policy allows over the session.
    max_stall_ms : float
        The policy's stall limit, ms.
    """

    phase: str
    elapsed_s: float
    remaining_s: float
    mae_um: float
    max_abs_e_um: float
    u_lo_v: float
    u_hi_v: float
    envelope_v: tuple
    lateness_p99_ms: float
    missed: int
    overruns: int
    missed_budget: int
    max_stall_ms: float


def snapshot(rec, s) -> Snapshot:
    """What the live view shows, from a session's recorder and plan."""
    dt, n_total = s.cfg.dt_s, s.plan.x_d.size
    n = int(rec.ring.header[H_N])
    m = min(n, max(1, int(round(s.ref.period_s / dt))), rec.ring.capacity // 2)
    col = rec.col
    nan = math.nan
    mae = mx = lo = hi = p99 = nan
    if m > 0 and n > 0:
        rows = rec.ring.rows(n - m, n)
        e = np.abs(rows[:, col["x"]] - rows[:, col["x_d"]]) * UM_PER_V
        u = rows[:, col["u_out"]]
        mae, mx, lo, hi = float(e.mean()), float(e.max()), float(u.min()), float(u.max())
        p99 = float(np.percentile(rows[:, col["lateness"]], 99)) * 1e3
    pol = s.plan.policy
    budget = int(math.floor(pol.max_missed_fraction * n_total + 1e-9))
    return Snapshot(_PHASES.get(rec.ctl.phase, "starting"), n * dt, (n_total - n) * dt, mae, mx, lo, hi,
                    (s.limits.lo_v, s.limits.hi_v), p99, int(rec.ctl.slots[C_MISSED]),
                    int(rec.ctl.slots[C_OVERRUNS]), budget, pol.max_stall_ms)


def plain_line(sn: Snapshot) -> str:
    """One log line."""
    return (f"live: {sn.phase}, {sn.elapsed_s:.1f} s done, {sn.remaining_s:.1f} s to go; last period MAE "
            f"{sn.mae_um:.4f} µm, max |e| {sn.max_abs_e_um:.3f} µm; u {sn.u_lo_v:.2f}..{sn.u_hi_v:.2f} V "
            f"(envelope {sn.envelope_v[0]:.2f}..{sn.envelope_v[1]:.2f} V); lateness p99 {sn.lateness_p99_ms:.3f} ms "
            f"(stall limit {sn.max_stall_ms:g} ms); missed outputs {sn.missed} of {sn.missed_budget} allowed; "
            f"overruns {sn.overruns}")


def _table(sn: Snapshot):
    from rich.table import Table

    t = Table(title="piezoctl track", show_header=False, expand=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("phase", sn.phase)
    t.add_row("time", f"{sn.elapsed_s:.2f} s done, {sn.remaining_s:.2f} s to go")
    t.add_row("last period", f"MAE {sn.mae_um:.4f} µm, max |e| {sn.max_abs_e_um:.3f} µm")
    t.add_row("u", f"{sn.u_lo_v:.2f} .. {sn.u_hi_v:.2f} V within {sn.envelope_v[0]:.2f} .. {sn.envelope_v[1]:.2f} V")
    stall_margin = sn.max_stall_ms - sn.lateness_p99_ms
    t.add_row("lateness p99", f"{sn.lateness_p99_ms:.3f} ms (limit {sn.max_stall_ms:g} ms, "
                              f"margin {stall_margin:.3f} ms)")
    t.add_row("missed outputs", f"{sn.missed} (budget {sn.missed_budget}, margin {sn.missed_budget - sn.missed})")
    t.add_row("overruns", str(sn.overruns))
    return t


class LiveView:
    """Draws :class:`Snapshot` s: a rich panel on a terminal, plain lines elsewhere.

    Parameters
    ----------
    tty : bool, optional
        Default: whether stdout is a terminal.
    echo : callable
        Prints the plain lines.
    """

    def __init__(self, tty: bool | None = None, echo=print):
        self.tty = sys.stdout.isatty() if tty is None else tty
        self.echo = echo
        self.period_s = 0.1 if self.tty else 1.0  # at most 10 updates a second
        self._live: Any = None

    def update(self, rec, s) -> None:
        """Draw the session now."""
        sn = snapshot(rec, s)
        if sn.phase == "starting":
            return
        if not self.tty:
            self.echo(plain_line(sn))
            return
        if self._live is None:
            from rich.live import Live

            self._live = Live(_table(sn), auto_refresh=False, transient=False)
            self._live.start()
        else:
            self._live.update(_table(sn), refresh=True)

    def close(self) -> None:
        """Stop drawing."""
        if self._live is not None:
            self._live.stop()
            self._live = None
