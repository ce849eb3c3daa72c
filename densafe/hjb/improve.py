"""Policy improvement: minimize the upwind Hamiltonian over the input box (eq. 20).

The upwind Hamiltonian at node I for input u is (MATH.md, "policy improvement")

.. math::

    H_I(u) = C(x_I, u) + \\sum_k \\max(f_k(u), 0) D_k^+ V - \\max(-f_k(u), 0) D_k^- V,

with ``f = F(x_I, u)``. Using this form, not a central gradient, makes policy iteration
monotone.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numba
import numpy as np
from numpy.typing import NDArray

from densafe.problem import ControlAffine, Cost, Dynamics, QuadraticCost

__all__ = ["upwind_hamiltonian", "improve_affine_quadratic", "improve_by_search"]

Array = NDArray[np.float64]


def upwind_hamiltonian(cost: Array | float, drift: Array, Dp: Array, Dm: Array) -> Array:
    """``C + sum_k max(f_k,0) D_k^+ V + min(f_k,0) D_k^- V``; drift, Dp, Dm ``(n, *b)``."""
    return cost + np.sum(np.maximum(drift, 0.0) * Dp + np.minimum(drift, 0.0) * Dm, axis=0)


def improve_affine_quadratic(
    x: Array,
    dynamics: ControlAffine,
    cost: QuadraticCost,
    Dp: Array,
    Dm: Array,
    u_lo: Array,
    u_hi: Array,
    current: Array | None = None,
) -> Array:
    """Exact minimizer of the upwind Hamiltonian for ``f(x) + g(x) u`` and a quadratic cost.

    For scalar u, ``H(u)`` is piecewise quadratic with breakpoints where some
    ``f_k(u) = 0``; on each piece the sign pattern is fixed, so the minimizer is the clipped
    stationary point. Every piece is tried and the best kept: the result is the exact
    minimizer over ``[u_lo, u_hi]``.

    For ``m > 1`` each of the ``2^n`` sign patterns gives a quadratic whose box-clipped
    minimizer is a candidate; the candidates, the box corners and ``current`` are compared
    on the true ``H``. This is exact where ``H`` is a single quadratic with diagonal ``R``
    and never increases ``H`` over ``current``, but where ``H`` is not convex it is a
    descent step, not a proven global minimizer (policy iteration stays monotone).

    Parameters
    ----------
    x : ndarray, shape (n, *b)
    Dp, Dm : ndarray, shape (n, *b)
        Forward and backward differences of V.
    u_lo, u_hi : ndarray, shape (m,)
    current : ndarray, shape (m, *b), optional
        The present policy, a fallback candidate.

    Returns
    -------
    ndarray, shape (m, *b)
    """
    a = np.asarray(dynamics.drift(x), dtype=float)
    G = np.asarray(dynamics.input_matrix(x), dtype=float)  # (n, m, *b)
    n = x.shape[0]
    m = G.shape[1]
    ref = cost.ref(x)
    c0 = cost.state_part(x)
    R = cost.R

    def H(u: Array) -> Array:
        f = a + np.einsum("ij...,j...->i...", G, u)
        d = u - ref
        return c0 + np.einsum("i...,ij,j...->...", d, R, d) + upwind_hamiltonian(0.0, f, Dp, Dm)

    if m == 1:
        return _scalar_pieces(a, G[:, 0], ref[0], c0, float(R[0, 0]), Dp, Dm, u_lo[0], u_hi[0])[
            None
        ]

    Rinv = np.linalg.inv(R)
    cands: list[Array] = []
    for signs in itertools.product((True, False), repeat=n):
        D = np.stack([Dp[k] if signs[k] else Dm[k] for k in range(n)])
        grad_lin = np.einsum("ij...,i...->j...", G, D)  # sum_k g_kj D_k, shape (m, *b)
        u = ref - 0.5 * np.einsum("ij,j...->i...", Rinv, grad_lin)
        cands.append(np.clip(u, _b(u_lo, u), _b(u_hi, u)))
    for corner in itertools.product(*[(u_lo[j], u_hi[j]) for j in range(m)]):
        c = np.asarray(corner).reshape((m,) + (1,) * (ref.ndim - 1))
        cands.append(np.broadcast_to(c, ref.shape))
    if current is not None:
        cands.append(current)
    return _best_of(cands, H)


def _best_of(candidates: list[Array], H: Callable[[Array], Array]) -> Array:
    """Node by node, the candidate input ``(m, *b)`` with the smallest ``H`` (first on ties)."""
    best = np.array(candidates[0], dtype=float)
    best_h = H(candidates[0])
    for u in candidates[1:]:
        h = H(u)
        better = h < best_h
        best = np.where(better[None], u, best)
        best_h = np.where(better, h, best_h)
    return best


def _b(v: Array, like: Array) -> Array:
    return v.reshape((-1,) + (1,) * (like.ndim - 1))


def _scalar_pieces(
    a: Array, b: Array, ref: Array, c0: Array, R: float, Dp: Array, Dm: Array, lo: float, hi: float
) -> Array:
    """Exact scalar-input minimization over the pieces cut by the breakpoints -a_k / b_k."""
    n = a.shape[0]
    shape = a.shape[1:]

    def flat(z: Array) -> Array:
        return np.ascontiguousarray(np.broadcast_to(z, (n,) + shape).reshape(n, -1))

    def flat1(z: Array) -> Array:
        return np.ascontiguousarray(np.broadcast_to(z, shape).reshape(-1))

    out = np.empty(int(np.prod(shape)) if shape else 1)
    _pieces_kernel(flat(a), flat(b), flat1(ref), flat1(c0), float(R), flat(Dp), flat(Dm),
                   float(lo), float(hi), out)
    return out.reshape(shape)


@numba.njit(cache=True)
def _pieces_kernel(a, b, ref, c0, R, Dp, Dm, lo, hi, out):  # type: ignore[no-untyped-def]
    n, N = a.shape
    edges = np.empty(n + 2)
    for i in range(N):
        # breakpoints where some f_k(u) = a_k + b_k u changes sign, clipped, sorted
        m = 0
        edges[0] = lo
        for k in range(n):
            bk = b[k, i]
            if bk != 0.0:
                e = min(max(-a[k, i] / bk, lo), hi)
                j = m + 1  # insertion sort into edges[1 : m + 2]
                while j > 1 and edges[j - 1] > e:
                    edges[j] = edges[j - 1]
                    j -= 1
                edges[j] = e
                m += 1
        edges[m + 1] = hi
        best_u = lo
        best_h = np.inf
        for p in range(m + 1):
            left = edges[p]
            right = edges[p + 1]
            mid = 0.5 * (left + right)
            slope = 0.0
            for k in range(n):
                if a[k, i] + b[k, i] * mid > 0.0:  # the sign pattern of this piece
                    slope += b[k, i] * Dp[k, i]
                else:
                    slope += b[k, i] * Dm[k, i]
            u = min(max(ref[i] - slope / (2.0 * R), left), right)
            h = c0[i] + R * (u - ref[i]) ** 2
            for k in range(n):
                f = a[k, i] + b[k, i] * u
                if f > 0.0:
                    h += f * Dp[k, i]
                else:
                    h += f * Dm[k, i]
            if h < best_h:
                best_h = h
                best_u = u
        out[i] = best_u


def improve_by_search(
    x: Array,
    dynamics: Dynamics,
    cost: Cost,
    Dp: Array,
    Dm: Array,
    candidates: Array,
    current: Array | None = None,
) -> Array:
    """Minimize the upwind Hamiltonian over a finite set of inputs, node by node.

    Parameters
    ----------
    candidates : ndarray, shape (c, m)
        Inputs to try at every node (e.g. a lattice of the box).
    current : ndarray, shape (m, *b), optional
        Also tried, so the step never increases ``H`` over the present policy.

    Returns
    -------
    ndarray, shape (m, *b)
    """
    batch = x.shape[1:]
    m = candidates.shape[1]
    trial: list[Array] = [
        np.ascontiguousarray(np.broadcast_to(c.reshape((m,) + (1,) * len(batch)), (m,) + batch))
        for c in candidates
    ]
    if current is not None:
        trial.append(current)

    def H(u: Array) -> Array:
        c = np.asarray(cost(x, u), dtype=float)
        return upwind_hamiltonian(c, np.asarray(dynamics(x, u), dtype=float), Dp, Dm)

    return _best_of(trial, H)
