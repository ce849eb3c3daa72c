"""Policy improvement: minimize the upwind Hamiltonian over the input box (eq. 20).

The upwind Hamiltonian at node I for input u is (MATH.md, "policy improvement")

.. math::

    H_I(u) = C(x_I, u) + \\sum_k \\max(f_k(u), 0) D_k^+ V - \\max(-f_k(u), 0) D_k^- V,

with ``f = F(x_I, u)``. Using this form, not a central gradient, makes policy iteration
monotone.

Three ways to minimize it, from the most to the least structure:

- **Exact, affine-quadratic.** When ``F(x, u) = a(x) + G(x) w`` and
  ``C(x, u) = c_0(x) + g(x) . w + w^T R(x) w`` (``w = u - u_c``, ``u_c`` the centre of the
  box), ``H`` is piecewise quadratic in ``u``, cut where some ``f_k`` changes sign
  (:func:`improve_model`). A :class:`~densafe.problem.ControlAffine` /
  :class:`~densafe.problem.QuadraticCost` pair gives this form directly
  (:meth:`AffineQuadraticModel.from_typed`); for plain callables
  :func:`probe_affine_quadratic` recovers it by evaluating ``F`` and ``C`` at a few inputs.
- **Lattice search** (:func:`search_inputs` on :func:`hamiltonian_from_value`) over a finite set of
  inputs.
- **Refinement** (:func:`refine_inputs`) of a lattice minimizer by vectorized golden-section
  search per input axis, inside the neighbouring lattice cells.

Every path compares its result with the present policy on the true ``H`` (or takes the
exact minimizer), so ``H`` never increases and policy iteration stays monotone.

References
----------
J. Kiefer, "Sequential minimax search for a maximum", Proc. AMS 4 (1953) (golden section).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from densafe.errors import InvalidInput
from densafe.problem import ControlAffine, Cost, Dynamics, QuadraticCost

__all__ = [
    "AffineQuadraticModel",
    "CompactField",
    "CompactModel",
    "GridWalk",
    "ProbeResult",
    "hamiltonian_from_value",
    "improve_compact",
    "improve_affine_quadratic",
    "improve_model",
    "input_lattice",
    "probe_affine_quadratic",
    "refine_inputs",
    "search_inputs",
    "upwind_hamiltonian",
]

Array = NDArray[np.float64]
_INVPHI = (math.sqrt(5.0) - 1.0) / 2.0  # golden-section ratio, 0.618...


def upwind_hamiltonian(cost: Array | float, drift: Array, Dp: Array, Dm: Array) -> Array:
    """``C + sum_k max(f_k,0) D_k^+ V + min(f_k,0) D_k^- V``; drift, Dp, Dm ``(n, *b)``."""
    result: Array = cost + np.sum(
        np.maximum(drift, 0.0) * Dp + np.minimum(drift, 0.0) * Dm, axis=0)
    return result


# ------------------------------------------------------------ the affine-quadratic form
@dataclass(frozen=True, eq=False)
class AffineQuadraticModel:
    """Drift and cost affine and quadratic in the input, node by node (flattened).

    With ``w = u - origin``:

    .. math::

        F(x_I, u) = a_I + G_I w, \\qquad C(x_I, u) = c_{0,I} + g_I \\cdot w + w^T R_I w.

    Attributes
    ----------
    origin : ndarray, shape (m,)
        The expansion point ``u_c`` (the centre of the input box).
    a : ndarray, shape (n, N)
    G : ndarray, shape (n, m, N)
    c0 : ndarray, shape (N,)
    g : ndarray, shape (m, N)
    R : ndarray, shape (m, m, N)
        Symmetric, positive definite at every node for ``m > 1``, ``>= 0`` for ``m = 1``.
    shape : tuple of int
        The node batch shape ``b``, ``prod(b) = N``.
    """

    origin: Array
    a: Array
    G: Array
    c0: Array
    g: Array
    R: Array
    shape: tuple[int, ...]

    @property
    def n_inputs(self) -> int:
        return int(self.G.shape[1])

    @classmethod
    def from_typed(
        cls, x: Array, dynamics: ControlAffine, cost: QuadraticCost, u_lo: Array, u_hi: Array
    ) -> AffineQuadraticModel:
        """The model of ``f(x) + g(x) u`` and ``c(x) + (u - r(x))^T R (u - r(x))``.

        Parameters
        ----------
        x : ndarray, shape (n, *b)
        u_lo, u_hi : ndarray, shape (m,)
        """
        shape = x.shape[1:]
        n = x.shape[0]
        N = int(np.prod(shape)) if shape else 1
        b = 0.5 * (np.asarray(u_lo, dtype=float) + np.asarray(u_hi, dtype=float))
        m = b.size
        G_raw = np.asarray(dynamics.input_matrix(x), dtype=float)
        f_raw = np.asarray(dynamics.drift(x), dtype=float)
        try:
            G = np.ascontiguousarray(np.broadcast_to(G_raw, (n, m) + shape).reshape(n, m, N))
            f = np.broadcast_to(f_raw, (n,) + shape).reshape(n, N)
        except ValueError:
            raise InvalidInput(
                f"`dynamics.input_matrix(x)` and `dynamics.drift(x)` must have shapes "
                f"{(n, m) + shape} and {(n,) + shape}, got {G_raw.shape} and {f_raw.shape}"
            ) from None
        a = f + np.einsum("kjN,j->kN", G, b)
        R = np.asarray(cost.R, dtype=float)
        d = b[:, None] - cost.ref(x).reshape(m, N)  # u - r = w + (u_c - r)
        g = 2.0 * (R @ d)
        c0 = np.broadcast_to(cost.state_part(x), shape).reshape(N) + np.einsum(
            "iN,ij,jN->N", d, R, d
        )
        Rn = np.ascontiguousarray(np.broadcast_to(R[:, :, None], (m, m, N)))
        return cls(b, np.ascontiguousarray(a), G, np.ascontiguousarray(c0), g, Rn, shape)

    @cached_property
    def R_inv(self) -> Array:
        """``R_I^{-1}``, shape (m, m, N) (``m > 1`` only)."""
        return np.ascontiguousarray(np.moveaxis(np.linalg.inv(np.moveaxis(self.R, -1, 0)), 0, -1))

    def hamiltonian(self, w: Array, Dp: Array, Dm: Array) -> Array:
        """``H`` at inputs ``origin + w``; ``w`` (m, N), ``Dp, Dm`` (n, N) -> (N,)."""
        f = self.a + np.einsum("kjN,jN->kN", self.G, w)
        c = self.c0 + np.einsum("jN,jN->N", self.g, w) + np.einsum("iN,ijN,jN->N", w, self.R, w)
        return upwind_hamiltonian(c, f, Dp, Dm)


def improve_model(
    model: AffineQuadraticModel,
    Dp: Array,
    Dm: Array,
    u_lo: Array,
    u_hi: Array,
    current: Array | None = None,
) -> Array:
    """Minimize the upwind Hamiltonian of an affine-quadratic model over ``[u_lo, u_hi]``.

    For scalar u, ``H(u)`` is piecewise quadratic with breakpoints where some
    ``f_k(u) = 0``; on each piece the sign pattern is fixed, so the minimizer is the clipped
    stationary point (``R_I > 0``) or an end of the piece (``R_I = 0``). Every piece is tried
    and the best kept: the result is the exact minimizer over the box.

    For ``m > 1`` each of the ``2^n`` sign patterns gives a quadratic whose box-clipped
    stationary point is a candidate; the candidates, the box corners and ``current`` are
    compared on the true ``H``. This is exact where ``H`` is a single quadratic with
    diagonal ``R`` and never increases ``H`` over ``current``; elsewhere it is a descent
    step, not a proven global minimizer (policy iteration stays monotone).

    Parameters
    ----------
    model : AffineQuadraticModel
    Dp, Dm : ndarray, shape (n, *b)
        Forward and backward differences of V.
    u_lo, u_hi : ndarray, shape (m,)
    current : ndarray, shape (m, *b), optional
        The present policy, a fallback candidate (``m > 1``).

    Returns
    -------
    ndarray, shape (m, *b)
    """
    n, m, N = model.G.shape
    shape = model.shape
    dp = np.ascontiguousarray(np.asarray(Dp, dtype=float).reshape(n, N))
    dm = np.ascontiguousarray(np.asarray(Dm, dtype=float).reshape(n, N))
    wlo = np.asarray(u_lo, dtype=float) - model.origin
    whi = np.asarray(u_hi, dtype=float) - model.origin
    if m == 1:
        out = np.empty(N)
        _pieces_kernel(model.a, np.ascontiguousarray(model.G[:, 0]), model.g[0],
                       np.ascontiguousarray(model.R[0, 0]), dp, dm, float(wlo[0]),
                       float(whi[0]), out)
        result: Array = (out + model.origin[0]).reshape((1,) + shape)
        return result

    def H(w: Array) -> Array:
        return model.hamiltonian(w, dp, dm)

    cands: list[Array] = []
    if current is not None:
        cands.append(np.asarray(current, dtype=float).reshape(m, N) - model.origin[:, None])
    Rinv = model.R_inv
    for signs in itertools.product((True, False), repeat=n):
        D = np.where(np.asarray(signs)[:, None], dp, dm)
        lin = model.g + np.einsum("kjN,kN->jN", model.G, D)  # dH/dw = lin + 2 R w
        w = -0.5 * np.einsum("ijN,jN->iN", Rinv, lin)
        cands.append(np.clip(w, wlo[:, None], whi[:, None]))
    for corner in itertools.product(*[(wlo[j], whi[j]) for j in range(m)]):
        cands.append(np.broadcast_to(np.asarray(corner)[:, None], (m, N)))
    w_best, _ = _best_of(cands, H)
    return (w_best + model.origin[:, None]).reshape((m,) + shape)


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

    :func:`improve_model` on :meth:`AffineQuadraticModel.from_typed` (see there for what
    "exact" means for ``m > 1``). :func:`densafe.solve_hjb` builds the model once per solve.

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
    model = AffineQuadraticModel.from_typed(x, dynamics, cost, u_lo, u_hi)
    return improve_model(model, Dp, Dm, u_lo, u_hi, current)


def _best_of(candidates: Iterable[Array], H: Callable[[Array], Array]) -> tuple[Array, Array]:
    """Node by node, the candidate input with the smallest ``H`` (the first on ties).

    ``candidates`` may be a generator: one candidate is alive at a time. Non-finite ``H``
    counts as ``+inf``. Returns ``(best, H(best))``.
    """
    it = iter(candidates)
    first = next(it)
    best = np.array(first, dtype=float)
    best_h = _finite_or_inf(H(first))
    del first
    for u in it:
        h = _finite_or_inf(H(u))
        better = h < best_h
        np.copyto(best, u, where=better[None])
        np.copyto(best_h, h, where=better)
    return best, best_h


def _finite_or_inf(h: Array) -> Array:
    h = np.asarray(h, dtype=float)
    return np.where(np.isfinite(h), h, np.inf)


@numba.njit(cache=True)
def _pieces_node(ak, bk, gi, Ri, dp, dm, lo, hi, edges):  # type: ignore[no-untyped-def]
    """Scalar input, one node: exact minimizer of ``gi w + Ri w^2 + sum_k upwind(ak + bk w)``.

    ``ak, bk, dp, dm`` are ``(n,)``; ``edges`` is scratch of length ``n + 2``.
    """
    n = ak.size
    # breakpoints where some f_k(w) = a_k + b_k w changes sign, clipped, sorted
    m = 0
    edges[0] = lo
    for k in range(n):
        b = bk[k]
        if b != 0.0:
            e = min(max(-ak[k] / b, lo), hi)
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
        slope = gi
        for k in range(n):
            if ak[k] + bk[k] * mid > 0.0:  # the sign pattern of this piece
                slope += bk[k] * dp[k]
            else:
                slope += bk[k] * dm[k]
        # convex piece: the clipped stationary point; linear piece: its two ends
        n_c = 1 if Ri > 0.0 else 2
        for c in range(n_c):
            if Ri > 0.0:
                u = min(max(-slope / (2.0 * Ri), left), right)
            else:
                u = left if c == 0 else right
            h = gi * u + Ri * u * u
            for k in range(n):
                f = ak[k] + bk[k] * u
                if f > 0.0:
                    h += f * dp[k]
                else:
                    h += f * dm[k]
            if h < best_h:
                best_h = h
                best_u = u
    return best_u


@numba.njit(cache=True)
def _pieces_kernel(a, b, g, R, Dp, Dm, lo, hi, out):  # type: ignore[no-untyped-def]
    """Scalar input, per node: exact minimum of ``g w + R w^2 + sum_k upwind(a_k + b_k w)``.

    ``a, b, Dp, Dm`` are ``(n, N)``, ``g, R`` are ``(N,)``, ``R >= 0``; ``w`` in ``[lo, hi]``.
    """
    n, N = a.shape
    edges = np.empty(n + 2)
    ak = np.empty(n)
    bk = np.empty(n)
    dp = np.empty(n)
    dm = np.empty(n)
    for i in range(N):
        for k in range(n):
            ak[k] = a[k, i]
            bk[k] = b[k, i]
            dp[k] = Dp[k, i]
            dm[k] = Dm[k, i]
        out[i] = _pieces_node(ak, bk, g[i], R[i], dp, dm, lo, hi, edges)


# ------------------------------------------------------------------------- probing
@dataclass(frozen=True)
class ProbeResult:
    """What :func:`probe_affine_quadratic` found.

    Attributes
    ----------
    model : AffineQuadraticModel or None
        The recovered form, or None when the identities failed.
    message : str
        Why it failed, or how well the identities held.
    defect_dynamics, defect_cost : float
        Largest relative defect of the affine and quadratic identities (see the function).
    evaluations : int
        Calls of each of ``F`` and ``C``.
    """

    model: AffineQuadraticModel | None
    message: str
    defect_dynamics: float
    defect_cost: float
    evaluations: int


def probe_affine_quadratic(
    x: Array,
    dynamics: Dynamics,
    cost: Cost,
    u_lo: Array,
    u_hi: Array,
    *,
    rtol: float = 1e-8,
    samples: int = 4,
    seed: int = 0,
) -> ProbeResult:
    """Decide whether ``F`` is affine and ``C`` quadratic in ``u``, and recover both.

    With ``u_c`` the centre of the box and ``h_j`` its half-widths, ``F`` and ``C`` are
    evaluated at ``u_c``, at ``u_c +- h_j e_j`` (the faces of the box), at
    ``u_c + h_i e_i + h_j e_j`` for every pair ``i < j``, and at ``samples`` inputs drawn
    uniformly in the box independently at every node. Central differences give

    .. math::

        G_j = \\frac{F^+_j - F^-_j}{2 h_j}, \\quad g_j = \\frac{C^+_j - C^-_j}{2 h_j}, \\quad
        R_{jj} = \\frac{C^+_j + C^-_j - 2 C_0}{2 h_j^2},

    and ``R_ij`` from the pair points. The identities are then checked at every node:
    ``F^+_j + F^-_j - 2 F_0 = 0``, ``F`` at the pair points and the random points equal to
    ``a + G w``, ``C`` at the random points equal to ``c_0 + g.w + w^T R w``. A defect
    counts relative to the values' scale: component ``k`` of ``F`` against
    ``max |F_k|`` over all probes and nodes, ``C`` against ``max |C|``. All must be at most
    ``rtol``. Curvature must be usable: for ``m = 1``, ``R >= 0`` at every node (``|R|``
    within its resolution ``rtol max|C| / h^2`` counts as 0: a linear cost); for ``m > 1``,
    ``R`` positive definite at every node (smallest eigenvalue above that resolution).

    A passing probe is strong evidence, not a proof: a nonlinearity hidden from every
    probe point passes. Pass ``HJBSettings(improvement="search")`` to skip probing.

    Parameters
    ----------
    x : ndarray, shape (n, *b)
        The grid nodes.
    dynamics, cost : callable
        ``F(x, u) -> (n, *b)`` and ``C(x, u) -> b``, state-first.
    u_lo, u_hi : ndarray, shape (m,)
    rtol : float
        Tolerance of the identities, relative to the values' scale.
    samples : int
        Random inputs per node used to check the identities.
    seed : int
        Seed of the random inputs (the probe is deterministic).

    Returns
    -------
    ProbeResult
    """
    pr = _Probe(x, dynamics, cost, u_lo, u_hi)
    fault = pr.start() or pr.faces() or pr.pairs() or pr.random(samples, seed)
    if fault is not None:
        return pr.fail(fault)
    dF, nodeF, dC, nodeC = pr.relative_defects()
    at = _node_text(pr.shape)
    if not dF <= rtol:
        return pr.fail(f"F is not affine in u: relative defect {dF:.2g} > {rtol:g} at node "
                       f"{at(nodeF)}", dF, dC)
    if not dC <= rtol:
        return pr.fail(f"C is not quadratic in u: relative defect {dC:.2g} > {rtol:g} at node "
                       f"{at(nodeC)}", dF, dC)
    fault = pr.curvature(rtol, at)
    if fault is not None:
        return pr.fail(fault, dF, dC)
    model = AffineQuadraticModel(pr.origin, np.ascontiguousarray(pr.F0), pr.G,
                                 np.ascontiguousarray(pr.C0), pr.g, pr.R, pr.shape)
    return ProbeResult(
        model,
        f"F affine and C quadratic in u to relative defects {dF:.1e}, {dC:.1e} "
        f"({pr.n_eval} probe evaluations)",
        dF, dC, pr.n_eval,
    )


class _Probe:
    """The probe points of :func:`probe_affine_quadratic`, the coefficients they give and
    the largest defects of the identities so far.

    Each phase (:meth:`start`, :meth:`faces`, :meth:`pairs`, :meth:`random`) returns None,
    or the reason why ``F`` or ``C`` is not usable at a probe input. Only the largest
    absolute defect per component of ``F`` (and its node) and of ``C`` are kept, not
    full-grid defect arrays.
    """

    def __init__(self, x: Array, dynamics: Dynamics, cost: Cost, u_lo: Array,
                 u_hi: Array) -> None:
        lo = np.asarray(u_lo, dtype=float)
        hi = np.asarray(u_hi, dtype=float)
        self.x, self.dynamics, self.cost = x, dynamics, cost
        self.n = x.shape[0]
        self.shape: tuple[int, ...] = x.shape[1:]
        self.N = int(np.prod(self.shape)) if self.shape else 1
        self.m = lo.size
        self.origin = 0.5 * (lo + hi)
        self.half = 0.5 * (hi - lo)
        self.free = [j for j in range(self.m) if self.half[j] > 0]
        self.n_eval = 0
        n, m, N = self.n, self.m, self.N
        self.G = np.zeros((n, m, N))
        self.g = np.zeros((m, N))
        self.R = np.zeros((m, m, N))
        self.defF = np.full(n, -1.0)
        self.nodeF_k = np.zeros(n, dtype=np.int64)
        self.defC = [-1.0, 0.0]
        # set by start(): F and C at the centre, the scales of their values
        self.F0: Array
        self.C0: Array
        self.scale_F: Array
        self.scale_C: float

    def ev(self, w: Array) -> tuple[Array, Array] | str:
        """F, C at ``origin + w`` (w (m, N)), flattened, or a reason why not usable."""
        self.n_eval += 1
        u = (self.origin[:, None] + w).reshape((self.m,) + self.shape)
        F = np.asarray(self.dynamics(self.x, u), dtype=float)
        C = np.asarray(self.cost(self.x, u), dtype=float)
        if F.shape != self.x.shape or C.shape != self.shape:
            return "F or C returned a wrong shape at a probe input"
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(C))):
            return "F or C returned a non-finite value at a probe input in the box"
        return F.reshape(self.n, self.N), C.reshape(self.N)

    def fail(self, msg: str, dF: float = np.inf, dC: float = np.inf) -> ProbeResult:
        return ProbeResult(None, msg, dF, dC, self.n_eval)

    def unit(self, j: int, s: float) -> Array:
        w = np.zeros((self.m, self.N))
        w[j] = s
        return w

    def add_F(self, d: Array) -> None:
        k = np.argmax(d, axis=1)
        v = d[np.arange(self.n), k]
        new = v > self.defF
        self.defF[new] = v[new]
        self.nodeF_k[new] = k[new]

    def add_C(self, d: Array) -> None:
        k = int(np.argmax(d))
        if d[k] > self.defC[0]:
            self.defC[0], self.defC[1] = float(d[k]), k

    def scale(self, F: Array, C: Array) -> None:
        self.scale_F = np.maximum(self.scale_F, np.abs(F).max(axis=1))
        self.scale_C = max(self.scale_C, float(np.abs(C).max()))

    def start(self) -> str | None:
        """The centre of the box: ``F_0``, ``C_0`` and the first scales."""
        r0 = self.ev(np.zeros((self.m, self.N)))
        if isinstance(r0, str):
            return r0
        self.F0, self.C0 = r0
        self.scale_F = np.abs(self.F0).max(axis=1)
        self.scale_C = float(np.abs(self.C0).max())
        return None

    def faces(self) -> str | None:
        """``u_c +- h_j e_j``: ``G_j``, ``g_j``, ``R_jj`` and the defect of ``F``'s
        second difference."""
        F0, C0, half = self.F0, self.C0, self.half
        for j in self.free:
            rp, rm = self.ev(self.unit(j, half[j])), self.ev(self.unit(j, -half[j]))
            if isinstance(rp, str):
                return rp
            if isinstance(rm, str):
                return rm
            (Fp, Cp), (Fm, Cm) = rp, rm
            self.G[:, j] = (Fp - Fm) / (2 * half[j])
            self.g[j] = (Cp - Cm) / (2 * half[j])
            self.R[j, j] = (Cp + Cm - 2 * C0) / (2 * half[j] ** 2)
            self.add_F(np.abs(Fp + Fm - 2 * F0))
            self.scale_F = np.maximum(self.scale_F, np.maximum(np.abs(Fp).max(axis=1),
                                                               np.abs(Fm).max(axis=1)))
            self.scale_C = max(self.scale_C, float(np.abs(Cp).max()), float(np.abs(Cm).max()))
            del Fp, Fm, Cp, Cm, rp, rm
        return None

    def pairs(self) -> str | None:
        """``u_c + h_i e_i + h_j e_j``, ``i < j``: ``R_ij`` and the defect of ``F``."""
        F0, C0, half, G, g, R = self.F0, self.C0, self.half, self.G, self.g, self.R
        for i, j in itertools.combinations(self.free, 2):
            w = self.unit(i, half[i]) + self.unit(j, half[j])
            r = self.ev(w)
            if isinstance(r, str):
                return r
            Fij, Cij = r
            self.add_F(np.abs(Fij - F0 - G[:, i] * half[i] - G[:, j] * half[j]))
            R[i, j] = R[j, i] = (
                Cij - C0 - g[i] * half[i] - g[j] * half[j] - R[i, i] * half[i] ** 2
                - R[j, j] * half[j] ** 2
            ) / (2 * half[i] * half[j])
            self.scale(Fij, Cij)
            del Fij, Cij, r
        return None

    def random(self, samples: int, seed: int) -> str | None:
        """``samples`` uniform inputs per node: the defects of ``F`` and ``C``."""
        rng = np.random.default_rng(seed)
        for _ in range(samples):
            w = rng.uniform(-1.0, 1.0, (self.m, self.N)) * self.half[:, None]
            r = self.ev(w)
            if isinstance(r, str):
                return r
            Fs, Cs = r
            self.add_F(np.abs(Fs - self.F0 - np.einsum("kjN,jN->kN", self.G, w)))
            pred = self.C0 + np.einsum("jN,jN->N", self.g, w) + np.einsum(
                "iN,ijN,jN->N", w, self.R, w)
            self.add_C(np.abs(Cs - pred))
            self.scale(Fs, Cs)
            del Fs, Cs, r, pred, w
        return None

    def relative_defects(self) -> tuple[float, int, float, int]:
        """``(dF, node, dC, node)``: component ``k`` of F against ``max|F_k|``, C against
        ``max|C|``."""
        tiny = np.finfo(float).tiny
        dF, nodeF = 0.0, 0
        relF = self.defF / np.maximum(self.scale_F, tiny)
        if relF.size and float(relF.max()) > 0.0:
            k = int(np.argmax(relF))
            dF, nodeF = float(relF[k]), int(self.nodeF_k[k])
        dC, nodeC = 0.0, 0
        if self.defC[0] > 0.0:
            dC, nodeC = float(self.defC[0]) / max(self.scale_C, tiny), int(self.defC[1])
        return dF, nodeF, dC, nodeC

    def curvature(self, rtol: float, at: Callable[[int], str]) -> str | None:
        """Check ``R`` to the resolution of the second differences (and set a fixed input's
        ``R_jj`` to 1, a linear cost's ``|R| <= resolution`` to 0); None when usable."""
        R, free, m = self.R, self.free, self.m
        for j in range(m):
            if j not in free:
                R[j, j] = 1.0  # a fixed input: w_j = 0 is forced by the box, any R_jj > 0 will do
        if not free:
            return None
        tiny = np.finfo(float).tiny
        res_R = rtol * max(self.scale_C, tiny) / float(np.min(self.half[free]) ** 2)
        if m == 1:
            if np.any(R[0, 0] < -res_R):
                k = int(np.argmin(R[0, 0]))
                return f"C is concave in u at node {at(k)} (R = {R[0, 0, k]:.3g})"
            R[0, 0] = np.where(np.abs(R[0, 0]) <= res_R, 0.0, R[0, 0])
        else:
            sub = np.moveaxis(R[np.ix_(free, free)], -1, 0)
            lam = np.linalg.eigvalsh(sub)[:, 0]
            if np.any(lam <= res_R):
                k = int(np.argmin(lam))
                return (f"C is not strictly convex in u at node {at(k)} (smallest "
                        f"eigenvalue of R {lam[k]:.3g}): the exact step for m > 1 needs "
                        f"R positive definite")
        return None


def _node_text(shape: tuple[int, ...]) -> Callable[[int], str]:
    def at(k: int) -> str:
        return str(tuple(int(i) for i in np.unravel_index(k, shape))) if shape else "()"

    return at


# -------------------------------------------------------------------------- search
def input_lattice(u_lo: Array, u_hi: Array, n: int) -> Array:
    """``n`` evenly spaced inputs per axis of the box (one on a degenerate axis).

    Returns
    -------
    ndarray, shape (c, m)
    """
    lo = np.asarray(u_lo, dtype=float)
    hi = np.asarray(u_hi, dtype=float)
    axes = [np.linspace(lo[j], hi[j], n) if hi[j] > lo[j] else np.array([lo[j]])
            for j in range(lo.size)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in mesh], axis=1)


