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
install``) calls it.

An entry kernel (one Python calls, no kernel calls) may also be declared
``@njit(cache=True, aot=SIGNATURE)``: its first call then loads an
ahead-of-time compiled copy (:mod:`piezoctl.jit.aot`) when one is built and
up to date, and numba is never imported; otherwise it runs through numba's
JIT as any kernel.  Such a kernel stays a :class:`LazyKernel` in its module
(never rebound to a dispatcher), so kernels must not call it.
"""

from __future__ import annotations

import contextlib
import sys
import types
from collections.abc import Callable, Iterator
from typing import Any

from piezoctl.jit import aot as _aot

_PENDING: list[LazyKernel] = []
_ENTRIES: list[LazyKernel] = []  # kernels declared with an ahead-of-time signature
_NUMBA: Any = None
_JIT_ONLY = False  # jit_only(): entry kernels run through numba even where a compiled copy exists


class LazyKernel:
    """A numba kernel made on first call; until then only its Python function.

    Parameters
    ----------
    py_func : callable
        The kernel's Python source function.
    options : dict
        Keyword arguments for ``numba.njit`` (``cache``, ``inline`` ...).
    aot_signature : str, optional
        A numba signature (``"i8(i8, f8[::1])"``): an entry kernel, whose first
        call loads its ahead-of-time compiled copy when one is up to date.
    """

    def __init__(self, py_func: Callable, options: dict[str, Any], aot_signature: str | None = None) -> None:
        self.py_func: Any = py_func
        self.options = options
        self.aot_signature = aot_signature
        self.jit: Any = None         # the numba dispatcher, once made
        self.dispatcher: Any = None  # what a call runs: the compiled copy or ``jit``
        self.compiled_ahead = False  # whether ``dispatcher`` is the ahead-of-time compiled copy
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__module__ = py_func.__module__
        self.__doc__ = py_func.__doc__
        self.__wrapped__ = py_func

    def __call__(self, *args: Any) -> Any:
        d = self.dispatcher
        if d is None or _JIT_ONLY:
            d = self.resolve()
        return d(*args)

    def resolve(self) -> Any:
        """What a call runs (loading the compiled copy, or numba, now if not yet done)."""
        if _JIT_ONLY:
            materialise()
            return self.jit
        if self.dispatcher is None:
            compiled = _aot.load(self.py_func, self.aot_signature) if self.aot_signature else None
            if compiled is not None:
                self.dispatcher, self.compiled_ahead = compiled, True
            else:
                materialise()
                self.dispatcher = self.jit
        return self.dispatcher

    def build_ahead(self) -> Any:
        """Compile this entry kernel ahead of time (seconds, once per source); returns the module path."""
        if self.aot_signature is None:
            raise TypeError(f"{self!r} has no ahead-of-time signature")
        materialise()  # the kernels it calls must be numba dispatchers
        return _aot.build(self.py_func, self.aot_signature)

    def __repr__(self) -> str:
        state = ("compiled ahead of time" if self.compiled_ahead else
                 "compiled" if self.dispatcher is not None else "not yet compiled")
        return f"<LazyKernel {self.__module__}.{self.__qualname__} ({state})>"


def njit(*args: Any, aot: str | None = None, **options: Any) -> Any:
    """Drop-in for ``numba.njit`` (``@njit`` or ``@njit(cache=True, ...)``), made lazy.

    ``aot`` (a numba signature) marks an entry kernel with an ahead-of-time compiled copy.
    """
    if args and callable(args[0]) and not options and aot is None:
        return njit()(args[0])

    def deco(func: Callable) -> Any:
        if _NUMBA is not None and aot is None:
            return _NUMBA.njit(**options)(func)
        kernel = LazyKernel(func, options, aot)
        if aot is not None:
            _ENTRIES.append(kernel)
        if _NUMBA is not None:
            kernel.jit = _NUMBA.njit(**options)(func)
        else:
            _PENDING.append(kernel)
        return kernel

    return deco


def materialise() -> None:
    """Import numba and turn every pending kernel into a numba dispatcher (idempotent)."""
    global _NUMBA
    if _NUMBA is None:
        import numba

        _NUMBA = numba
    pending = [k for k in _PENDING if k.jit is None]
    _PENDING.clear()
    if not pending:
        return
    for k in pending:
        k.jit = _NUMBA.njit(**k.options)(k.py_func)
        if k.aot_signature is None:
            k.dispatcher = k.jit
    for name, mod in list(sys.modules.items()):
        if not (name == "piezoctl" or name.startswith("piezoctl.")) or mod is None:
            continue
        space = vars(mod)
        for attr, value in list(space.items()):
            if isinstance(value, LazyKernel) and value.aot_signature is None and value.dispatcher is not None:
                space[attr] = value.dispatcher


def entry_kernels() -> list[LazyKernel]:
    """Every kernel declared with an ahead-of-time signature in the modules imported so far."""
    return list(_ENTRIES)


@contextlib.contextmanager
def jit_only() -> Iterator[None]:
    """Within: entry kernels run through numba's JIT (to fill its cache, or to compare the two)."""
    global _JIT_ONLY
    before, _JIT_ONLY = _JIT_ONLY, True
    try:
        yield
    finally:
        _JIT_ONLY = before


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

