"""The Segway of Sec. V: dynamics (eq. 24), legacy LQR controller (eq. 25), pole tip (eq. 27).

State ``x = [s, v, theta, theta_dot]`` (position m, velocity m/s, pitch rad, pitch rate
rad/s; ``theta > 0`` leans forward, towards ``+s``); input ``u`` the wheel torque (N m).

Two models are offered:

- ``"paper"`` (default): eq. (24) exactly as printed,

  .. math::

     \\begin{bmatrix} \\dot v \\\\ \\ddot\\theta \\end{bmatrix} =
     \\begin{bmatrix} M + m & m l \\cos\\theta \\\\
                     m l \\cos\\theta & m l^2 + J_e \\end{bmatrix}^{-1}
     \\begin{bmatrix} u / r \\\\ m l g \\theta - u \\end{bmatrix};

- ``"lagrangian"``: the full Lagrangian form, with ``m l g sin(theta)`` as the gravity
  term and the centripetal term ``m l theta_dot^2 sin(theta)`` added to the first row.

Both are affine in ``u``; :func:`segway_dynamics` returns them as
:class:`~densafe.problem.ControlAffine`.

References
----------
Y. Chen, A. Singletary, A. D. Ames, "Density Functions for Guaranteed Safety on Robotic
Systems", ACC 2020, Sec. V.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numba
import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from densafe.problem import ControlAffine

__all__ = [
    "SegwayParams",
    "Obstacle",
    "LegacyController",
    "MODELS",
    "segway_rhs",
    "segway_dynamics",
    "linearize",
    "lqr_gain",
    "pole_tip",
    "obstacle_signed_distance",
    "in_danger",
    "sat",
]

Array = NDArray[np.float64]
Model = Literal["paper", "lagrangian"]
MODELS: tuple[str, ...] = ("paper", "lagrangian")


@dataclass(frozen=True)
class SegwayParams:
    """Physical constants of the Ninebot-based AMBER Lab Segway (Sec. V).

    Attributes
    ----------
    M : float
        Equivalent mass of the wheels, accounting for their inertia (kg).
    m : float
        Mass of the cart (body) (kg).
    l : float
        Height of the cart's centre of gravity above the axle (m).
    r : float
        Wheel radius (m).
    J_e : float
        Moment of inertia of the cart (kg m^2).
    g : float
        Gravitational acceleration (m/s^2).
    L : float
        Length of the pole (m), eq. (27).
    theta0 : float
        Pitch of the pole relative to the body (rad), eq. (27).
    """

    M: float = 7.912
    m: float = 44.798
    l: float = 0.16845
    r: float = 0.195
    J_e: float = 3.836
    g: float = 9.81
    L: float = 0.75
    theta0: float = 0.1383

    def __post_init__(self) -> None:
        for name in ("M", "m", "l", "r", "J_e", "g", "L"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"`{name}` must be a positive finite number, got {val!r}")
        if not np.isfinite(self.theta0):
            raise ValueError(f"`theta0` must be finite, got {self.theta0!r}")

    def as_array(self) -> Array:
        """``[M, m, l, r, J_e, g]`` as floats (the argument layout of :func:`segway_rhs`)."""
        return np.array([self.M, self.m, self.l, self.r, self.J_e, self.g], dtype=float)


def _check_model(model: str) -> int:
    if model not in MODELS:
        raise ValueError(f"`model` must be one of {MODELS}, got {model!r}")
    return MODELS.index(model)


def _terms(x: Array, p: SegwayParams, lag: bool) -> tuple[Array, Array, Array, Array, Array, Array]:
    th = x[2]
    thd = x[3]
    a = np.full(np.shape(th), p.M + p.m)
    b = p.m * p.l * np.cos(th)
    c = np.full(np.shape(th), p.m * p.l**2 + p.J_e)
    det = a * c - b * b
    if lag:
        h1 = p.m * p.l * thd**2 * np.sin(th)
        h2 = p.m * p.l * p.g * np.sin(th)
    else:
        h1 = np.zeros(np.shape(th))
        h2 = p.m * p.l * p.g * th
    return a, b, c, det, h1, h2


def segway_dynamics(params: SegwayParams | None = None, model: str = "paper") -> ControlAffine:
    """The Segway as control-affine dynamics ``x' = f(x) + g(x) u`` (eq. 24).

    Parameters
    ----------
    params : SegwayParams, optional
        Constants; the Ninebot platform's by default.
    model : {"paper", "lagrangian"}
        Eq. (24) as printed (default) or the full Lagrangian form.

    Returns
    -------
    ControlAffine
        ``drift(x)``: shape ``(4, *b) -> (4, *b)``; ``input_matrix(x)``:
        ``(4, *b) -> (4, 1, *b)``.
    """
    p = SegwayParams() if params is None else params
    lag = _check_model(model) == 1

    def drift(x: Array) -> Array:
        x = np.asarray(x, dtype=float)
        a, b, c, det, h1, h2 = _terms(x, p, lag)
        # inverse of [[a, b], [b, c]] applied to [h1, h2]
        vdot = (c * h1 - b * h2) / det
        thdd = (a * h2 - b * h1) / det
        return np.stack([x[1], vdot, x[3], thdd], axis=0)

    def input_matrix(x: Array) -> Array:
        x = np.asarray(x, dtype=float)
        a, b, c, det, _, _ = _terms(x, p, lag)
        # inverse of [[a, b], [b, c]] applied to [1/r, -1]
        zero = np.zeros(np.shape(det))
        g1 = (c / p.r + b) / det
        g2 = (-b / p.r - a) / det
        return np.stack([zero, g1, zero, g2], axis=0)[:, None]

    return ControlAffine(drift, input_matrix)


@numba.njit(cache=True, inline="always")
def _rhs_point(s, v, th, thd, u, M, m, l, r, J_e, g, lag):  # type: ignore[no-untyped-def]
    # eq. (24), closed-form inverse of the 2x2 mass matrix
    a = M + m
    b = m * l * np.cos(th)
    c = m * l * l + J_e
    det = a * c - b * b
    if lag:
        sth = np.sin(th)
        f1 = u / r + m * l * thd * thd * sth
        f2 = m * l * g * sth - u
    else:
        f1 = u / r
        f2 = m * l * g * th - u
    return v, (c * f1 - b * f2) / det, thd, (a * f2 - b * f1) / det


@numba.njit(cache=True)
def _rhs_kernel(x, u, pr, lag, out):  # type: ignore[no-untyped-def]
    for i in range(x.shape[1]):
        d0, d1, d2, d3 = _rhs_point(
            x[0, i], x[1, i], x[2, i], x[3, i], u[i], pr[0], pr[1], pr[2], pr[3], pr[4], pr[5], lag
        )
        out[0, i] = d0
        out[1, i] = d1
        out[2, i] = d2
        out[3, i] = d3


def segway_rhs(
    x: ArrayLike, u: ArrayLike, params: SegwayParams | None = None, model: str = "paper"
) -> Array:
    """``dx/dt = F(x, u)`` of eq. (24), a compiled loop (numba).

    Parameters
    ----------
    x : array_like, shape (4, *b)
        States, state index first.
    u : array_like, shape (1, *b) or b
        Wheel torque (N m).
    params : SegwayParams, optional
    model : {"paper", "lagrangian"}

    Returns
    -------
    ndarray, shape (4, *b)
    """
    p = SegwayParams() if params is None else params
    lag = _check_model(model) == 1
    xa = np.asarray(x, dtype=float)
    if xa.ndim == 0 or xa.shape[0] != 4:
        raise ValueError(f"`x` must have shape (4, ...), got {xa.shape}")
    batch = xa.shape[1:]
    ua = np.asarray(u, dtype=float)
    if ua.shape == (1,) + batch:
        ua = ua[0]
    ua = np.broadcast_to(ua, batch)
    xf = np.ascontiguousarray(xa.reshape(4, -1))
    uf = np.ascontiguousarray(ua.reshape(-1))
    out = np.empty_like(xf)
    _rhs_kernel(xf, uf, p.as_array(), lag, out)
    return out.reshape(xa.shape)


def linearize(
    params: SegwayParams | None = None, model: str = "paper"
) -> tuple[Array, Array]:
    """Analytic linearization ``x' = A x + B u`` about the upright equilibrium ``x = 0, u = 0``.

    Both models share it (``sin(theta) ~ theta``, ``theta_dot^2`` is second order).

    Returns
    -------
    A : ndarray, shape (4, 4)
    B : ndarray, shape (4, 1)
    """
    p = SegwayParams() if params is None else params
    _check_model(model)
    a = p.M + p.m
    b = p.m * p.l
    c = p.m * p.l**2 + p.J_e
    det = a * c - b * b
    k = p.m * p.l * p.g  # d(gravity torque)/d(theta) at 0
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 2] = -b * k / det
    A[3, 2] = a * k / det
    B = np.zeros((4, 1))
    B[1, 0] = (c / p.r + b) / det
    B[3, 0] = (-b / p.r - a) / det
    return A, B


def lqr_gain(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> Array:
    """Continuous LQR gain ``K_lqr = R^{-1} B^T P`` (``u = -K_lqr x``), from the CARE.

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    Q : array_like, shape (n, n)
        Symmetric positive semidefinite.
    R : array_like, shape (m, m)
        Symmetric positive definite.

    Returns
    -------
    ndarray, shape (m, n)
    """
    A_ = np.atleast_2d(np.asarray(A, dtype=float))
    B_ = np.asarray(B, dtype=float)
    if B_.ndim == 1:
        B_ = B_[:, None]
    Q_ = np.atleast_2d(np.asarray(Q, dtype=float))
    R_ = np.atleast_2d(np.asarray(R, dtype=float))
    n = A_.shape[0]
    if A_.shape != (n, n):
        raise ValueError(f"`A` must be square, got {A_.shape}")
    if B_.shape[0] != n:
        raise ValueError(f"`B` must have {n} rows, got {B_.shape}")
    if Q_.shape != (n, n):
        raise ValueError(f"`Q` must have shape {(n, n)}, got {Q_.shape}")
    if R_.shape != (B_.shape[1], B_.shape[1]):
        raise ValueError(f"`R` must have shape {(B_.shape[1],) * 2}, got {R_.shape}")
    P = scipy.linalg.solve_continuous_are(A_, B_, Q_, R_)
    return np.asarray(np.linalg.solve(R_, B_.T @ P))


def sat(z: ArrayLike, eta: float) -> Array:
    """The symmetric saturation ``Sat_eta(z) = clip(z, -eta, eta)`` of eq. (25)."""
    return np.clip(np.asarray(z, dtype=float), -eta, eta)


@dataclass(frozen=True, eq=False)
class LegacyController:
    """The legacy LQR controller of eq. (25).

    ``u0 = K1 Sat_eta(s - s_des) + K2 v + K3 theta + K4 theta_dot``, with ``K = -K_lqr``.

    Parameters
    ----------
    K : array_like, shape (4,)
        Gains in eq. (25)'s sign (``K = -K_lqr``).
    eta : float
        Saturation range of the position error (m), positive.
    s_des : float
        Destination (m).

    Notes
    -----
    Callable state-first: ``x`` of shape ``(4, *b)`` gives ``u0`` of shape ``(1, *b)``.
    """

    K: Array
    eta: float
    s_des: float
    _K: tuple[float, float, float, float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float).reshape(-1)
        if K.shape != (4,) or not np.all(np.isfinite(K)):
            raise ValueError(f"`K` must be 4 finite gains, got {self.K!r}")
        if not (np.isfinite(self.eta) and self.eta > 0):
            raise ValueError(f"`eta` must be positive, got {self.eta!r}")
        if not np.isfinite(self.s_des):
            raise ValueError(f"`s_des` must be finite, got {self.s_des!r}")
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "_K", tuple(float(k) for k in K))

    @classmethod
    def from_lqr(
        cls,
        Q: ArrayLike,
        R: ArrayLike,
        *,
        eta: float,
        s_des: float,
        params: SegwayParams | None = None,
        model: str = "paper",
    ) -> LegacyController:
        """Gains from the Riccati equation of the linearized dynamics (eq. 25)."""
        A, B = linearize(params, model)
        K_lqr = lqr_gain(A, B, Q, R)
        return cls(K=-K_lqr[0], eta=eta, s_des=s_des)

    def __call__(self, x: ArrayLike) -> Array:
        xa = np.asarray(x, dtype=float)
        if xa.ndim == 0 or xa.shape[0] != 4:
            raise ValueError(f"`x` must have shape (4, ...), got {xa.shape}")
        k1, k2, k3, k4 = self._K
        # eq. (25)
        u = k1 * sat(xa[0] - self.s_des, self.eta) + k2 * xa[1] + k3 * xa[2] + k4 * xa[3]
        return np.asarray(u)[None]


@dataclass(frozen=True)
class Obstacle:
    """A disc ``X_obs`` in the (horizontal, vertical) plane of the pole tip (eq. 27).

    Parameters
    ----------
    center : tuple of float
        ``(x_c, y_c)`` (m).
    radius : float
        Positive (m).
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        c = tuple(float(v) for v in np.asarray(self.center, dtype=float).reshape(-1))
        if len(c) != 2 or not all(np.isfinite(c)):
            raise ValueError(f"`center` must be 2 finite numbers, got {self.center!r}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"`radius` must be positive, got {self.radius!r}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "radius", float(self.radius))


