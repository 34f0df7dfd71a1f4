"""Start-up costs only what a command uses: what gets imported, and the stand-ins that avoid imports.

No timing here (that is ``make bench``'s e2e section): these tests check
``sys.modules`` in fresh interpreters, and that each stand-in computes what
the library it replaces computes.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy.signal", "scipy.ndimage", "scipy.stats", "scipy.linalg", "matplotlib", "numba")


def _modules_after(code: str, **env_extra: str) -> dict:
    """Which of HEAVY a fresh interpreter has imported after running ``code``."""
    probe = code + f"\nimport sys, json\nprint(json.dumps({{m: m in sys.modules for m in {HEAVY!r}}}))"
    env = {**os.environ, "PYTHONPATH": str(ROOT), **env_extra}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_cli_imports_no_heavy_module():
    loaded = _modules_after("import piezoctl.cli")
    assert not any(loaded.values()), {m for m, v in loaded.items() if v}


def test_check_runs_without_numba_scipy_or_matplotlib():
    code = ("from typer.testing import CliRunner\nfrom piezoctl.cli import app\n"
            f"r = CliRunner().invoke(app, ['check', {str(ROOT / 'configs' / 'paper.yaml')!r}])\n"
            "assert r.exit_code == 0, r.output\nassert 'ok:' in r.output")
    loaded = _modules_after(code)
    assert not any(loaded.values()), {m for m, v in loaded.items() if v}


def test_a_simulation_through_the_jit_needs_no_scipy_signal_nor_matplotlib(tmp_path):
    code = ("from piezoctl.config import Config, default_gains\nfrom piezoctl.sim.tracking import run_tracking\n"
            "run_tracking(Config(gains=default_gains()), 'proposed', 30.0, None, duration_s=0.05)")
    loaded = _modules_after(code, PIEZOCTL_AOT="0")  # the compiled copy's case: tests/test_aot.py
    assert loaded["numba"]
    assert not (loaded["scipy.signal"] or loaded["scipy.ndimage"] or loaded["matplotlib"])


@pytest.mark.parametrize(("cutoff_hz", "dt_s"), [(200.0, 1e-4), (50.0, 1e-4), (1234.5, 1e-4), (3.0, 1e-3)])
def test_q_filter_taps_equal_scipy_firwin(cutoff_hz, dt_s):
    from scipy.signal import firwin

    from piezoctl.controllers.composite import q_filter_taps

    m = int(np.ceil(1.0 / (cutoff_hz * dt_s)))
    expected = firwin(2 * m + 1, cutoff_hz, window="hann", fs=1.0 / dt_s)
    np.testing.assert_allclose(q_filter_taps(cutoff_hz, dt_s), expected, rtol=0, atol=1e-15)


def test_closed_form_zoh_equals_scipy_expm():
    from scipy.linalg import expm

    from piezoctl.models.plant import state_matrix, zoh_discretize

    crit = 2.0 * np.sqrt(5.19e5)
    for a1 in (0.0, 1.0, 650.0, 1650.0, crit, crit * (1 + 1e-9), 1e4, 1e5):
        for a2 in (1e-3, 1.0, 5.19e5, 1e7, 1e9):
            for dt in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2):
                m = np.zeros((3, 3))
                m[:2, :2] = state_matrix(a1, a2)
                m[1, 2] = 1.0
                e = expm(m * dt)
                z = zoh_discretize(a1, a2, dt)
                scale_phi, scale_gamma = np.abs(e[:2, :2]).max(), np.abs(e[:2, 2]).max()
                assert np.abs(z.phi - e[:2, :2]).max() <= 1e-11 * scale_phi, (a1, a2, dt)
                assert np.abs(z.gamma - e[:2, 2]).max() <= 1e-11 * scale_gamma, (a1, a2, dt)


def test_python_kernel_computes_what_the_compiled_kernel_computes():
    from piezoctl.config import default_gains
    from piezoctl.config.schema import ModelParams
    from piezoctl.controllers.composite import make_controller
    from piezoctl.jit import python_kernel

    rng = np.random.default_rng(7)
    gains = default_gains()["proposed"]
    ctrl = make_controller(gains, ModelParams(), 1e-4, period_s=0.01)
    twin = python_kernel(ctrl.kernel)
    for _ in range(3):
        state = rng.normal(size=ctrl.state.shape)
        state[2] = 200.0  # past the first period: the learning memory is read
        mem = rng.normal(size=ctrl.memory.shape)
        args = rng.normal(size=5)
        s1, s2, m1, m2 = state.copy(), state.copy(), mem.copy(), mem.copy()
        p1, p2 = np.zeros(6), np.zeros(6)
        u1 = ctrl.kernel(ctrl.params, s1, m1, ctrl.table, *args, p1)
        u2 = twin(ctrl.params, s2, m2, ctrl.table, *args, p2)
        assert u1 == pytest.approx(u2, rel=1e-13, abs=1e-13)
        np.testing.assert_allclose(s1, s2, rtol=1e-13)
        np.testing.assert_allclose(m1, m2, rtol=1e-13)
        np.testing.assert_allclose(p1, p2, rtol=1e-13, atol=1e-13)


def test_kernels_become_numba_dispatchers_in_every_module_that_named_them():
    import piezoctl.sim.loop as loop
    from piezoctl.controllers import law
    from piezoctl.jit import LazyKernel
    from piezoctl.sim.warmup import kernels_loaded, prepare, warm

    warm(ahead=False)
    for value in (loop.composite_pure, law.composite_step, law.interpolated):
        assert not isinstance(value, LazyKernel)
        assert hasattr(value, "signatures")  # a numba dispatcher
    # the entry kernel stays lazy (so it can load its compiled copy), its JIT made and cached
    assert isinstance(loop.closed_loop, LazyKernel) and loop.closed_loop.jit.signatures
    prepare()
    assert kernels_loaded()


def test_small_compares_run_inline_large_sweeps_and_explicit_pools_do_not():
    from types import SimpleNamespace

    from piezoctl.batch.executors import estimated_compute_s, runs_inline

    spec = SimpleNamespace(duration_s=5.0, config=SimpleNamespace(dt_s=1e-4))  # a paper run: 50 000 samples
    nine, thousand = [spec] * 9, [spec] * 1000
    assert estimated_compute_s(thousand) == pytest.approx(1000 / 9 * estimated_compute_s(nine))
    assert runs_inline("processes", 0, nine)
    assert not runs_inline("processes", 0, thousand)
    assert not runs_inline("processes", 2, nine)  # --workers 2 is obeyed
    assert not runs_inline("local", 0, nine)
