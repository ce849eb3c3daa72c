"""Disk caching for the compiled kernels that take compiled functions as arguments.

The rollout engine (:mod:`densafe.density.rollout`) and the Monte Carlo check
(:mod:`densafe.verify`) build one kernel per state dimension and controller kind, and call a
system's compiled ``rhs``, ``nominal`` and ``distance``, passed in as dispatcher arguments
(their types name them, so they are inlined). numba's own disk cache (``cache=True``) keys
such a kernel by its argument types, and a dispatcher's type is the dispatcher *object*,
which a new process rebuilds under a new identity: the cached kernel is never found again,
and every process compiled the three kernels afresh (15 s of a ``densafe run segway`` at
load average 4, measured with cProfile).

:func:`cached` gives such a kernel numba's cache with a key that names each dispatcher
argument by what it is instead: its module, qualified name, the sha256 of its bytecode
and the path, modification time and size of its source file (numba's own test of a
cached function's source), and the constants numba freezes into the machine code with it:
its closure cells and the data globals it reads (a function built by a factory from a
scenario's parameters has the same bytecode and file for every value). A call whose
constants cannot be named that way is not cached at all. A loaded kernel is registered
under the argument types of the call, so the next calls dispatch to it directly. The
machine code is the one compiled before, so the results are the same bit for bit. Like
numba's cache, a change in a function called by the passed one that lives in another file
is not seen (numba documents the same limit for its own cache); ``NUMBA_CACHE_DIR`` and
``NUMBA_DISABLE_JIT`` act as usual.
"""

from __future__ import annotations

import hashlib
import os
import types as pytypes
from typing import Any

import numpy as np
from numba.core import types
from numba.core.caching import FunctionCache
from numba.core.typing.templates import signature

__all__ = ["cached"]


class _Uncacheable(Exception):
    """A dispatcher argument whose compiled code depends on more than its source."""


def _value_key(v: Any) -> Any:
    """A constant that numba freezes into the machine code, as a key (raises
    :class:`_Uncacheable` for a value this cannot name)."""
    if v is None or isinstance(v, bool | int | float | complex | str | bytes):
        return (type(v).__name__, repr(v))
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v)
        return ("ndarray", a.dtype.str, a.shape, hashlib.sha256(a.tobytes()).hexdigest())
    if isinstance(v, np.generic):
        return (type(v).__name__, repr(v))
    if isinstance(v, tuple):
        return ("tuple",) + tuple(_value_key(e) for e in v)
    raise _Uncacheable(type(v).__name__)


def _frozen_constants(f: Any) -> tuple[Any, ...]:
    """The closure cells and the data globals ``f`` reads: numba freezes both into the
    compiled code, and neither shows in the source file's stamp (a closure built from a
    scenario's parameters has the same bytecode for every value)."""
    out: list[Any] = []
    for cell in f.__closure__ or ():
        out.append(_value_key(cell.cell_contents))
    g = f.__globals__
    for name in f.__code__.co_names:
        if name not in g:
            continue
        v = g[name]
        if isinstance(v, pytypes.ModuleType) or callable(v) or isinstance(v, type):
            continue  # modules, functions, dispatchers, classes: named, not frozen data
        out.append((name, _value_key(v)))
    return tuple(out)


def _stable(t: Any) -> Any:
    """A dispatcher type as its function's identity, source and frozen constants; other
    types as they are. Raises :class:`_Uncacheable` when a constant cannot be named."""
    if not isinstance(t, types.Dispatcher):
        return t
    f = t.dispatcher.py_func
    code = f.__code__
    try:
        st = os.stat(code.co_filename)
        stamp: tuple[Any, ...] = (code.co_filename, st.st_mtime, st.st_size)
    except OSError:
        stamp = (code.co_filename, None, None)
    return ("dispatcher", f.__module__, f.__qualname__,
            hashlib.sha256(code.co_code).hexdigest(), stamp, _frozen_constants(f))


def _args(sig: Any) -> tuple[Any, ...]:
    return tuple(sig.args) if hasattr(sig, "args") else tuple(sig)


def _nameable(sig: Any) -> bool:
    try:
        for t in _args(sig):
            _stable(t)
    except _Uncacheable:
        return False
    return True


class _DispatcherArgCache(FunctionCache):
    """numba's function cache, keyed with :func:`_stable` argument types. A call whose
    dispatcher arguments freeze a constant that cannot be named (e.g. an object in a
    closure) is neither loaded nor saved: it compiles in the process, as without this
    cache."""

    def _index_key(self, sig: Any, codegen: Any) -> Any:
        key = super()._index_key(sig, codegen)  # type: ignore[no-untyped-call]
        return (tuple(_stable(t) for t in _args(sig)),) + tuple(key[1:])

    def save_overload(self, sig: Any, data: Any) -> None:
        if _nameable(sig):
            super().save_overload(sig, data)  # type: ignore[no-untyped-call]

    def load_overload(self, sig: Any, target_context: Any) -> Any:
        if not _nameable(sig):
            return None
        cres = super().load_overload(sig, target_context)  # type: ignore[no-untyped-call]
        if cres is None:
            return None
        # the cached result names rebuilt dispatchers: register it under this call's types
        return cres._replace(signature=signature(  # type: ignore[no-untyped-call]
            cres.signature.return_type, *_args(sig)))


def cached(kernel: Any) -> Any:
    """Give the numba dispatcher ``kernel`` (not compiled yet) the disk cache above;
    returns it."""
    if hasattr(kernel, "py_func"):  # a dispatcher (not under NUMBA_DISABLE_JIT)
        kernel._cache = _DispatcherArgCache(kernel.py_func)  # type: ignore[no-untyped-call]
    return kernel
