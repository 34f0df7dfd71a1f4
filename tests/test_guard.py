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


# -- in the code space the card receives (issue 15, item 3) ------------------------------------

from piezoctl.devices.guard import DacCodes  # noqa: E402
from piezoctl.devices.mock import from_phys, to_phys  # noqa: E402  (the mock card's own conversions)

PCI1716 = DacCodes.of_bits(-10.0, 10.0, 16)


def on_card(v: float, dac: DacCodes = PCI1716) -> float:
    """What leaves the card for the value ``v``: comedi_from_phys, then comedi_to_phys (the mock's code)."""
    return to_phys(from_phys(v, dac.lo_v, dac.hi_v, dac.maxdata), dac.lo_v, dac.hi_v, dac.maxdata)


def test_envelope_limit_holds_after_the_dacs_rounding():
    # -0.6 V lies between two codes: the nearest is -0.600137 V, outside; the guard lets out the inner one.
    assert on_card(-0.6) < -0.6
    g = OutputGuard(check_limits((-0.6, 6.0), 0.0, 1e4, 100.0, 1e-4, (-2.0, 12.0), (-10.0, 10.0)), dac=PCI1716)
    for _ in range(10):
        v = g(-5.0)
    assert v == on_card(v) and -0.6 <= v < -0.6 + PCI1716.lsb_v and g.clamped
    for _ in range(10):
        v = g(50.0)
    assert v == on_card(v) and 6.0 - PCI1716.lsb_v < v <= 6.0


def test_slew_limit_holds_after_the_dacs_rounding():
    # Without the codes, the guard lets out 0.00008 -> 1.00008 V, which the card rounds to a 1.000076 V step.
    assert on_card(1.00008) - on_card(0.00008) > 1.00007
    g = OutputGuard(check_limits((-2.0, 10.0), 0.00008, 1e4, 100.0, 1e-4, (-2.0, 12.0), (-10.0, 10.0)),
                    last_v=0.00008, dac=PCI1716)
    last = on_card(g.last_v)
    for u in (1.00008, 5.0, -5.0, 9.0, -2.0, 3.3):
        v = on_card(g(u))
        assert abs(v - last) <= 1.0
        last = v


def test_safe_value_is_the_nearest_code_inside_the_envelope():
    g = OutputGuard(check_limits((-1.0, 6.0), 5.0, 1e4, 100.0, 1e-4, (-2.0, 12.0), (-10.0, 10.0)), dac=PCI1716)
    assert g.safe == on_card(5.0) and abs(g.safe - 5.0) <= PCI1716.lsb_v / 2 and g.last_v == g.safe


def test_a_ramp_below_one_code_a_sample_is_refused():
    coarse = DacCodes.of_bits(-10.0, 10.0, 8)  # 78 mV a code
    with pytest.raises(LimitError, match="less than one DAC code"):
        check_limits((-2.0, 10.0), 0.0, 1e4, 100.0, 1e-4, (-2.0, 12.0), (-10.0, 10.0), dac=coarse)


@st.composite
def chains(draw):
    """A converter, limits inside its range, and a start value."""
    bits = draw(st.integers(8, 16))
    lo_r, hi_r = draw(st.sampled_from([(-10.0, 10.0), (0.0, 10.0), (-5.0, 5.0)]))
    dac = DacCodes.of_bits(lo_r, hi_r, bits)
    a = draw(st.floats(lo_r, hi_r - 1.0))
    b = draw(st.floats(a + 0.5, hi_r))
    safe = draw(st.floats(a, b))
    step = draw(st.floats(4 * dac.lsb_v, 3.0))
    ramp = draw(st.floats(2 * dac.lsb_v, step))
    lim = check_limits((a, b), safe, step / 1e-4, ramp / 1e-4, 1e-4, (lo_r, hi_r), (lo_r, hi_r), dac=dac)
    return dac, lim, draw(st.floats(a, b))


@settings(max_examples=300, deadline=None)
@given(chains(), st.lists(anything, min_size=1, max_size=100))
def test_what_leaves_the_card_obeys_every_limit(chain, requests):
    dac, lim, start = chain
    g = OutputGuard(lim, last_v=start, dac=dac)
    last = on_card(g.last_v, dac)
    assert last == g.last_v
    for u in requests:
        try:
            v = g(u)
        except OutputFault:
            assert not math.isfinite(u)
            continue
        card = on_card(v, dac)
        assert card == v  # the card's rounding gives the guard's code back
        assert lim.lo_v <= card <= lim.hi_v and abs(card - last) <= lim.max_step_v
        last = card
    for v in g.ramp(lim.safe_v):
        card = on_card(v, dac)
        assert card == v and lim.lo_v <= card <= lim.hi_v and abs(card - last) <= lim.ramp_step_v
        last = card
    assert g.last_v == g.safe and abs(g.safe - lim.safe_v) <= dac.lsb_v  # the nearest code inside


@settings(max_examples=200, deadline=None)
@given(chains(), st.lists(st.floats(-20.0, 20.0), min_size=1, max_size=300), st.booleans())
def test_vectorised_guard_equals_the_sample_by_sample_one(chain, requests, with_dac):
    dac, lim, start = chain
    one, many = (OutputGuard(lim, last_v=start, dac=dac if with_dac else None) for _ in range(2))
    expect = [one(u) for u in requests]
    got = many.apply(requests)
    assert got.tolist() == expect and many.last_v == one.last_v


def test_propose_does_not_commit_and_commit_follows_the_write():
    g = OutputGuard(LIM, last_v=0.0)
    assert g.propose(5.0) == 1.0 and g.last_v == 0.0
    g.commit(1.0)
    assert g.propose(5.0) == 2.0


def test_vectorised_guard_refuses_non_finite_and_commits_nothing():
    g = OutputGuard(LIM, last_v=2.0)
    with pytest.raises(OutputFault, match="sample 2"):
        g.apply([1.0, 2.0, float("inf")])
    assert g.last_v == 2.0


def test_a_ramp_to_a_non_finite_target_is_refused():
    g = OutputGuard(LIM, last_v=2.0, dac=PCI1716)
    with pytest.raises(OutputFault, match="ramp target nan V is not finite"):
        next(g.ramp(float("nan")))
    assert g.last_v == OutputGuard(LIM, last_v=2.0, dac=PCI1716).last_v
