"""SIGTERM as Ctrl-C: long runs checkpoint and stop cleanly on either.

The handler raises KeyboardInterrupt in the main thread. A signal that arrives while Python
code runs inside a C callback (numba's compiler calls back into Python through ctypes) has
its exception swallowed by the callback machinery; the handler therefore also leaves a flag
that :func:`check_interrupt` turns into the KeyboardInterrupt at the next safe point (the
end of an Algorithm 1 iteration), and the swallowed exception is not printed.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["sigterm_as_interrupt", "check_interrupt"]

_state = {"pending": False, "depth": 0}


def _handler(signum: int, frame: Any) -> None:
    _state["pending"] = True
    raise KeyboardInterrupt(f"signal {signum}")


def _quiet(default: Any) -> Any:
    def hook(unraisable: Any) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, KeyboardInterrupt) and str(exc).startswith("signal "):
            return  # swallowed by a C callback: check_interrupt() delivers it
        default(unraisable)

    return hook


def check_interrupt() -> None:
    """Raise the KeyboardInterrupt of a SIGTERM whose first raise was swallowed."""
    if _state["pending"]:
        _state["pending"] = False
        raise KeyboardInterrupt("signal 15 (deferred)")


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt inside the block (main thread only; nests)."""
    try:
        old = signal.signal(signal.SIGTERM, _handler)
    except ValueError:  # not the main thread: signals are not ours to take
        yield
        return
    old_hook = sys.unraisablehook
    sys.unraisablehook = _quiet(old_hook)
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        signal.signal(signal.SIGTERM, old)
        sys.unraisablehook = old_hook
        if _state["depth"] == 0:
            _state["pending"] = False