def search_inputs(H: Callable[[Array], Array], batch: tuple[int, ...], candidates: Array,
                  current: Array | None) -> Array:
    """Minimize ``H`` over the inputs ``candidates`` (c, m), node by node on ``batch``;
    ``current`` (m, *batch), when given, is tried first and kept on ties, so the step never
    increases ``H`` over the present policy. The lattice inputs are made one at a time."""
    m = candidates.shape[1]

    def trials() -> Iterable[Array]:
        if current is not None:
            yield np.asarray(current, dtype=float)
        for c in candidates:
            yield np.ascontiguousarray(
                np.broadcast_to(c.reshape((m,) + (1,) * len(batch)), (m,) + batch))

    best, _ = _best_of(trials(), H)
    return best


def refine_inputs(H: Callable[[Array], Array], start: Array, u_lo: Array, u_hi: Array,
                  step: Array, tol: Array, sweeps: int) -> Array:
    """Refine inputs by golden-section search per input axis, never increasing ``H``.

    Axis by axis (``sweeps`` passes over the axes), ``H`` is minimized over
    ``u_j in [start_j - step_j, start_j + step_j]`` clipped to the box ``[u_lo, u_hi]``, the
    other inputs held, by golden-section search on all nodes at once (one evaluation of
    ``H`` per section step) until the bracket is narrower than ``tol_j``. When ``start`` is
    a lattice minimizer of ``H`` with lattice spacing ``step``, the bracket holds a local
    minimizer and the result is within ``tol_j / 2`` of one where ``H`` is unimodal in the
    bracket. A node keeps its ``start`` input unless the search finds a strictly smaller
    ``H``.
    """
    u = np.array(start, dtype=float)
    h_u = _finite_or_inf(H(u))
    m = u.shape[0]
    for _ in range(sweeps):
        for j in range(m):
            if not (u_hi[j] > u_lo[j] and step[j] > 0 and tol[j] > 0):
                continue
            a = np.maximum(u[j] - step[j], u_lo[j])
            b = np.minimum(u[j] + step[j], u_hi[j])
            iters = max(0, math.ceil(math.log(tol[j] / (2.0 * step[j])) / math.log(_INVPHI)))

            def Hj(v: Array, j: int = j) -> Array:
                w = u.copy()
                w[j] = v
                return _finite_or_inf(H(w))

            c = b - _INVPHI * (b - a)
            d = a + _INVPHI * (b - a)
            hc, hd = Hj(c), Hj(d)
            for _ in range(iters):
                left = hc < hd  # a minimizer lies in [a, d]
                a = np.where(left, a, c)
                b = np.where(left, d, b)
                c_new = np.where(left, b - _INVPHI * (b - a), d)
                d_new = np.where(left, c, a + _INVPHI * (b - a))
                hp = Hj(np.where(left, c_new, d_new))
                hc, hd = np.where(left, hp, hd), np.where(left, hc, hp)
                c, d = c_new, d_new
            v = np.where(hc < hd, c, d)
            hv = np.minimum(hc, hd)
            better = hv < h_u
            u[j] = np.where(better, v, u[j])
            h_u = np.where(better, hv, h_u)
    return u


