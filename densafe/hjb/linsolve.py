"""Linear solvers for one policy evaluation, ``(kappa I - A_u) V = b``.

The matrix is kept in *stencil form*: a table ``S`` of shape ``(N, 2n+1)`` whose columns
are the coefficients of the neighbours at ``offsets`` (see
:class:`densafe.hjb.operator.UpwindStencil`); a missing neighbour has coefficient 0.
All kernels below walk that table directly, with no CSR index arrays.

Methods (``LinearSolverSettings.method``):

``"bicgstab"`` (default)
    BiCGSTAB preconditioned by the stencil ILU(0) (``"ilu0"``, default) or Jacobi.
``"direct"``
    SciPy's sparse LU (SuperLU), for small grids.

References
----------
Y. Saad, *Iterative Methods for Sparse Linear Systems*, 2nd ed., SIAM 2003 (ILU(0), BiCGSTAB).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

__all__ = ["LinearSolverSettings", "LinearSolveInfo", "StencilSystem", "solve_linear"]

Array = NDArray[np.float64]

METHODS = ("bicgstab", "direct")
PRECONDITIONERS = ("ilu0", "jacobi")


@dataclass(frozen=True)
class LinearSolverSettings:
    """Settings of the linear solve of one policy evaluation.

    Parameters
    ----------
    method : {"bicgstab", "direct"}
    preconditioner : {"ilu0", "jacobi"}
        Used by ``"bicgstab"``. ILU(0) of a (2n+1)-point stencil changes only the pivots,
        so its set-up is one cheap sweep.
    rtol : float
        Relative residual ``||b - M V|| / ||b||`` to reach (default 1e-8).
    maxiter : int
        Krylov iteration cap.
    """

    method: str = "bicgstab"
    preconditioner: str = "ilu0"
    rtol: float = 1e-8
    maxiter: int = 2000

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}, got {self.method!r}")
        if self.preconditioner not in PRECONDITIONERS:
            raise ValueError(
                f"`preconditioner` must be one of {PRECONDITIONERS}, got {self.preconditioner!r}"
            )
        if not 0 < self.rtol < 1:
            raise ValueError(f"`rtol` must lie in (0, 1), got {self.rtol}")
        if self.maxiter < 1:
            raise ValueError(f"`maxiter` must be at least 1, got {self.maxiter}")


@dataclass
class LinearSolveInfo:
    """What one linear solve did."""

    method: str
    iterations: int
    residual: float
    converged: bool
    setup_time: float
    solve_time: float
    residual_history: list[float] = field(default_factory=list)


# ---------------------------------------------------------------------------- kernels
@numba.njit(cache=True)
def _matvec(S, offs, x, out):  # type: ignore[no-untyped-def]
    N, K = S.shape
    for i in range(N):
        s = 0.0
        for a in range(K):
            j = i + offs[a]
            if 0 <= j < N:  # out-of-range slots carry a zero coefficient
                s += S[i, a] * x[j]
        out[i] = s
    return out


@numba.njit(cache=True)
def _residual(S, offs, x, b, out):  # type: ignore[no-untyped-def]
    N, K = S.shape
    for i in range(N):
        s = b[i]
        for a in range(K):
            j = i + offs[a]
            if 0 <= j < N:
                s -= S[i, a] * x[j]
        out[i] = s
    return out


@numba.njit(cache=True)
def _ilu0_diagonal(S, offs, nd):  # type: ignore[no-untyped-def]
    """Pivots of ILU(0) for a (2n+1)-point stencil.

    For such a stencil the fill of ILU(0) never lands inside the pattern except on the
    diagonal, so L and U keep A's off-diagonals and only the pivots change.
    """
    N, K = S.shape
    D = S[:, nd].copy()
    for i in range(N):
        acc = 0.0
        for a in range(nd):
            lower = S[i, a]
            if lower == 0.0:
                continue
            k = i + offs[a]
            upper = S[k, K - 1 - a]  # entry (k, i): the mirror slot of row k
            acc += lower * upper / D[k]
        D[i] = S[i, nd] - acc
    return D


@numba.njit(cache=True)
def _lower_solve(S, offs, nd, Dinv, z, y):  # type: ignore[no-untyped-def]
    """``y = (D~ + L)^{-1} z``, L the strict lower part of the stencil, ``Dinv = 1 / D~``.

    Multiplying by the stored inverse pivots keeps a division off the recurrence chain.
    """
    N = S.shape[0]
    for i in range(N):
        s = z[i]
        for a in range(nd):
            j = i + offs[a]
            if j >= 0:
                s -= S[i, a] * y[j]
        y[i] = s * Dinv[i]
    return y


@numba.njit(cache=True)
def _upper_solve(S, offs, nd, Dinv, z, y):  # type: ignore[no-untyped-def]
    """``y = (D~ + U)^{-1} z``, U the strict upper part of the stencil, ``Dinv = 1 / D~``."""
    N, K = S.shape
    for i in range(N - 1, -1, -1):
        s = z[i]
        for a in range(nd + 1, K):
            j = i + offs[a]
            if j < N:
                s -= S[i, a] * y[j]
        y[i] = s * Dinv[i]
    return y


@numba.njit(cache=True)
def _eisenstat_apply(S, offs, nd, D, Dinv, v, t, y, out):  # type: ignore[no-untyped-def]
    """``out = D~ (D~ + L)^{-1} A (D~ + U)^{-1} v`` for ``A = L + diag + U``, in two sweeps.

    Eisenstat's trick: with ``A = (D~ + L) + (D~ + U) + (diag - 2 D~)`` and
    ``t = (D~ + U)^{-1} v``, the product is ``D~ t + D~ (D~ + L)^{-1} (v + (diag - 2 D~) t)``:
    the cost of one matrix-vector product for the ILU(0)-preconditioned operator.
    """
    N, K = S.shape
    _upper_solve(S, offs, nd, Dinv, v, t)
    for i in range(N):
        s = v[i] + (S[i, nd] - 2.0 * D[i]) * t[i]
        for a in range(nd):
            j = i + offs[a]
            if j >= 0:
                s -= S[i, a] * y[j]
        y[i] = s * Dinv[i]
        out[i] = D[i] * t[i] + s
    return out


@numba.njit(cache=True)
def _dot(a, b):  # type: ignore[no-untyped-def]
    # a plain loop: BLAS threads that spin between calls starve a busy 2-core machine
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@numba.njit(cache=True)
def _p_update(p, r, v, beta, omega):  # type: ignore[no-untyped-def]
    for i in range(p.shape[0]):
        p[i] = r[i] + beta * (p[i] - omega * v[i])


@numba.njit(cache=True)
def _axpy_to(out, x, alpha, y):  # type: ignore[no-untyped-def]
    # out = x - alpha * y
    for i in range(out.shape[0]):
        out[i] = x[i] - alpha * y[i]


@numba.njit(cache=True)
def _x_update(x, alpha, phat, omega, shat):  # type: ignore[no-untyped-def]
    for i in range(x.shape[0]):
        x[i] += alpha * phat[i] + omega * shat[i]


# --------------------------------------------------------------------- the system
def _offsets(shape: tuple[int, ...]) -> NDArray[np.int64]:
    strides = []
    s = 1
    for n in reversed(shape):
        strides.append(s)
        s *= n
    st = np.asarray(list(reversed(strides)), dtype=np.int64)
    return np.concatenate([-st, [0], st[::-1]]).astype(np.int64)


class StencilSystem:
    """The matrix ``kappa I - A_u`` in stencil form, with its preconditioner.

    Parameters
    ----------
    S : ndarray, shape (N, 2n+1)
        Coefficients at ``offsets``; zero where the neighbour is missing.
    shape : tuple of int
        The grid shape (``prod(shape) == N``).
    """

    def __init__(self, S: Array, shape: tuple[int, ...]) -> None:
        self.S = np.ascontiguousarray(S, dtype=float)
        self.shape = tuple(int(s) for s in shape)
        self.nd = len(self.shape)
        self.offsets = _offsets(self.shape)
        if self.S.shape != (int(np.prod(self.shape)), 2 * self.nd + 1):
            raise ValueError(f"`S` must have shape (prod(shape), 2n+1), got {self.S.shape}")
        self._ilu_diag: Array | None = None
        self.diagonal = np.ascontiguousarray(self.S[:, self.nd])

    @property
    def size(self) -> int:
        return self.S.shape[0]

    def matvec(self, x: Array) -> Array:
        return _matvec(self.S, self.offsets, x, np.empty_like(x))

    def residual(self, x: Array, b: Array) -> Array:
        return _residual(self.S, self.offsets, x, b, np.empty_like(x))

    def to_csr(self) -> sp.csr_matrix:
        return _stencil_to_csr(self.S, self.offsets)

    def transpose(self) -> StencilSystem:
        """The transposed system, again in stencil form (the discrete adjoint's matrix).

        Entry ``(i, i + o_a)`` is ``S[i, a]``; in the transpose it sits in row ``i + o_a`` at
        the mirror offset ``-o_a``.
        """
        N, K = self.S.shape
        T = np.zeros_like(self.S)
        for a in range(K):
            off = int(self.offsets[a])
            b = K - 1 - a
            if off >= 0:
                T[off:, b] = self.S[: N - off, a]
            else:
                T[: N + off, b] = self.S[-off:, a]
        return StencilSystem(T, self.shape)

    # ---------------------------------------------------------------- preconditioners
    def setup(self, preconditioner: str) -> None:
        if preconditioner == "ilu0" and self._ilu_diag is None:
            self._ilu_diag = _ilu0_diagonal(self.S, self.offsets, self.nd)


def _stencil_to_csr(S: Array, offs: NDArray[np.int64]) -> sp.csr_matrix:
    N, K = S.shape
    rows = np.repeat(np.arange(N), K).reshape(N, K)
    cols = rows + offs[None, :]
    keep = (S != 0.0) | (offs[None, :] == 0)
    return sp.csr_matrix((S[keep], (rows[keep], cols[keep])), shape=(N, N))


# ---------------------------------------------------------------------- the solvers
def solve_linear(
    system: StencilSystem,
    b: Array,
    *,
    x0: Array | None = None,
    settings: LinearSolverSettings | None = None,
    rtol: float | None = None,
) -> tuple[Array, LinearSolveInfo]:
    """Solve ``system @ x = b``.

    Parameters
    ----------
    system : StencilSystem
    b : ndarray, shape (N,)
    x0 : ndarray, shape (N,), optional
        Warm start (ignored by ``"direct"``).
    settings : LinearSolverSettings, optional
    rtol : float, optional
        Overrides ``settings.rtol`` (inexact policy iteration uses a looser one early).

    Returns
    -------
    x : ndarray, shape (N,)
    info : LinearSolveInfo
    """
    st = settings or LinearSolverSettings()
    tol = st.rtol if rtol is None else rtol
    b = np.ascontiguousarray(b, dtype=float)
    bnorm = float(np.linalg.norm(b))
    if st.method == "direct":
        t0 = time.perf_counter()
        lu = spla.splu(system.to_csr().tocsc())
        t1 = time.perf_counter()
        x = np.asarray(lu.solve(b))
        t2 = time.perf_counter()
        res = float(np.linalg.norm(system.residual(x, b))) / max(bnorm, 1e-300)
        return x, LinearSolveInfo("direct", 1, res, True, t1 - t0, t2 - t1, [res])
    t0 = time.perf_counter()
    system.setup(st.preconditioner)
    t1 = time.perf_counter()
    if st.preconditioner == "ilu0":
        x, its, hist = _solve_eisenstat(system, b, x0, tol, st.maxiter)
    else:
        x, its, hist = _solve_jacobi(system, b, x0, tol, st.maxiter)
    t2 = time.perf_counter()
    rt = system.residual(x, b)
    res = float(np.sqrt(_dot(rt, rt))) / bnorm if bnorm > 0 else 0.0
    return x, LinearSolveInfo(
        f"bicgstab+{st.preconditioner}", its, res, res <= tol, t1 - t0, t2 - t1, hist
    )


def _solve_jacobi(
    system: StencilSystem, b: Array, x0: Array | None, rtol: float, maxiter: int
) -> tuple[Array, int, list[float]]:
    """BiCGSTAB on ``A D^{-1} y = b``, ``x = D^{-1} y``: its residual is the true one."""
    d = system.diagonal
    tmp = np.empty_like(b)

    def op(v: Array) -> Array:
        np.divide(v, d, out=tmp)
        return system.matvec(tmp)

    y0 = None if x0 is None else np.asarray(x0, dtype=float) * d
    y, its, hist = _bicgstab(op, b, y0, rtol, maxiter)
    return y / d, its, hist


def _solve_eisenstat(
    system: StencilSystem, b: Array, x0: Array | None, rtol: float, maxiter: int
) -> tuple[Array, int, list[float]]:
    """BiCGSTAB on the split ILU(0)-preconditioned system, applied by Eisenstat's trick.

    Solves ``D~ (D~+L)^{-1} A (D~+U)^{-1} y = D~ (D~+L)^{-1} b`` and returns
    ``x = (D~+U)^{-1} y``. The Krylov residual is that of the transformed system, so the
    true residual is checked at the end and the iteration resumed with a tighter target
    until ``||b - A x|| <= rtol ||b||``.
    """
    S, offs, nd = system.S, system.offsets, system.nd
    D = system._ilu_diag
    assert D is not None
    Dinv = 1.0 / D
    t = np.empty_like(b)
    yb = np.empty_like(b)

    def op(v: Array) -> Array:
        return _eisenstat_apply(S, offs, nd, D, Dinv, v, t, yb, np.empty_like(v))

    bhat = D * _lower_solve(S, offs, nd, Dinv, b, np.empty_like(b))
    y = None if x0 is None else _upper_part(S, offs, nd, D, np.asarray(x0, dtype=float))
    bnorm = float(np.sqrt(_dot(b, b)))
    bhnorm = float(np.sqrt(_dot(bhat, bhat)))
    target = rtol * bhnorm / bnorm if bnorm > 0 else rtol
    its_total = 0
    hist: list[float] = []
    x = np.zeros_like(b)
    for _ in range(8):
        y, its, h = _bicgstab(op, bhat, y, target, maxiter - its_total)
        its_total += its
        hist.extend(h)
        x = _upper_solve(S, offs, nd, Dinv, y, np.empty_like(y))
        r = system.residual(x, b)
        true = float(np.sqrt(_dot(r, r))) / bnorm if bnorm > 0 else 0.0
        if true <= rtol or its_total >= maxiter:
            break
        last = max(h[-1], 1e-300)
        target = 0.5 * last * rtol / true  # the transformed residual needed, with a margin
    return x, its_total, hist


@numba.njit(cache=True)
def _upper_part(S, offs, nd, D, x):  # type: ignore[no-untyped-def]
    """``(D~ + U) x``: the transformed unknown of a warm start."""
    N, K = S.shape
    out = np.empty_like(x)
    for i in range(N):
        s = D[i] * x[i]
        for a in range(nd + 1, K):
            j = i + offs[a]
            if j < N:
                s += S[i, a] * x[j]
        out[i] = s
    return out


def _bicgstab(
    op: Callable[[Array], Array], b: Array, x0: Array | None, rtol: float, maxiter: int
) -> tuple[Array, int, list[float]]:
    """Unpreconditioned BiCGSTAB (van der Vorst 1992) on ``op(x) = b``.

    Vector work runs in small numba kernels: BLAS threads that spin between calls starve
    the main thread on a busy two-core machine.
    """
    bnorm = float(np.sqrt(_dot(b, b)))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, [0.0]
    x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=float)
    r = b - op(x) if x0 is not None else b.copy()
    hist = [float(np.sqrt(_dot(r, r))) / bnorm]
    if hist[-1] <= rtol or maxiter <= 0:
        return x, 0, hist
    rhat = r.copy()
    rho = alpha = omega = 1.0
    v = np.zeros_like(b)
    p = np.zeros_like(b)
    s = np.empty_like(b)
    its = 0
    while its < maxiter:
        its += 1
        rho_new = _dot(rhat, r)
        if rho_new == 0.0:  # breakdown: restart from the current iterate
            r = b - op(x)
            rhat = r.copy()
            rho_new = _dot(rhat, r)
            p[:] = 0.0
            v[:] = 0.0
            rho = alpha = omega = 1.0
        beta = (rho_new / rho) * (alpha / omega)
        rho = rho_new
        _p_update(p, r, v, beta, omega)
        v = op(p)
        alpha = rho / _dot(rhat, v)
        _axpy_to(s, r, alpha, v)
        snorm = np.sqrt(_dot(s, s)) / bnorm
        if snorm <= rtol:
            x += alpha * p
            hist.append(snorm)
            break
        t = op(s)
        tt = _dot(t, t)
        omega = _dot(t, s) / tt if tt > 0 else 0.0
        _x_update(x, alpha, p, omega, s)
        _axpy_to(r, s, omega, t)
        hist.append(np.sqrt(_dot(r, r)) / bnorm)
        if hist[-1] <= rtol or omega == 0.0:
            break
    return x, its, hist