def _states(x: ArrayLike) -> Array:
    xa = np.asarray(x, dtype=float)
    if xa.ndim == 0 or xa.shape[0] != 4:
        raise ValueError(f"`x` must have shape (4, ...), got {xa.shape}")
    return xa


def pole_tip(x: ArrayLike, params: SegwayParams | None = None) -> Array:
    """Position of the pole tip ``z(x)`` (eq. 27).

    ``z = [s + L sin(theta + theta0) + r cos(theta), r + L cos(theta + theta0) - r sin(theta)]``.

    Parameters
    ----------
    x : array_like, shape (4, *b)

    Returns
    -------
    ndarray, shape (2, *b)
    """
    p = SegwayParams() if params is None else params
    xa = _states(x)
    s, th = xa[0], xa[2]
    return np.stack(
        [
            s + p.L * np.sin(th + p.theta0) + p.r * np.cos(th),
            p.r + p.L * np.cos(th + p.theta0) - p.r * np.sin(th),
        ],
        axis=0,
    )


def obstacle_signed_distance(
    x: ArrayLike, obstacle: Obstacle, params: SegwayParams | None = None
) -> Array:
    """Signed distance of the pole tip to the obstacle disc, negative inside.

    Parameters
    ----------
    x : array_like, shape (4, *b)
    obstacle : Obstacle

    Returns
    -------
    ndarray, shape b
        ``|z(x) - center| - radius`` (m).
    """
    z = pole_tip(x, params)
    cx, cy = obstacle.center
    return np.asarray(np.hypot(z[0] - cx, z[1] - cy) - obstacle.radius)


