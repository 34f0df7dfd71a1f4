"""Ahead-of-time compiled copies of entry kernels, so a command need not start numba.

A whole ``simulate`` is ~1 s of which numba's start-up (``import numba``, then
its target registries on the first dispatch, which import ``scipy.linalg``)
is ~0.6-1.0 s, for a 5-s run whose compute is ~10 ms.  An entry kernel
declared ``@njit(cache=True, aot="i8(i8, f8[::1], ...)")`` is therefore also
compiled, once, by numba's own ahead-of-time compiler (:mod:`numba.pycc`) into
a small extension module that imports in milliseconds and needs no numba at
run time.  :func:`piezoctl.sim.warmup.warm` (``piezoctl warm-up``, run by
``make install``) builds it.

The module's name carries a fingerprint of what numba compiles: the byte code,
constants and referenced global values of the kernel and of every kernel it
calls, the signature, numpy's version and the interpreter.  An edited kernel
therefore never loads a stale module: it finds none under its new name and
runs through numba's JIT until the next ``piezoctl warm-up``.  The same
happens where no C compiler is available or a future numba drops
:mod:`numba.pycc` (pending deprecation since 0.57): slower start, same
results.

Modules are kept beside numba's own cache, in the ``__pycache__`` folder next
to the kernel's source, or, where that is not writable, in
``<cache_dir>/aot`` (:func:`piezoctl.paths.cache_dir`).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import platform
import re
import sys
import tempfile
import types
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from piezoctl.paths import cache_dir

#: Environment switch: ``PIEZOCTL_AOT=0`` never loads an ahead-of-time module (numba's JIT only).
ENV_SWITCH = "PIEZOCTL_AOT"

_SIMPLE = (int, float, bool, str, bytes, complex, type(None))


def enabled() -> bool:
    """Whether ahead-of-time modules may be loaded (``$PIEZOCTL_AOT`` is not ``0``)."""
    return os.environ.get(ENV_SWITCH, "1") != "0"


def _kernel_function(obj: Any) -> types.FunctionType | None:
    """The Python function behind a lazy kernel or a numba dispatcher, else None."""
    func = getattr(obj, "py_func", None)
    return func if isinstance(func, types.FunctionType) else None


def _digest_code(code: types.CodeType, h: Any, names: set[str]) -> None:
    h.update(code.co_code)
    h.update(repr(code.co_names).encode())
    h.update(repr(code.co_varnames).encode())
    names.update(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            _digest_code(const, h, names)
        else:
            h.update(repr(const).encode())


def _digest_function(func: types.FunctionType, h: Any, seen: set[int]) -> None:
    """Feed ``h`` with what numba freezes into the machine code of ``func`` and its callees."""
    if id(func) in seen:
        return
    seen.add(id(func))
    h.update(f"{func.__module__}.{func.__qualname__}".encode())
    names: set[str] = set()
    _digest_code(func.__code__, h, names)
    h.update(repr(func.__defaults__).encode())
    for name in sorted(names):
        if name not in func.__globals__:
            continue  # an attribute name (np.isfinite's "isfinite") or a builtin
        value = func.__globals__[name]
        inner = _kernel_function(value)
        if inner is not None:
            h.update(f"{name}=kernel".encode())
            _digest_function(inner, h, seen)
        elif isinstance(value, types.ModuleType):
            h.update(f"{name}=module {value.__name__}".encode())
        elif isinstance(value, _SIMPLE) or (isinstance(value, tuple) and all(isinstance(v, _SIMPLE) for v in value)):
            h.update(f"{name}={value!r}".encode())  # numba freezes global constants into the code
        else:
            h.update(f"{name}={type(value).__module__}.{type(value).__qualname__}".encode())


def fingerprint(func: types.FunctionType, signature: str) -> str:
    """A 16-hex-digit digest of everything the compiled module of ``func`` depends on."""
    import numpy

    h = hashlib.sha256()
    h.update(f"{signature}|{numpy.__version__}|{sys.version}|{platform.machine()}".encode())
    _digest_function(func, h, set())
    return h.hexdigest()[:16]


def module_name(func: types.FunctionType, signature: str) -> str:
    """The extension module's name: ``pzaot_<kernel>_<fingerprint>``."""
    return f"pzaot_{func.__name__}_{fingerprint(func, signature)}"


def _folders(func: types.FunctionType) -> list[Path]:
    """Where a module of ``func`` is looked for (and built): beside numba's cache, then the user cache."""
    return [Path(func.__code__.co_filename).parent / "__pycache__", cache_dir() / "aot"]


def _suffix() -> str:
    return importlib.machinery.EXTENSION_SUFFIXES[0]


def find(func: types.FunctionType, signature: str) -> Path | None:
    """The path of an up-to-date compiled module of ``func``, or None."""
    name = module_name(func, signature) + _suffix()
    for folder in _folders(func):
        path = folder / name
        if path.is_file():
            return path
    return None


def load(func: types.FunctionType, signature: str) -> Callable | None:
    """The ahead-of-time compiled ``func``, or None (disabled, not built, stale, or unloadable)."""
    if not enabled():
        return None
    path = find(func, signature)
    if path is None:
        return None
    name = path.name[: -len(_suffix())]
    if name in sys.modules:
        return getattr(sys.modules[name], func.__name__, None)
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        return None
    try:
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except ImportError:
        return None  # built for another numpy ABI, say: numba's JIT runs instead
    sys.modules[name] = mod
    return getattr(mod, func.__name__, None)


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK)


def build(func: types.FunctionType, signature: str) -> Path:
    """Compile ``func`` ahead of time (seconds) into its module; returns the module's path.

    The kernels it calls must already be numba dispatchers (:func:`piezoctl.jit.materialise`).
    The module is compiled in a temporary folder and renamed into place, so a
    concurrent build or load never sees half a file.

    Raises
    ------
    OSError
        No writable folder.
    Exception
        Whatever numba's ahead-of-time compiler raises (no C compiler, say).
    """
    found = find(func, signature)
    if found is not None:
        return found
    folder = next((f for f in _folders(func) if _writable(f)), None)
    if folder is None:
        raise OSError(f"no writable folder for the compiled {func.__name__}: tried "
                      + ", ".join(str(f) for f in _folders(func)))
    name = module_name(func, signature)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba.pycc's pending-deprecation warning
        from numba.pycc import CC

    with tempfile.TemporaryDirectory(prefix=".pzaot-", dir=folder) as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        cc.verbose = False
        cc.export(func.__name__, signature)(func)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        built = Path(tmp) / (name + _suffix())
        if not built.is_file():
            built = next(Path(tmp).glob(name + ".*"))
        target = folder / (name + _suffix())
        os.replace(built, target)
    _prune(folder, func, keep=target)
    return target


def _prune(folder: Path, func: types.FunctionType, keep: Path) -> None:
    """Remove this kernel's modules of older fingerprints (never the one just built)."""
    own = re.compile(re.escape(f"pzaot_{func.__name__}_") + "[0-9a-f]{16}" + re.escape(_suffix()))
    for old in folder.iterdir():
        if old != keep and own.fullmatch(old.name) and old.is_file():
            old.unlink(missing_ok=True)
