"""Numba kernels compiled (or loaded from numba's cache) on first call, not on import.

``import numba`` costs ~0.2 s and numba's first dispatch another ~0.3 s
(its target registries), so a command that never runs a kernel — ``--help``,
``check``, ``report`` — should pay neither.  Kernels are declared with
:func:`njit` from here instead of ``numba.njit``: the decorator records the
Python function and returns a :class:`LazyKernel`.  The first call of any kernel
imports numba, turns every recorded function into a real numba dispatcher (same
options, so ``cache=True`` keeps using numba's on-disk cache) and rebinds the
module globals of every loaded ``piezoctl`` module that named a lazy kernel, so
compiled kernels calling each other see numba dispatchers.  After that,
:func:`njit` returns numba dispatchers directly.

:func:`python_kernel` gives a kernel's pure-Python function with the kernels
it calls also pure Python: a few calls for a linear analysis run in
microseconds without numba at all (``check``).

:func:`piezoctl.sim.warmup.warm` loads (or compiles into numba's cache)
every kernel the simulator uses; ``piezoctl warm-up`` (run by ``make
install``) and each process-pool worker at its start call it.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any

_PENDING: list[LazyKernel] = []
_NUMBA: Any = None


class LazyKernel:
    """A numba kernel made on first call; until then only its Python function.

    Parameters
    ----------
    py_func : callable
        The kernel's Python source function.
    options : dict
        Keyword arguments for ``numba.njit`` (``cache``, ``inline`` ...).
    """

    def __init__(self, py_func: Callable, options: dict[str, Any]) -> None:
        self.py_func = py_func
        self.options = options
        self.dispatcher: Any = None
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__module__ = py_func.__module__
        self.__doc__ = py_func.__doc__
        self.__wrapped__ = py_func

    def __call__(self, *args: Any) -> Any:
        if self.dispatcher is None:
            materialise()
        return self.dispatcher(*args)

    def __repr__(self) -> str:
        state = "compiled" if self.dispatcher is not None else "not yet compiled"
        return f"<LazyKernel {self.__module__}.{self.__qualname__} ({state})>"


def njit(*args: Any, **options: Any) -> Any:
    """Drop-in for ``numba.njit`` (``@njit`` or ``@njit(cache=True, ...)``), made lazy."""
    if args and callable(args[0]) and not options:
        return njit()(args[0])

    def deco(func: Callable) -> Any:
        if _NUMBA is not None:
            return _NUMBA.njit(**options)(func)
        kernel = LazyKernel(func, options)
        _PENDING.append(kernel)
        return kernel

    return deco


def materialise() -> None:
    """Import numba and turn every pending kernel into a numba dispatcher (idempotent)."""
    global _NUMBA
    if _NUMBA is None:
        import numba

        _NUMBA = numba
    pending = [k for k in _PENDING if k.dispatcher is None]
    _PENDING.clear()
    if not pending:
        return
    for k in pending:
        k.dispatcher = _NUMBA.njit(**k.options)(k.py_func)
    for name, mod in list(sys.modules.items()):
        if not (name == "piezoctl" or name.startswith("piezoctl.")) or mod is None:
            continue
        space = vars(mod)
        for attr, value in list(space.items()):
            if isinstance(value, LazyKernel) and value.dispatcher is not None:
                space[attr] = value.dispatcher


def is_loaded() -> bool:
    """Whether numba has been imported by a kernel call (for tests and diagnostics)."""
    return _NUMBA is not None


def _py(obj: Any) -> Any:
    if isinstance(obj, LazyKernel):
        return obj.py_func
    func = getattr(obj, "py_func", None)  # a numba dispatcher
    return func if isinstance(func, types.FunctionType) else None


def python_kernel(kernel: Any) -> Callable:
    """The pure-Python version of a kernel, the kernels it calls replaced by theirs too.

    Same arithmetic as the compiled kernel (no fast-math), run by the
    interpreter: for a handful of calls, far cheaper than starting numba.
    """
    func = _py(kernel)
    if func is None:
        raise TypeError(f"{kernel!r} is not a piezoctl kernel")
    return _rebuild(func, {})


def _rebuild(func: types.FunctionType, done: dict[int, Callable]) -> Callable:
    if id(func) in done:
        return done[id(func)]
    space = dict(func.__globals__)
    clone = types.FunctionType(func.__code__, space, func.__name__, func.__defaults__, func.__closure__)
    done[id(func)] = clone
    for name in func.__code__.co_names:
        inner = _py(space.get(name))
        if inner is not None:
            space[name] = _rebuild(inner, done)
    return clone

