"""The stationary density by characteristics, the ODE approach of the literature (eqs. 7-9).

For a query point ``x``, integrate backwards ``y' = -f(y)``, ``y(0) = x``, accumulating
``lambda' = kappa + div f(y)``, ``lambda(0) = 0``; then (eq. 9 with the supply of eq. 10)

.. math::

    \\rho_s(x) = \\int_0^\\infty \\phi_+(y(t)) e^{-\\lambda(t)} dt .

All query points advance together; the integral is the third component of the augmented
state ``[y, lambda, I]`` with ``I' = phi_+(y) e^{-lambda}``, so one RK4 step integrates all
three consistently (fourth order in ``dt``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from densafe.density.result import DensityError

__all__ = ["characteristics", "fd_divergence"]

Array = NDArray[np.float64]


def fd_divergence(f: Callable[[Array], Array], rel_step: float = 6e-6) -> Callable[[Array], Array]:
    """``div f`` by central differences, ``sum_k (f_k(y + eps e_k) - f_k(y - eps e_k)) / 2 eps``.

    ``eps_k = rel_step * (1 + |y_k|)`` (about the cube root of machine epsilon, the optimal
    step of a central difference). Costs ``2 n`` evaluations of ``f``.
    """

    def div(y: Array) -> Array:
        n = y.shape[0]
        out = np.zeros(y.shape[1:])
        for k in range(n):  # loop over the n state axes only
            eps = rel_step * (1.0 + np.abs(y[k]))
            yp = y.copy()
            ym = y.copy()
            yp[k] += eps
            ym[k] -= eps
            out += (np.asarray(f(yp))[k] - np.asarray(f(ym))[k]) / (2.0 * eps)
        return out

    return div


def characteristics(
    points: Array,
    f: Callable[[Array], Array],
    phi: Callable[[Array], Array],
    kappa: float,
    *,
    t_max: float,
    dt: float,
    divergence: Callable[[Array], Array] | None = None,
    wrap: Callable[[Array], Array] | None = None,
) -> tuple[Array, dict[str, float]]:
    """``rho_s`` at ``points`` (shape ``(n, Q)``) by backward RK4 over ``[0, t_max]``.

    Parameters
    ----------
    points : ndarray, shape (n, Q)
    f : callable
        The closed loop ``(n, Q) -> (n, Q)``.
    phi : callable
        ``phi_+``, ``(n, Q) -> (Q,)``.
    kappa : float
    t_max, dt : float
        Horizon and step; ``ceil(t_max / dt)`` steps of size ``t_max / steps``.
    divergence : callable, optional
        ``div f``, ``(n, Q) -> (Q,)``; central finite differences when None.
    wrap : callable, optional
        State map applied to ``y`` after every step (e.g. :meth:`densafe.Grid.wrap` on a
        grid with periodic axes).

    Returns
    -------
    rho : ndarray, shape (Q,)
    info : dict
        ``steps``, ``dt``, ``t_max``, ``min_rate`` (the smallest ``kappa + div f`` met: the
        condition of Proposition 1 asks it to be positive).
    """
    div = divergence if divergence is not None else fd_divergence(f)
    steps = max(1, math.ceil(t_max / dt))
    h = t_max / steps
    y = np.array(points, dtype=float, copy=True)
    lam = np.zeros(y.shape[1])
    I = np.zeros(y.shape[1])
    min_rate = np.inf

    def rhs(y: Array, lam: Array) -> tuple[Array, Array, Array]:
        nonlocal min_rate
        rate = kappa + np.asarray(div(y), dtype=float)  # eq. (7): d rho / dt = -div f rho
        min_rate = min(min_rate, float(rate.min()))
        return -np.asarray(f(y), dtype=float), rate, np.asarray(phi(y)) * np.exp(-lam)

    for _ in range(steps):  # RK4 on [y, lambda, I], all query points at once
        a1, b1, c1 = rhs(y, lam)
        a2, b2, c2 = rhs(y + 0.5 * h * a1, lam + 0.5 * h * b1)
        a3, b3, c3 = rhs(y + 0.5 * h * a2, lam + 0.5 * h * b2)
        a4, b4, c4 = rhs(y + h * a3, lam + h * b3)
        y = y + (h / 6.0) * (a1 + 2.0 * (a2 + a3) + a4)
        lam = lam + (h / 6.0) * (b1 + 2.0 * (b2 + b3) + b4)
        I = I + (h / 6.0) * (c1 + 2.0 * (c2 + c3) + c4)
        if wrap is not None:
            y = np.asarray(wrap(y), dtype=float)
        if not np.all(np.isfinite(y)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(y), axis=0))[0])
            raise DensityError(
                f"characteristics: the backward flow from query point {bad} "
                f"({points[:, bad]}) became non-finite; lower `t_max`"
            )
    return I, {"steps": steps, "dt": h, "t_max": float(t_max), "min_rate": min_rate}
