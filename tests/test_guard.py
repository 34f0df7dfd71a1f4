"""The output guard: envelope, slew limit, non-finite refusal, limit validation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezoctl.devices.guard import GuardLimits, OutputFault, OutputGuard, check_limits
from piezoctl.errors import LimitError

LIM = GuardLimits(lo_v=-2.0, hi_v=10.0, max_step_v=1.0, safe_v=0.0, ramp_step_v=0.01)
anything = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e6, 1e6))


@settings(max_examples=300, deadline=None)
@given(st.lists(anything, min_size=1, max_size=200), st.floats(-2.0, 10.0))
def test_guard_never_lets_out_beyond_envelope_or_slew(requests, start):
    g = OutputGuard(LIM, last_v=start)
    last = g.last_v
    for u in requests:
        try:
            v = g(u)
        except OutputFault:
            assert not math.isfinite(u) and g.last_v == last  # held
            continue
        assert LIM.lo_v <= v <= LIM.hi_v
        assert abs(v - last) <= LIM.max_step_v + 1e-12
        last = v
    ramp = list(g.ramp(LIM.safe_v))
    for v in ramp:
        assert abs(v - last) <= LIM.ramp_step_v + 1e-12 and LIM.lo_v <= v <= LIM.hi_v
        last = v
    assert g.last_v == LIM.safe_v


def test_non_finite_is_refused_and_held():
    g = OutputGuard(LIM, last_v=3.0)
    with pytest.raises(OutputFault, match="not finite"):
        g(float("nan"))
    assert g.last_v == 3.0


def test_clamped_flag_and_ramp_length():
    g = OutputGuard(LIM, last_v=9.5)
    assert g(50.0) == 10.0 and g.clamped
    assert g.ramp_samples(0.0) == 1000 and len(list(g.ramp(0.0))) in (1000, 1001)  # float steps


@pytest.mark.parametrize("env, safe, slew, ramp, match", [
    ((-3.0, 10.0), 0.0, 1e4, 100.0, "E-505 input range"),
    ((-2.0, 11.0), 0.0, 1e4, 100.0, "card AO range"),
    ((-2.0, 10.0), 10.5, 1e4, 100.0, "safe_v = 10.50 V outside the envelope"),
    ((-2.0, 10.0), 0.0, 100.0, 1e3, "ramp_v_per_s"),
    ((5.0, 1.0), 0.0, 1e4, 100.0, "out of order"),
])
def test_limits_refused(env, safe, slew, ramp, match):
    with pytest.raises(LimitError, match=match):
        check_limits(env, safe, slew, ramp, 1e-4, (-2.0, 12.0), (-10.0, 10.0))
