"""The fixed-step integrators, written once: classical RK4 and forward Euler.

:func:`rk4_step` and :func:`euler_step` advance a batch of states ``x`` (n, N) under a
vectorized right-hand side ``f(x)``; they are the integrators of the rollouts
(:func:`densafe.density.rollout.rollout`) and of the vectorized verification engine.
The compiled kernels (the fused rollout of :mod:`densafe.density.rollout` and the Monte
Carlo kernel of :mod:`densafe.verify`) integrate one state at a time with the same stages
and the same roundings, through the inlined pieces :func:`rk4_stage` and
:func:`rk4_update` (so the engines agree bit for bit). The same kernels price an input
with the inlined :func:`quad_diff`, the quadratic ``(u - v)^T R (u - v)`` of the cost
eq. (26) and of the input-box test ``(clip(u) - u)^T R (clip(u) - u)``.

RK4 (Butcher tableau ``c = (0, 1/2, 1/2, 1)``, ``b = (1, 2, 2, 1) / 6``)::

    k1 = f(x), k2 = f(x + (h/2) k1), k3 = f(x + (h/2) k2), k4 = f(x + h k3)
    x+ = x + (h/6) (k1 + 2 (k2 + k3) + k4)

References
----------
E. Hairer, S. P. Norsett, G. Wanner, *Solving Ordinary Differential Equations I*, 2nd ed.,
Springer 1993, sec. II.1 (the classical Runge-Kutta method).
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["euler_step", "quad_diff", "rk4_stage", "rk4_step", "rk4_update"]

Array = NDArray[np.float64]


def rk4_step(f: Callable[[Array], Array], x: Array, h: float,
             k1: Array | None = None) -> Array:
    """One classical RK4 step of ``dx/dt = f(x)``.

    Parameters
    ----------
    f : callable
        Vectorized right-hand side, ``(n, N) -> (n, N)``.
    x : ndarray, shape (n, N)
        The states (one column each).
    h : float
        The step.
    k1 : ndarray, shape (n, N), optional
        The first stage, when the caller has it (e.g. a slope with the input held from
        an earlier sample, as the robustness sweeps' delayed controller applies); default
        ``f(x)``.

    Returns
    -------
    ndarray, shape (n, N)
        ``x + (h/6) (k1 + 2 (k2 + k3) + k4)`` (module docstring).

    Examples
    --------
    >>> import numpy as np
    >>> x = rk4_step(lambda y: -y, np.array([[1.0]]), 0.1)
    >>> bool(abs(x[0, 0] - np.exp(-0.1)) < 1e-6)
    True
    """
    if k1 is None:
        k1 = f(x)
    k2 = f(x + (0.5 * h) * k1)
    k3 = f(x + (0.5 * h) * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def euler_step(f: Callable[[Array], Array], x: Array, h: float) -> Array:
    """One forward Euler step ``x + h f(x)`` (arguments as :func:`rk4_step`)."""
    return x + h * f(x)


@numba.njit(inline="always")
def rk4_stage(st, x, k1, k2, k3, hh, h):  # type: ignore[no-untyped-def]
    """One coordinate of the state of RK4 stage ``st`` (0..3): ``x``, ``x + hh k1``,
    ``x + hh k2``, ``x + h k3`` (``hh = h / 2``); inlined into the compiled kernels.
    (Scalar arguments: an inlined helper that indexes arrays passed to it measured 1.6x
    slower in the verification kernel.)"""
    if st == 0:
        return x
    if st == 1:
        return x + hh * k1
    if st == 2:
        return x + hh * k2
    return x + h * k3


@numba.njit(inline="always")
def rk4_update(x, k1, k2, k3, k4, h6):  # type: ignore[no-untyped-def]
    """``x + h6 (k1 + 2 (k2 + k3) + k4)`` for one coordinate (``h6 = h / 6``): the RK4
    update, inlined into the compiled kernels."""
    return x + h6 * (k1 + 2.0 * (k2 + k3) + k4)


@numba.njit(inline="always")
def quad_diff(u, v, R):  # type: ignore[no-untyped-def]
    """``(u - v)^T R (u - v)`` for ``u``, ``v`` (m,) and ``R`` (m, m), a scalar, summed as
    ``sum_a sum_b (u_a - v_a) R_ab (u_b - v_b)`` in that order; inlined into the compiled
    kernels: eq. (26)'s ``|u - u0|^2_R`` with ``v = u0``, and the input-box test
    ``(clip(u) - u)^T R (clip(u) - u)`` with ``u`` the clipped input and ``v`` the raw one."""
    q = 0.0
    for a in range(u.shape[0]):
        for b in range(u.shape[0]):
            q += (u[a] - v[a]) * R[a, b] * (u[b] - v[b])
    return q
