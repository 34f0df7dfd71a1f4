"""The ahead-of-time compiled entry kernels compute what numba's JIT computes, and never go stale.

Independent truth here is numba's JIT of the same source (itself checked
against the paper elsewhere): a compiled copy must give bit-identical traces.
The fingerprint tests edit a copy of a kernel and check that the name its
module would be loaded under changes, so an edited kernel can never load an
old module.
"""

import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from piezoctl import jit
from piezoctl.config import load_config
from piezoctl.jit import aot

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built():
    """Both entry kernels built (``make install`` has usually built them already: then a lookup)."""
    from piezoctl.models import stage
    from piezoctl.sim import loop

    kernels = (loop.closed_loop, stage.run_open_loop)
    for k in kernels:
        k.build_ahead()
    return kernels


def _fresh(kernel):
    """A compiled copy loaded straight from its module (not whatever this process resolved)."""
    fn = aot.load(kernel.py_func, kernel.aot_signature)
    assert fn is not None, "the compiled copy did not load"
    return fn


@pytest.mark.parametrize(("config", "controller", "omega"), [
    ("paper.yaml", "proposed", 30.0), ("paper.yaml", "emk", 50.0), ("paper.yaml", "observer", 10.0),
    ("raster-triangle.yaml", "proposed", None), ("paper-section5.yaml", "pid", 30.0),
])
def test_compiled_fused_loop_gives_the_jit_traces_bit_for_bit(built, monkeypatch, config, controller, omega):
    from piezoctl.sim import tracking

    cfg = load_config(ROOT / "configs" / config)  # pid: its default gain set (IMC rule)
    w = cfg.reference.omega_rad_s[0] if omega is None else omega
    compiled = _fresh(built[0])
    with jit.jit_only():
        by_jit = tracking.run_tracking(cfg, controller, w, None, duration_s=0.3)
    calls = []

    def spy(*args):
        calls.append(1)
        return compiled(*args)

    monkeypatch.setattr(tracking, "closed_loop", spy)
    by_aot = tracking.run_tracking(cfg, controller, w, None, duration_s=0.3)
    assert calls == [1]
    assert by_jit.traces.keys() == by_aot.traces.keys()
    for name, trace in by_jit.traces.items():
        np.testing.assert_array_equal(by_aot.traces[name], trace, err_msg=name)


def test_compiled_open_loop_drive_gives_the_jit_readings_bit_for_bit(built, paper_cfg):
    from piezoctl.models.stage import VirtualStage, build_stage_physics

    def drive(fn):
        stage = VirtualStage(build_stage_physics(paper_cfg.stage, paper_cfg.dt_s), seed=7)
        h = stage.physics.hysteresis
        t = np.arange(20_000) * paper_cfg.dt_s
        u_cmd = 5.0 + 4.0 * np.sin(2 * np.pi * 3.0 * t)
        y, u = np.empty_like(u_cmd), np.empty_like(u_cmd)
        fn(stage.params, h.weights, h.thresholds_v, stage.xv, stage.play, u_cmd, stage.noise(u_cmd.size), 0.0, y, u)
        return y, u, stage.xv.copy(), stage.play.copy()

    jit.materialise()
    for a, b in zip(drive(_fresh(built[1])), drive(built[1].jit), strict=True):
        np.testing.assert_array_equal(a, b)


def _kernel_copy(source: str, consts: dict) -> types.FunctionType:
    space = {"np": np, **consts}
    exec(source, space)
    return space["f"]


SOURCE = "def f(a, out):\n    for k in range(a.size):\n        out[k] = a[k] * GAIN + OFFSET\n    return a.size\n"
SIG = "i8(f8[::1], f8[::1])"


def test_fingerprint_follows_the_code_the_signature_and_the_global_constants():
    base = aot.fingerprint(_kernel_copy(SOURCE, {"GAIN": 2.0, "OFFSET": 1.0}), SIG)
    assert aot.fingerprint(_kernel_copy(SOURCE, {"GAIN": 2.0, "OFFSET": 1.0}), SIG) == base  # deterministic
    assert aot.fingerprint(_kernel_copy(SOURCE, {"GAIN": 2.5, "OFFSET": 1.0}), SIG) != base  # a constant
    assert aot.fingerprint(_kernel_copy(SOURCE.replace("+ OFFSET", "- OFFSET"), {"GAIN": 2.0, "OFFSET": 1.0}),
                           SIG) != base  # the code
    assert aot.fingerprint(_kernel_copy(SOURCE, {"GAIN": 2.0, "OFFSET": 1.0}), "i8(f8[:], f8[:])") != base


