"""The argument checks used across densafe, written once.

Each check returns the value as the type it promises, or raises
:class:`~densafe.errors.InvalidInput` (a ``ValueError``) or
:class:`~densafe.errors.InvalidArgumentType` (a ``TypeError``) whose message names the
argument in backquotes, e.g. ``"`kappa` must be positive and finite, got -1.0"``. A ``bool``
is never a number here (``True > 0`` would pass silently otherwise).

>>> positive("kappa", 0.5)
0.5
>>> positive("kappa", 0)
Traceback (most recent call last):
    ...
densafe.errors.InvalidInput: `kappa` must be positive and finite, got 0
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.errors import InvalidArgumentType, InvalidInput

__all__ = ["number", "positive", "nonneg_int", "positive_int", "policy_array"]


def number(name: str, value: object) -> float:
    """``value`` as a finite float; ``name`` is the argument's name in the message."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidArgumentType(f"`{name}` must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidInput(f"`{name}` must be finite, got {value!r}")
    return v


def positive(name: str, value: object) -> float:
    """``value`` as a positive finite float."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidArgumentType(f"`{name}` must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise InvalidInput(f"`{name}` must be positive and finite, got {value!r}")
    return v


def nonneg_int(name: str, value: object) -> int:
    """``value`` as a non-negative int (numpy integers accepted, bools refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidArgumentType(f"`{name}` must be an integer, got {value!r}")
    v = int(value)
    if v < 0:
        raise InvalidInput(f"`{name}` must be a non-negative integer, got {value!r}")
    return v


def positive_int(name: str, value: object) -> int:
    """``value`` as a positive int (numpy integers accepted, bools refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidArgumentType(f"`{name}` must be an integer, got {value!r}")
    v = int(value)
    if v <= 0:
        raise InvalidInput(f"`{name}` must be a positive integer, got {value!r}")
    return v


def policy_array(name: str, value: Any, shape: tuple[int, ...],
                 m: int) -> NDArray[np.float64]:
    """``value`` as a float policy field of shape ``(m, *shape)`` (a field of ``shape`` is
    taken as one input); raises InvalidInput naming ``name`` and both shapes otherwise."""
    u = np.asarray(value, dtype=float)
    if u.ndim == len(shape):
        u = u[None]
    if u.shape != (m,) + tuple(shape):
        raise InvalidInput(f"`{name}` must have shape {(m,) + tuple(shape)}, got {u.shape}")
    return u
