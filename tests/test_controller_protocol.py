"""Every controller is a :class:`~piezoctl.controllers.protocol.Controller`, and the loop's kernel ids are its ids."""

from __future__ import annotations

import numpy as np
import pytest

from piezoctl.config import gain_set
from piezoctl.controllers.composite import make_controller
from piezoctl.controllers.protocol import KERNEL_COMPOSITE, KERNEL_PID, Controller


@pytest.mark.parametrize("name", ["emk", "observer", "proposed", "pid"])
def test_every_controller_has_what_the_loops_use(paper_cfg, name):
    ctrl = make_controller(gain_set(paper_cfg, name), paper_cfg.model, paper_cfg.dt_s, 2 * np.pi / 10.0)
    assert isinstance(ctrl, Controller)
    for attr in Controller.__annotations__:
        assert hasattr(ctrl, attr), attr
    assert ctrl.kernel_id == (KERNEL_PID if name == "pid" else KERNEL_COMPOSITE)
    assert set(ctrl.part_names) <= {"u1", "u2", "u3", "d_hat", "f_hat", "r"}
    u0 = ctrl.step(0.1, 0.0, 0.0, 0.0, 0.0)
    ctrl.reset()
    assert ctrl.step(0.1, 0.0, 0.0, 0.0, 0.0) == u0  # reset() returns to sample 0


def test_the_fused_loop_switches_on_the_protocols_ids():
    from piezoctl.sim import loop

    assert (loop.KERNEL_COMPOSITE, loop.KERNEL_PID) == (KERNEL_COMPOSITE, KERNEL_PID)
    assert KERNEL_COMPOSITE != KERNEL_PID


def test_something_without_step_is_not_a_controller():
    class Half:
        def reset(self) -> None: ...

    assert not isinstance(Half(), Controller)