# ------------------------------------------------- fused kernels on V (solve_hjb's path)
# solve_hjb never forms D^+ V, D^- V: the kernels below take the one-sided differences of
# V node by node (periodic axes wrap, bounded ones drop the missing neighbour, the same
# arithmetic as :func:`densafe.hjb.operator.forward_backward_differences`), and read each
# coefficient of the model from a *compact field*: stored only along the grid axes on which
# it varies (the Segway's ``G`` depends on theta alone, a typed ``R`` on nothing).
@dataclass(frozen=True, eq=False)
class GridWalk:
    """What the fused kernels need of a grid: shape, strides, periodic flags, spacing.

    Attributes
    ----------
    shape, strides : ndarray of int64, shape (d,)
    periodic : ndarray of bool, shape (d,)
    spacing : ndarray, shape (d,)
    """

    shape: NDArray[np.int64]
    strides: NDArray[np.int64]
    periodic: NDArray[np.bool_]
    spacing: Array

    @classmethod
    def of(cls, grid: Any) -> GridWalk:
        _, dx, shape, strides, periodic = grid.kernel_constants()
        return cls(np.ascontiguousarray(shape, dtype=np.int64),
                   np.ascontiguousarray(strides, dtype=np.int64),
                   np.ascontiguousarray(periodic, dtype=np.bool_),
                   np.ascontiguousarray(dx, dtype=float))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))