def test_fingerprint_follows_the_kernels_a_kernel_calls():
    def callee_returning(value: float) -> jit.LazyKernel:
        space: dict = {}
        exec(f"def g(x):\n    return x * {value}\n", space)
        return jit.LazyKernel(space["g"], {})

    caller = "def f(a, out):\n    for k in range(a.size):\n        out[k] = g(a[k])\n    return a.size\n"
    one = aot.fingerprint(_kernel_copy(caller, {"g": callee_returning(2.0)}), SIG)
    two = aot.fingerprint(_kernel_copy(caller, {"g": callee_returning(3.0)}), SIG)
    assert one != two


def test_an_edited_kernel_finds_no_module_and_runs_through_the_jit(built):
    from piezoctl.sim import loop

    k = loop.closed_loop
    assert aot.find(k.py_func, k.aot_signature) is not None
    edited = types.FunctionType(k.py_func.__code__, {**k.py_func.__globals__, "DIVERGED_V": 1e9},
                                k.py_func.__name__)
    assert aot.find(edited, k.aot_signature) is None
    assert aot.load(edited, k.aot_signature) is None


def test_a_simulation_with_compiled_copies_never_imports_numba(built, tmp_path):
    code = ("import sys\nfrom piezoctl.config import Config, default_gains\n"
            "from piezoctl.sim.tracking import run_tracking\nfrom piezoctl.sim import loop\n"
            "r = run_tracking(Config(gains=default_gains()), 'proposed', 30.0, None, duration_s=0.05)\n"
            "print(loop.closed_loop.compiled_ahead, 'numba' in sys.modules, 'scipy.linalg' in sys.modules)")

    def run(switch: str) -> str:
        env = {**os.environ, "PYTHONPATH": str(ROOT), aot.ENV_SWITCH: switch}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        return out.stdout.split()[-3:]

    assert run("1") == ["True", "False", "False"]
    assert run("0") == ["False", "True", "True"]  # the switch: numba's JIT, which imports scipy.linalg


def test_a_module_that_will_not_load_falls_back_to_the_jit(tmp_path, monkeypatch):
    func = _kernel_copy(SOURCE, {"GAIN": 2.0, "OFFSET": 1.0})
    func.__code__ = func.__code__.replace(co_filename=str(tmp_path / "k.py"))
    folder = tmp_path / "__pycache__"
    folder.mkdir()
    name = aot.module_name(func, SIG)
    (folder / (name + aot._suffix())).write_bytes(b"not an ELF file")
    assert aot.find(func, SIG) is not None
    assert aot.load(func, SIG) is None


def test_compiled_table_lookup_gives_the_jit_values_bit_for_bit(built):
    from piezoctl.models import static

    kernel = static._lookup_many
    kernel.build_ahead()
    compiled = _fresh(kernel)
    rng = np.random.default_rng(5)
    table = np.cumsum(rng.standard_normal(2097))
    phase = rng.uniform(-1.0, 8.0, 5000)  # phases outside [0, 2π) wrap, as Python's % does
    a, b = np.empty_like(phase), np.empty_like(phase)
    compiled(table, phase, a)
    jit.materialise()
    kernel.jit(table, phase, b)
    np.testing.assert_array_equal(a, b)


def test_calibration_and_the_reports_open_loops_never_import_numba(built, tmp_path):
    """What a report draws for a simulated run (eq 6's table, the open loops) and a calibration."""
    code = ("import sys\nfrom piezoctl.config import Config, default_gains\n"
            "from piezoctl.experiment.calibrate import calibrate\n"
            "from piezoctl.report.openloop import simulate_open_loop\n"
            "cfg = Config(gains=default_gains())\n"
            "table = calibrate(cfg).hysteresis\ntable.H([0.0, 1.0, 7.0])\nsimulate_open_loop(cfg, 30.0)\n"
            "print('numba' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PIEZOCTL_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split()[-1] == "False", out.stderr[-2000:]