def in_danger(
    x: ArrayLike,
    obstacle: Obstacle,
    theta_max: float,
    *,
    margin: float = 0.0,
    theta_margin: float | None = None,
    params: SegwayParams | None = None,
) -> NDArray[np.bool_]:
    """Membership of the danger set ``X_d`` of eq. (27), optionally inflated.

    ``x`` is dangerous when the pole tip lies in the obstacle disc (radius inflated by
    ``margin``) or ``|theta| > theta_max - theta_margin``.

    Parameters
    ----------
    x : array_like, shape (4, *b)
    obstacle : Obstacle
    theta_max : float
        Pitch bound (rad), positive.
    margin : float, default 0
        Safety margin (m), non-negative: the obstacle radius grows by ``margin``; used on the
        grid so that a node-wise danger set covers the continuous one.
    theta_margin : float, optional
        Deflation of ``theta_max`` (rad); by default ``margin / (L + r)``, the pitch change
        that moves the tip by about ``margin``.

    Returns
    -------
    ndarray of bool, shape b
    """
    p = SegwayParams() if params is None else params
    if not (np.isfinite(theta_max) and theta_max > 0):
        raise ValueError(f"`theta_max` must be positive, got {theta_max!r}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"`margin` must be non-negative, got {margin!r}")
    dth = margin / (p.L + p.r) if theta_margin is None else float(theta_margin)
    if not (np.isfinite(dth) and dth >= 0):
        raise ValueError(f"`theta_margin` must be non-negative, got {theta_margin!r}")
    xa = _states(x)
    d = obstacle_signed_distance(xa, obstacle, p)
    return np.asarray((d < margin) | (np.abs(xa[2]) > theta_max - dth))