@dataclass(frozen=True, eq=False)
class CompactField:
    """A field of ``c`` components on the grid, stored only along the axes it varies on.

    Attributes
    ----------
    data : ndarray, shape (c, M)
        ``M`` the product of the kept axes' lengths (1 for a constant field).
    delta : ndarray of int64, shape (d,)
        Change of the flat offset into ``data`` when a C-order walk over the grid carries
        into axis ``k`` (axis ``k`` advances by one and every later axis resets to 0).
    """

    data: Array
    delta: NDArray[np.int64]

    @classmethod
    def of(cls, values: Array, shape: tuple[int, ...]) -> CompactField:
        """Compact ``values`` of shape ``(c, *shape)`` (or ``(c, N)``) losslessly.

        An axis is dropped when the field is *exactly* constant along it.
        """
        d = len(shape)
        A = np.asarray(values, dtype=float).reshape((-1,) + tuple(shape))
        for k in range(d):
            if A.shape[k + 1] > 1:
                first = A[(slice(None),) * (k + 1) + (slice(0, 1),)]
                if np.array_equal(A, np.broadcast_to(first, A.shape)):
                    A = first
        cshape = A.shape[1:]
        st = np.zeros(d, dtype=np.int64)
        s = 1
        for k in range(d - 1, -1, -1):
            if cshape[k] > 1:
                st[k] = s
            s *= cshape[k]
        delta = np.array([st[k] - sum((shape[j] - 1) * st[j] for j in range(k + 1, d))
                          for k in range(d)], dtype=np.int64)
        data = A.reshape(A.shape[0], -1)
        # a copy, not a view: a view of one slice would keep the full field alive
        return cls(np.array(data, dtype=float, order="C", copy=True), delta)

    @property
    def nbytes(self) -> int:
        return int(self.data.nbytes)


