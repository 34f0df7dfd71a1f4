"""Play-operator hysteresis: hand-computed values and the designed loop."""

from __future__ import annotations

import numpy as np
import pytest

from piezoctl.errors import ConfigError
from piezoctl.experiment.calibrate import loop_width
from piezoctl.models.hysteresis import PlayHysteresis, design_play_hysteresis, loop_width_fraction


def test_play_operator_by_hand():
    # Threshold 1 V, pure play (no linear term), starting demagnetised at 0.
    op = PlayHysteresis(0.0, np.array([1.0]), np.array([1.0]))
    u = np.array([0.0, 2.0, 1.5, -1.0, 0.0, 3.0, 2.5])
    # y = max(u - r, min(u + r, y_prev)): 0, 1, 1, 0, 0, 2, 2
    np.testing.assert_allclose(op.apply(u), [0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 2.0])


def test_weighted_sum_with_linear_term():
    op = PlayHysteresis(0.5, np.array([0.25, 0.25]), np.array([0.5, 1.0]))
    u = np.array([2.0, 0.0])
    # u=2: plays 1.5 and 1.0 -> 1 + 0.375 + 0.25; u=0: plays 0.5 and 1.0 -> 0 + 0.125 + 0.25
    np.testing.assert_allclose(op.apply(u), [1.625, 0.375])


def test_design_has_requested_width_and_unit_large_signal_gain():
    a = 4.2
    op = design_play_hysteresis(a, 0.13, 12, 0.9)
    assert loop_width_fraction(op.w0, op.weights, op.thresholds_v, a) == pytest.approx(0.13, abs=1e-12)
    # Simulated: a periodic input of half-span a, second period (first is the virgin curve).
    th = np.linspace(0, 4 * np.pi, 40001)
    u = 3.0 + a * np.sin(th)
    y = op.apply(u)[20000:]
    assert (y.max() - y.min()) == pytest.approx(2 * a, rel=1e-4)  # |Aout/Ain| = 1
    assert loop_width(u[20000:], y) == pytest.approx(0.13, abs=2e-3)


def test_memory_survives_sensor_noise():
    # A rate-independent play operator ignores dither smaller than its thresholds:
    # after a turning point, 1 mV of noise leaves the branch where it was.
    op = design_play_hysteresis(4.2, 0.13, 12, 0.9)
    state = np.zeros(op.n)
    op.apply(np.linspace(0.0, 8.4, 1000), state)  # up to the top
    op.apply(np.linspace(8.4, 4.2, 1000), state)  # back to the middle
    before = op.apply(np.array([4.2]), state.copy())[0]
    noise = 4.2 + np.random.default_rng(0).normal(0, 1e-3, 100000)
    after = op.apply(np.append(noise, 4.2), state)[-1]
    assert after == pytest.approx(before, abs=2e-3)


def test_unreachable_width_is_refused():
    with pytest.raises(ConfigError, match="loop_width_frac"):
        design_play_hysteresis(4.2, 0.49, 2, 0.1)
