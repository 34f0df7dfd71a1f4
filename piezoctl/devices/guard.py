"""The output guard: the one gate every value written to the amplifier passes.

Rules, applied in this order to each requested value ``u`` (V):

1. a non-finite ``u`` is refused: the guard keeps its last value and raises
   :class:`OutputFault`; the caller holds the output and shuts down;
2. ``u`` is clamped to the envelope ``[lo, hi]``;
3. the step from the last value let out is limited to ``±max_step_v``
   (the slew limit times ΔT), so ``|Δu| <= max_step_v`` always, ramps included.

Given the card's converter (:class:`DacCodes`: AO range and resolution), the
guard works in the code space the card receives: it returns the volts of a
code, the envelope is the codes whose volts lie inside ``[lo, hi]`` and the
step limit a whole number of codes whose volts step stays within
``max_step_v``.  The DAC's own rounding (``comedi_from_phys``) of a value the
guard let out gives that very code back, so what leaves the card obeys the
limits exactly (no half-code beyond the envelope or the slew limit).

The envelope must lie inside both the amplifier's input range and the card's
AO range, and the safe value inside the envelope; :func:`check_limits`
refuses anything else before any hardware is touched.

State and the write that follows: :meth:`OutputGuard.__call__` and each value
pulled from :meth:`OutputGuard.ramp` *commit* the value (``last_v``); write it
before asking for the next one, and restore ``last_v`` if the write failed.
:meth:`OutputGuard.propose` and :meth:`OutputGuard.commit` split the two for
callers that write between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezoctl.errors import LimitError, PiezoctlError

#: Relative margin kept below a limit when it is turned into whole codes (float round-off).
_MARGIN = 1e-9


class OutputFault(PiezoctlError, ArithmeticError):
    """The controller asked for a value the guard refuses (NaN, ±inf)."""


@dataclass(frozen=True)
class DacCodes:
    """The card's AO converter: range and largest code (``comedi_get_range``/``maxdata``).

    Attributes
    ----------
    lo_v, hi_v : float
        AO range, V (code 0 and code ``maxdata``).
    maxdata : int
        Largest code (2**bits - 1); 0 for an ideal converter (no rounding).
    """

    lo_v: float
    hi_v: float
    maxdata: int

    @classmethod
    def of_bits(cls, lo_v: float, hi_v: float, bits: int) -> DacCodes:
        """The converter of ``bits`` bits over ``lo_v..hi_v`` V (0 bits: ideal)."""
        return cls(float(lo_v), float(hi_v), (1 << int(bits)) - 1 if bits else 0)

    @property
    def lsb_v(self) -> float:
        """One code, V (0 for an ideal converter)."""
        return (self.hi_v - self.lo_v) / self.maxdata if self.maxdata else 0.0

    def volts(self, code: int) -> float:
        """``comedi_to_phys``: code → V."""
        return self.lo_v + (self.hi_v - self.lo_v) * code / self.maxdata

    def code(self, v: float) -> int:
        """``comedi_from_phys``: V → nearest code, clipped to 0..maxdata."""
        s = (v - self.lo_v) / (self.hi_v - self.lo_v) * self.maxdata
        if not s > 0.0:
            return 0
        if s > self.maxdata:
            return self.maxdata
        return int(math.floor(s + 0.5))

    def codes(self, v: np.ndarray) -> np.ndarray:
        """:meth:`code` of each element (finite ``v``), int64."""
        s = (np.asarray(v, dtype=float) - self.lo_v) / (self.hi_v - self.lo_v) * self.maxdata
        return np.clip(np.floor(s + 0.5), 0, self.maxdata).astype(np.int64)

    def volts_of(self, codes: np.ndarray) -> np.ndarray:
        """:meth:`volts` of each code, V."""
        return self.lo_v + (self.hi_v - self.lo_v) * np.asarray(codes, dtype=np.int64) / self.maxdata

    def inside(self, lo_v: float, hi_v: float) -> tuple[int, int]:
        """The lowest and highest code whose volts lie inside ``[lo_v, hi_v]``."""
        a = min(max(self.code(lo_v), 0), self.maxdata)
        while a < self.maxdata and self.volts(a) < lo_v:
            a += 1
        while a > 0 and self.volts(a - 1) >= lo_v:
            a -= 1
        b = min(max(self.code(hi_v), 0), self.maxdata)
        while b > 0 and self.volts(b) > hi_v:
            b -= 1
        while b < self.maxdata and self.volts(b + 1) <= hi_v:
            b += 1
        return a, b

    def steps_within(self, dv: float) -> int:
        """The most codes a step may span so that its volts stay <= ``dv``."""
        return int(math.floor(dv / self.lsb_v * (1.0 - _MARGIN)))


@dataclass(frozen=True)
class GuardLimits:
    """What the guard enforces.

    Attributes
    ----------
    lo_v, hi_v : float
        Envelope, V.
    max_step_v : float
        Largest |Δu| between two consecutive outputs, V.
    safe_v : float
        Safe output, V (inside the envelope).
    ramp_step_v : float
        Step of the start-up and shutdown ramps, V (<= ``max_step_v``).
    """

    lo_v: float
    hi_v: float
    max_step_v: float
    safe_v: float
    ramp_step_v: float


def check_limits(envelope_v, safe_v: float, slew_v_per_s: float, ramp_v_per_s: float, dt_s: float,
                 amplifier_input_v, ao_range_v, dac: DacCodes | None = None) -> GuardLimits:
    """Validate the output limits against each other and the chain's ranges.

    Parameters
    ----------
    envelope_v : (float, float)
        Guard envelope, V.
    safe_v : float
        Safe output, V.
    slew_v_per_s, ramp_v_per_s : float
        Slew limit and ramp rate, V/s.
    dt_s : float
        Sample period, s.
    amplifier_input_v, ao_range_v : (float, float)
        E-505 input range and the card's AO range, V.
    dac : DacCodes, optional
        The card's converter: refuse a slew or ramp step below one code.

    Returns
    -------
    GuardLimits

    Raises
    ------
    LimitError
        Limits out of order, an envelope outside a range, a safe value outside
        the envelope, a ramp faster than the slew limit or a step below one
        DAC code; one line per problem.
    """
    lo, hi = (float(v) for v in envelope_v)
    problems = []
    for name, (a, b) in (("envelope_v", (lo, hi)), ("amplifier_input_v", amplifier_input_v),
                         ("ao_range_v", ao_range_v)):
        if not (math.isfinite(a) and math.isfinite(b) and a < b):
            problems.append(f"device.{name} = [{a:g}, {b:g}] V out of order; allowed: lo < hi, both finite")
    if not problems:
        for name, (a, b) in (("E-505 input range", amplifier_input_v), ("card AO range", ao_range_v)):
            if lo < a or hi > b:
                problems.append(f"device.envelope_v = [{lo:.2f}, {hi:.2f}] V outside the {name} "
                                f"{a:.1f} V <= u <= {b:.1f} V")
        if not lo <= safe_v <= hi:
            problems.append(f"device.safe_v = {safe_v:.2f} V outside the envelope {lo:.2f} V <= u <= {hi:.2f} V")
    if not (slew_v_per_s > 0 and math.isfinite(slew_v_per_s)):
        problems.append(f"device.slew_v_per_s = {slew_v_per_s:g} V/s must be > 0 V/s and finite")
    elif not 0 < ramp_v_per_s <= slew_v_per_s:
        problems.append(f"device.ramp_v_per_s = {ramp_v_per_s:g} V/s outside 0 V/s < ramp_v_per_s <= "
                        f"{slew_v_per_s:g} V/s (slew_v_per_s)")
    elif dac is not None and dac.maxdata and dac.steps_within(ramp_v_per_s * dt_s) < 1:
        problems.append(f"device.ramp_v_per_s = {ramp_v_per_s:g} V/s moves less than one DAC code "
                        f"({dac.lsb_v:.3g} V) per sample of {dt_s:g} s; allowed: >= {dac.lsb_v / dt_s:.3g} V/s")
    if problems:
        raise LimitError("; ".join(problems))
    return GuardLimits(lo, hi, slew_v_per_s * dt_s, float(safe_v), ramp_v_per_s * dt_s)


class OutputGuard:
    """Clamp, slew-limit and sanity-check every output, in the card's code space.

    Parameters
    ----------
    limits : GuardLimits
    last_v : float, optional
        The value currently on the output, V; default the safe value.
    dac : DacCodes, optional
        The card's AO converter (from the device: ``device.ao_codes``).  Given,
        every value let out is the volts of a code inside the envelope and
        every step a whole number of codes within the slew limit; omitted (or
        ideal), values are continuous.

    Attributes
    ----------
    lo, hi : float
        Lowest and highest value let out, V (with a DAC: the envelope's inner codes).
    safe : float
        The safe value let out, V (with a DAC: the code nearest ``limits.safe_v``).
    last_v : float
        Last value let out, V.  Setting it (e.g. back after a failed write)
        snaps it to the nearest code inside the envelope.
    clamped : bool
        Whether the last request was cut by the envelope (u at a limit).

    Raises
    ------
    LimitError
        With a DAC: the envelope holds no code, or the slew or ramp step is below one code.
    """

    __slots__ = ("lo", "hi", "step", "safe", "ramp_step", "clamped", "limits", "dac",
                 "_v", "_c", "_lo_c", "_hi_c", "_step_c", "_ramp_c")

    def __init__(self, limits: GuardLimits, last_v: float | None = None, dac: DacCodes | None = None):
        self.limits = limits
        self.step, self.ramp_step = limits.max_step_v, limits.ramp_step_v
        self.dac = dac if dac is not None and dac.maxdata > 0 else None
        self._c = 0
        if self.dac is None:
            self.lo, self.hi, self.safe = limits.lo_v, limits.hi_v, limits.safe_v
        else:
            d = self.dac
            self._lo_c, self._hi_c = d.inside(limits.lo_v, limits.hi_v)
            self._step_c = d.steps_within(limits.max_step_v)
            self._ramp_c = min(d.steps_within(limits.ramp_step_v), self._step_c)
            if self._lo_c > self._hi_c or self._ramp_c < 1:
                raise LimitError(f"output limits finer than the DAC: envelope {limits.lo_v:g}..{limits.hi_v:g} V, "
                                 f"ramp step {limits.ramp_step_v:g} V, slew step {limits.max_step_v:g} V a sample; "
                                 f"one code is {d.lsb_v:.3g} V ({d.lo_v:g}..{d.hi_v:g} V, {d.maxdata + 1} codes)")
            self.lo, self.hi = d.volts(self._lo_c), d.volts(self._hi_c)
            self.safe = d.volts(self._snap(limits.safe_v))
        self.last_v = self.safe if last_v is None else float(last_v)
        self.clamped = False

    # -- state ----------------------------------------------------------------------

    def _snap(self, v: float) -> int:
        assert self.dac is not None
        return min(max(self.dac.code(v), self._lo_c), self._hi_c)

    @property
    def last_v(self) -> float:
        """Last value let out, V."""
        return self._v

    @last_v.setter
    def last_v(self, v: float) -> None:
        v = float(v)
        if not math.isfinite(v):
            v = self.safe
        if self.dac is None:
            self._v = min(max(v, self.lo), self.hi)
        else:
            self._c = self._snap(v)
            self._v = self.dac.volts(self._c)

    def commit(self, v: float) -> None:
        """Record that ``v`` (a value :meth:`propose` returned) is now on the output."""
        self.last_v = v

    # -- one value ------------------------------------------------------------------

    def propose(self, u: float) -> float:
        """The value :meth:`__call__` would let out for ``u``, without committing it (V).

        Raises
        ------
        OutputFault
            ``u`` is not finite.
        """
        if not math.isfinite(u):
            raise OutputFault(f"controller output u = {u} V is not finite; held {self._v:.3f} V")
        if self.dac is None:
            v = self.hi if u > self.hi else self.lo if u < self.lo else u
            last = self._v
            return last + self.step if v > last + self.step else last - self.step if v < last - self.step else v
        c = min(max(self.dac.code(u), self._lo_c), self._hi_c)
        last_c, s = self._c, self._step_c
        c = last_c + s if c > last_c + s else last_c - s if c < last_c - s else c
        return self.dac.volts(c)

    def __call__(self, u: float) -> float:
        """Let out the request ``u`` (V): the value to write, committed as ``last_v``.

        Raises
        ------
        OutputFault
            ``u`` is not finite; ``last_v`` is unchanged (hold it).
        """
        v = self.propose(u)
        self.clamped = u > self.hi or u < self.lo
        self.last_v = v
        return v

    # -- ramps and whole sequences ----------------------------------------------------

    def ramp(self, target_v: float):
        """Yield the outputs of a ramp from ``last_v`` to ``target_v`` (inside the envelope).

        Each step is at most ``ramp_step_v`` (whole codes with a DAC); each
        value is committed as it is yielded, so write it before pulling the
        next (and restore ``last_v`` if the write failed).  The last value
        yielded is the target (its code).

        Raises
        ------
        OutputFault
            ``target_v`` is not finite (nothing is let out).
        """
        if not math.isfinite(target_v):
            raise OutputFault(f"ramp target {target_v} V is not finite; held {self._v:.3f} V")
        self.clamped = False
        if self.dac is None:
            target = min(max(float(target_v), self.lo), self.hi)
            while self._v != target:
                d = target - self._v
                self._v = target if abs(d) <= self.ramp_step else self._v + math.copysign(self.ramp_step, d)
                yield self._v
            return
        tc, r = self._snap(float(target_v)), self._ramp_c
        while self._c != tc:
            d = tc - self._c
            self._c = tc if abs(d) <= r else self._c + (r if d > 0 else -r)
            self._v = self.dac.volts(self._c)
            yield self._v

    def ramp_samples(self, target_v: float) -> int:
        """Number of samples :meth:`ramp` takes to reach ``target_v``."""
        if self.dac is None:
            target = min(max(float(target_v), self.lo), self.hi)
            return int(math.ceil(abs(target - self._v) / self.ramp_step))
        return -(-abs(self._snap(float(target_v)) - self._c) // self._ramp_c)

    def ramp_values(self, target_v: float) -> np.ndarray:
        """The whole ramp of :meth:`ramp` as an array, committed (for a device that plays a sequence), V."""
        return np.fromiter(self.ramp(target_v), dtype=float)

    def apply(self, u_v: np.ndarray) -> np.ndarray:
        """:meth:`__call__` of each element in turn, vectorised; commits the last value.

        Parameters
        ----------
        u_v : ndarray, shape (K,)
            Requests, V.

        Returns
        -------
        ndarray, shape (K,)
            The values let out, V, exactly those of K calls of :meth:`__call__`.

        Raises
        ------
        OutputFault
            A request is not finite (nothing is committed).
        """
        u = np.asarray(u_v, dtype=float).ravel()
        bad = np.flatnonzero(~np.isfinite(u))
        if bad.size:
            raise OutputFault(f"requested u = {u[bad[0]]} V at sample {bad[0]} is not finite; held {self._v:.3f} V")
        if u.size == 0:
            return u.copy()
        if self.dac is None:
            want, last, step = np.clip(u, self.lo, self.hi), self._v, self.step
        else:
            want, last, step = np.clip(self.dac.codes(u), self._lo_c, self._hi_c), self._c, self._step_c
        jumps = np.abs(np.diff(want, prepend=last))
        if jumps.max() > step:  # the slew limit acts: it is sequential
            want = want.copy()
            for k in range(want.size):
                if want[k] > last + step:
                    want[k] = last + step
                elif want[k] < last - step:
                    want[k] = last - step
                last = want[k]
        if self.dac is None:
            out = want.astype(float)
            self._v = float(out[-1])
        else:
            out = self.dac.volts_of(want)
            self._c = int(want[-1])
            self._v = self.dac.volts(self._c)
        self.clamped = bool(u[-1] > self.hi or u[-1] < self.lo)
        return out