@dataclass(frozen=True, eq=False)
class CompactModel:
    """The coefficients of an :class:`AffineQuadraticModel` that the exact step needs.

    ``c_0`` is left out (a constant per node does not move the minimizer); every other
    coefficient is a :class:`CompactField` (``a``: ``n`` components, ``G``: ``n m``, index
    ``k m + j``; ``g``: ``m``; ``R`` and ``R^{-1}``: ``m^2``, index ``i m + j``).
    """

    origin: Array
    a: CompactField
    G: CompactField
    g: CompactField
    R: CompactField
    R_inv: CompactField | None
    shape: tuple[int, ...]

    @classmethod
    def of(cls, model: AffineQuadraticModel) -> CompactModel:
        n, m, N = model.G.shape
        return cls.of_fields(model.origin, model.a, model.G.reshape(n * m, N), model.g,
                             model.R.reshape(m * m, N), model.shape)

    @classmethod
    def of_fields(cls, origin: Array, a: Array, G: Array, g: Array, R: Array,
                  shape: tuple[int, ...]) -> CompactModel:
        """From the model's fields, flattened as in :class:`AffineQuadraticModel`
        (``G`` as ``(n m, N)``, ``R`` as ``(m^2, N)``)."""
        m = int(g.shape[0])
        a_ = CompactField.of(a, shape)
        G_ = CompactField.of(G, shape)
        g_ = CompactField.of(g, shape)
        R_ = CompactField.of(R, shape)
        R_inv = None
        if m > 1:
            # the inverse of the compacted R equals the compacted inverse (inversion is
            # node by node), so invert the few distinct matrices only
            Rc = R_.data.reshape(m, m, -1)
            inv = np.moveaxis(np.linalg.inv(np.moveaxis(Rc, -1, 0)), 0, -1)
            R_inv = CompactField(np.ascontiguousarray(inv.reshape(m * m, -1)), R_.delta)
        return cls(np.asarray(origin, dtype=float), a_, G_, g_, R_, R_inv, tuple(shape))

    @property
    def n_inputs(self) -> int:
        return int(self.g.data.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes held by the coefficient fields."""
        return sum(f.nbytes for f in (self.a, self.G, self.g, self.R, self.R_inv)
                   if f is not None)


@numba.njit(cache=True)
def _carry(idx, shape):  # type: ignore[no-untyped-def]
    """Advance the C-order multi-index ``idx``; return the axis the step carried into."""
    k = shape.size - 1
    idx[k] += 1
    while k > 0 and idx[k] == shape[k]:
        idx[k] = 0
        k -= 1
        idx[k] += 1
    return k


@numba.njit(cache=True)
def _node_diffs(V, i, idx, shape, strides, periodic, dx, dp, dm):  # type: ignore[no-untyped-def]
    """``D_k^+ V`` and ``D_k^- V`` at flat node ``i`` (multi-index ``idx``) into dp, dm."""
    vi = V[i]
    for k in range(shape.size):
        s = strides[k]
        nk = shape[k]
        ik = idx[k]
        if ik < nk - 1:
            dp[k] = (V[i + s] - vi) / dx[k]
        elif periodic[k]:
            dp[k] = (V[i - (nk - 1) * s] - vi) / dx[k]
        else:
            dp[k] = 0.0
        if ik > 0:
            dm[k] = (vi - V[i - s]) / dx[k]
        elif periodic[k]:
            dm[k] = (vi - V[i + (nk - 1) * s]) / dx[k]
        else:
            dm[k] = 0.0


@numba.njit(cache=True)
def _exact1_kernel(  # type: ignore[no-untyped-def]
    V, shape, strides, periodic, dx, a, da, b, db, g, dg, R, dR, lo, hi, origin, out
):
    """Scalar input: the exact minimizer of the upwind Hamiltonian at every node, from V.

    ``a, b`` compact ``(n, *)``, ``g, R`` compact ``(1, *)`` with their carry tables
    ``da, db, dg, dR``; ``lo, hi`` bound ``w = u - origin``. Writes ``u`` into ``out (N,)``.
    """
    n = shape.size
    N = V.size
    idx = np.zeros(n, dtype=np.int64)
    edges = np.empty(n + 2)
    ak = np.empty(n)
    bk = np.empty(n)
    dp = np.empty(n)
    dm = np.empty(n)
    oa = ob = og = oR = 0
    for i in range(N):
        _node_diffs(V, i, idx, shape, strides, periodic, dx, dp, dm)
        for k in range(n):
            ak[k] = a[k, oa]
            bk[k] = b[k, ob]
        out[i] = _pieces_node(ak, bk, g[0, og], R[0, oR], dp, dm, lo, hi, edges) + origin
        if i + 1 < N:
            c = _carry(idx, shape)
            oa += da[c]
            ob += db[c]
            og += dg[c]
            oR += dR[c]
    return out


@numba.njit(cache=True)
def _h_model(w, ao, Go, go, Ro, m, dp, dm):  # type: ignore[no-untyped-def]
    """``H - c_0`` of the affine-quadratic model at one node for input offset ``w (m,)``."""
    n = dp.size
    c = 0.0
    for j in range(m):
        c += go[j] * w[j]
    q = 0.0
    for i in range(m):
        for j in range(m):
            q += w[i] * Ro[i * m + j] * w[j]
    c = c + q
    s = 0.0
    for k in range(n):
        t = 0.0
        for j in range(m):
            t += Go[k * m + j] * w[j]
        f = ao[k] + t
        s += max(f, 0.0) * dp[k] + min(f, 0.0) * dm[k]
    h = c + s
    return h if np.isfinite(h) else np.inf


@numba.njit(cache=True)
def _exactm_kernel(  # type: ignore[no-untyped-def]
    V, shape, strides, periodic, dx, a, da, G, dG, g, dg, R, dR, Ri, dRi, wlo, whi, origin,
    current, use_current, out
):
    """Several inputs: the best of the clipped stationary points of the ``2^n`` sign
    patterns, the box corners and (``use_current``) the present policy, on the true ``H``
    (first on ties), at every node, from V. ``current, out`` are ``(m, N)``."""
    n = shape.size
    m = wlo.size
    N = V.size
    idx = np.zeros(n, dtype=np.int64)
    dp = np.empty(n)
    dm = np.empty(n)
    ao = np.empty(n)
    Go = np.empty(n * m)
    go = np.empty(m)
    Ro = np.empty(m * m)
    Rio = np.empty(m * m)
    w = np.empty(m)
    lin = np.empty(m)
    best = np.empty(m)
    oa = oG = og = oR = oRi = 0
    for i in range(N):
        _node_diffs(V, i, idx, shape, strides, periodic, dx, dp, dm)
        for k in range(n):
            ao[k] = a[k, oa]
        for e in range(n * m):
            Go[e] = G[e, oG]
        for j in range(m):
            go[j] = g[j, og]
        for e in range(m * m):
            Ro[e] = R[e, oR]
            Rio[e] = Ri[e, oRi]
        best_h = np.inf
        first = True
        if use_current:
            for j in range(m):
                best[j] = current[j, i] - origin[j]
            best_h = _h_model(best, ao, Go, go, Ro, m, dp, dm)
            first = False
        for p in range(2**n):
            for j in range(m):
                t = 0.0
                for k in range(n):
                    Dk = dp[k] if ((p >> (n - 1 - k)) & 1) == 0 else dm[k]
                    t += Go[k * m + j] * Dk
                lin[j] = go[j] + t
            for r in range(m):
                t = 0.0
                for j in range(m):
                    t += Rio[r * m + j] * lin[j]
                w[r] = min(max(-0.5 * t, wlo[r]), whi[r])
            h = _h_model(w, ao, Go, go, Ro, m, dp, dm)
            if first or h < best_h:
                best_h = h
                first = False
                for j in range(m):
                    best[j] = w[j]
        for q in range(2**m):
            for j in range(m):
                w[j] = wlo[j] if ((q >> (m - 1 - j)) & 1) == 0 else whi[j]
            h = _h_model(w, ao, Go, go, Ro, m, dp, dm)
            if h < best_h:
                best_h = h
                for j in range(m):
                    best[j] = w[j]
        for j in range(m):
            out[j, i] = best[j] + origin[j]
        if i + 1 < N:
            c = _carry(idx, shape)
            oa += da[c]
            oG += dG[c]
            og += dg[c]
            oR += dR[c]
            oRi += dRi[c]
    return out


def improve_compact(
    model: CompactModel,
    V: Array,
    walk: GridWalk,
    u_lo: Array,
    u_hi: Array,
    current: Array | None = None,
) -> Array:
    """:func:`improve_model` fused with the differences of ``V``: no ``(n, N)`` temporaries.

    The same minimization as :func:`improve_model` (for ``m = 1`` bit for bit; for
    ``m > 1`` up to the rounding of ``H`` without its constant ``c_0``), with ``D^+ V``,
    ``D^- V`` taken node by node. Memory: the result only.

    Parameters
    ----------
    model : CompactModel
    V : ndarray, shape grid.shape
    walk : GridWalk
        Of the same grid.
    u_lo, u_hi : ndarray, shape (m,)
    current : ndarray, shape (m, *grid.shape), optional

    Returns
    -------
    ndarray, shape (m, *grid.shape)
    """
    shape = tuple(int(k) for k in walk.shape)
    Vf = np.ascontiguousarray(V, dtype=float).reshape(-1)
    if Vf.size != walk.size:
        raise InvalidInput(f"`V` must have {walk.size} entries, got {Vf.size}")
    m = model.n_inputs
    wlo = np.asarray(u_lo, dtype=float) - model.origin
    whi = np.asarray(u_hi, dtype=float) - model.origin
    w = (walk.shape, walk.strides, walk.periodic, walk.spacing)
    if m == 1:
        out = np.empty(Vf.size)
        _exact1_kernel(Vf, *w, model.a.data, model.a.delta, model.G.data, model.G.delta,
                       model.g.data, model.g.delta, model.R.data, model.R.delta,
                       float(wlo[0]), float(whi[0]), float(model.origin[0]), out)
        return out.reshape((1,) + shape)
    assert model.R_inv is not None
    out2 = np.empty((m, Vf.size))
    use = current is not None
    cur = (np.ascontiguousarray(current, dtype=float).reshape(m, -1) if use
           else np.empty((m, 0)))
    _exactm_kernel(Vf, *w, model.a.data, model.a.delta, model.G.data, model.G.delta,
                   model.g.data, model.g.delta, model.R.data, model.R.delta,
                   model.R_inv.data, model.R_inv.delta, np.ascontiguousarray(wlo),
                   np.ascontiguousarray(whi), np.ascontiguousarray(model.origin), cur, use,
                   out2)
    return out2.reshape((m,) + shape)


@numba.njit(cache=True)
def _upwind_h_kernel(c, f, V, shape, strides, periodic, dx, out):  # type: ignore[no-untyped-def]
    """``c + sum_k max(f_k,0) D_k^+ V + min(f_k,0) D_k^- V``, non-finite as ``+inf``."""
    n = shape.size
    N = V.size
    idx = np.zeros(n, dtype=np.int64)
    dp = np.empty(n)
    dm = np.empty(n)
    for i in range(N):
        _node_diffs(V, i, idx, shape, strides, periodic, dx, dp, dm)
        s = np.maximum(f[0, i], 0.0) * dp[0] + np.minimum(f[0, i], 0.0) * dm[0]
        for k in range(1, n):
            s += np.maximum(f[k, i], 0.0) * dp[k] + np.minimum(f[k, i], 0.0) * dm[k]
        h = c[i] + s
        out[i] = h if np.isfinite(h) else np.inf
        if i + 1 < N:
            _carry(idx, shape)
    return out


def hamiltonian_from_value(
    x: Array, dynamics: Dynamics, cost: Cost, V: Array, walk: GridWalk
) -> Callable[[Array], Array]:
    """``u -> H(u)`` (non-finite as ``+inf``) on the grid nodes ``x``, differences of ``V``
    taken inside one compiled loop (no ``D^+ V``, ``D^- V`` arrays)."""
    Vf = np.ascontiguousarray(V, dtype=float).reshape(-1)
    n = x.shape[0]
    w = (walk.shape, walk.strides, walk.periodic, walk.spacing)

    def H(u: Array) -> Array:
        c = np.ascontiguousarray(np.asarray(cost(x, u), dtype=float).reshape(-1))
        f = np.ascontiguousarray(np.asarray(dynamics(x, u), dtype=float).reshape(n, -1))
        h = _upwind_h_kernel(c, f, Vf, *w, np.empty(Vf.size))
        result: Array = h.reshape(x.shape[1:])
        return result

    return H
