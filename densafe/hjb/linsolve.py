"""Linear solvers for one policy evaluation, ``(kappa I - A_u) V = b``.

The matrix is kept in *stencil form*: a table ``S`` of shape ``(N, 2n+1)`` whose columns
are the coefficients of the neighbours at ``offsets`` (see
:class:`densafe.hjb.operator.UpwindStencil`); a missing neighbour has coefficient 0.
All kernels below walk that table (or tables derived from it) directly, with no CSR
index arrays; on periodic axes a short COO list of seam couplings rides along (below).

Methods (``LinearSolverSettings.method``):

``"bicgstab"`` (default)
    BiCGSTAB (van der Vorst 1992) on the split-preconditioned system, preconditioned by
    the stencil ILU(0) (``"ilu0"``, default) or by Jacobi (``"jacobi"``).

    ILU(0) is applied by Eisenstat's trick (Eisenstat 1981): one application of the
    preconditioned operator costs two triangular sweeps and no separate matrix-vector
    product. The factors are kept in unit-triangular form ``(I + D~^{-1} L)`` and
    ``(I + D~^{-1} U)``, so each sweep is a single fused multiply-add chain along the
    grid's last axis.

    The quality of ILU(0) for this non-symmetric, advection-dominated M-matrix depends
    on the node ordering. Axis permutations of a lexicographic ordering leave ILU(0) of a
    (2n+1)-point stencil unchanged, but axis *reflections* do not (on the Segway grid the
    iteration count varies from 16 to 32 over the 16 reflections). With
    ``ordering="auto"`` (default) the reflection is chosen by a cheap estimate of the fill
    that ILU(0) drops: for each pair of neighbour slots ``(a, c)`` the sampled sum
    ``W[a, c] = sum_i |S[i, a]| |S[k, c]| / (S[k, k] S[i, i])`` (``k`` the slot-``a``
    neighbour of ``i``) is the weight of the fill entry ``(i, k + o_c)`` that a lower
    slot ``a`` and an upper slot ``c`` create; of all ``2^n`` reflections the one
    minimising the sum of ``W`` over (lower, upper) pairs is used. This is a first-order
    (pivots replaced by diagonals) estimate of
    ``||L D~^{-1} U - (that product restricted to the pattern)||``, the ILU(0) error
    matrix (Saad 2003, sec. 10.3).
    With ``preconditioner="mg"`` BiCGSTAB is right-preconditioned by one cycle of an
    aggregation (geometric) multigrid (:mod:`densafe.hjb.multigrid`): level ``l + 1`` pairs
    the nodes of level ``l`` along every axis with at least 6 nodes (semicoarsening of the
    short axes), its matrix is the Galerkin product ``P^T A P`` with the piecewise-constant
    ``P``, which for the upwind operator is the upwind operator of the coarse grid with the
    face-averaged drift, again a (2n+1)-point M-matrix (so the same stencil kernels, ILU(0)
    and seam list serve every level); smoothing is ILU(0) in each level's chosen
    reflection, the coarsest level (at most ``mg_coarsest`` nodes) is solved by SuperLU.
    Its iteration count grows far less under refinement than ILU(0)'s (2-D rotating flow,
    65^2 ... 513^2: W-cycle 7, 9, 10, 13 against ILU(0) 34, 67, 124, 249,
    ``tests/test_multilevel.py``), but one iteration costs about 3-4 ILU(0) iterations,
    and on the Segway closed loop of ``u0`` ILU(0) grows only 27 -> 42 -> 36 iterations
    from 148k to 2.3M nodes: there ILU(0) stays faster (``benchmarks/linear_scaling.py``),
    so it stays the default.
``"direct"``
    SciPy's sparse LU (SuperLU), for small grids.

**Memory budget** (bytes per node, ``n`` axes, 4-D numbers in brackets; measured by
:meth:`StencilSystem.nbytes` and the peak RSS in ``benchmarks/linear_scaling.py``):

=============================  =====================  ======================================
array                          bytes/node             note
=============================  =====================  ======================================
``S`` slot table               ``8 (2n+1)`` [72]      the matrix; built in one compiled pass
                                                      from the drift, no temporaries
``Lh``, ``Uh`` (ILU(0))        ``16 n`` [64]          unit-triangular factors, float64
``dinv``, ``c`` (ILU(0))       16                     the pivots ``D~ = 1/dinv`` are not kept
``diagonal``                   0 (8 with Jacobi)      a copy made on first use only
seam list ``W``                ~0                     boundary faces of periodic axes only
BiCGSTAB vectors               ``8 x 9`` [72]         transient: x, r (s overwrites it),
                                                      rhat, p, v, t, two sweep buffers, b^
multigrid (``"mg"`` only)      ~``0.3 (S + ILU)``     coarse levels (<= 1/2 of the fine grid
                                                      each), two work vectors per level
=============================  =====================  ======================================

In all, about 152 B/node of tables [4-D] held while the solve runs, plus the Krylov
vectors. The upwind system of policy iteration is held instead in the compact form of
:mod:`densafe.hjb.compact` (``8 n + 32`` B/node [64], no slot table; the same matrix, the
same ILU(0), the same iterations), which implements :class:`SplitILU` directly, and so
is the discrete adjoint's transpose (:class:`densafe.hjb.compact.TransposedUpwindSystem`,
the same tables read column-wise); the slot table of :mod:`densafe.hjb.stencil` serves
every other matrix (coarse multigrid levels, any :class:`StencilSystem` given by a user).

**Periodic axes.** On a periodic axis the neighbours across the seam are not at the fixed
slot offsets. Those couplings (only on the boundary faces of periodic axes) are held as a
short COO list ``W`` next to the slot table ``S`` of the in-range neighbours; every
operation (``matvec``, ``residual``, ``to_csr``, ``transpose``, Jacobi, direct) includes
them. ILU(0) is the factorization of the in-range part: its diagonal is the full diagonal,
so it is again the ILU(0) of an M-matrix, and Eisenstat's trick applies it to the full
matrix, ``D~^{-1} A = (I + Lh) + (I + Uh) + diag(c) + D~^{-1} W``. With no periodic axis
the list is empty and no seam work is done.

Whatever the preconditioner, convergence is judged on the TRUE relative residual
``||b - M x|| / ||b||``: the Krylov iteration is resumed with a tighter target until it
is reached or ``maxiter`` is spent. Not reaching it within ``maxiter`` is reported
(``LinearSolveInfo.converged`` False, with a message), not raised. A solve that diverges
(a non-finite number, or a residual above ``divtol`` times the larger of ``||b||`` and
the initial residual) raises :class:`LinearSolverError`, which names the solver.

References
----------
Y. Saad, *Iterative Methods for Sparse Linear Systems*, 2nd ed., SIAM 2003 (ILU(0),
BiCGSTAB, sec. 10.3 on the ILU error matrix).
H. A. van der Vorst, Bi-CGSTAB: a fast and smoothly converging variant of Bi-CG for the
solution of nonsymmetric linear systems, SIAM J. Sci. Stat. Comput. 13 (1992) 631-644.
S. C. Eisenstat, Efficient implementation of a class of preconditioned conjugate gradient
methods, SIAM J. Sci. Stat. Comput. 2 (1981) 1-4.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from densafe.errors import InvalidArgumentType, InvalidInput, SolverFailure
from densafe.hjb.multigrid import _Multigrid
from densafe.hjb.stencil import (
    ORDERINGS,
    PRECONDITIONERS,
    SplitILU,
    StencilSystem,
    _dot,
    _matvec,
    _reflect_vector,
    _seam_add,
)

__all__ = [
    "SplitILU",
    "LinearSolverError",
    "LinearSolverSettings",
    "LinearSolveInfo",
    "StencilSystem",
    "multigrid",
    "solve_linear",
]

Array = NDArray[np.float64]

METHODS = ("bicgstab", "direct")
CYCLES = ("V", "W")


@dataclass(frozen=True)
class LinearSolverSettings:
    """Settings of the linear solve of one policy evaluation.

    Parameters
    ----------
    method : {"bicgstab", "direct"}
    preconditioner : {"ilu0", "jacobi", "mg"}
        Used by ``"bicgstab"``. ILU(0) of a (2n+1)-point stencil changes only the pivots,
        so its set-up is one cheap sweep. ``"mg"``: one aggregation-multigrid cycle with
        ILU(0) smoothing (module docstring); its set-up is O(N) and is rebuilt per system
        (policy), as cheaply as the ILU(0) itself, so nothing is reused across policies.
    rtol : float
        Relative residual ``||b - M V|| / ||b||`` to reach (default 1e-8).
    maxiter : int
        Krylov iteration cap (BiCGSTAB iterations, two operator applications each).
    ordering : {"auto", "natural"}
        Node ordering of ILU(0): ``"natural"`` is the grid's lexicographic order,
        ``"auto"`` (default) the axis reflection of it with the least estimated dropped
        fill (see the module docstring).
    divtol : float
        Divergence test: a Krylov residual above ``divtol`` times the larger of ``||b||``
        and the initial residual raises :class:`LinearSolverError` (default 1e10).
        BiCGSTAB's residual is erratic: on an advection-dominated 420k-node system
        BiCGSTAB + Jacobi spikes to 9.5e4 and still converges, so PETSc's ``dtol = 1e5``
        would stop good solves. A spike of ``1e10`` leaves at most about 6 correct digits
        (the attainable accuracy is about ``eps * max_k ||r_k||``), so nothing is lost by
        stopping there.
    mg_cycle : {"V", "W"}
        Multigrid cycle of ``"mg"`` (default ``"V"``; ``"W"`` visits each coarse level
        twice: fewer iterations under refinement, more work per cycle).
    mg_presmooth, mg_postsmooth : int
        ILU(0) smoothing steps before and after the coarse correction (default 1 and 1;
        at least one in all).
    mg_coarsest : int
        A level with at most this many nodes is solved directly (default 2000).
    """

    method: str = "bicgstab"
    preconditioner: str = "ilu0"
    rtol: float = 1e-8
    maxiter: int = 2000
    ordering: str = "auto"
    divtol: float = 1e10
    mg_cycle: str = "V"
    mg_presmooth: int = 1
    mg_postsmooth: int = 1
    mg_coarsest: int = 2000

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InvalidInput(f"`method` must be one of {METHODS}, got {self.method!r}")
        if self.preconditioner not in PRECONDITIONERS:
            raise InvalidInput(
                f"`preconditioner` must be one of {PRECONDITIONERS}, got {self.preconditioner!r}"
            )
        if self.ordering not in ORDERINGS:
            raise InvalidInput(f"`ordering` must be one of {ORDERINGS}, got {self.ordering!r}")
        if not 0 < self.rtol < 1:
            raise InvalidInput(f"`rtol` must lie in (0, 1), got {self.rtol}")
        if isinstance(self.maxiter, bool) or not isinstance(self.maxiter, int | np.integer):
            raise InvalidArgumentType(f"`maxiter` must be an int, got {self.maxiter!r}")
        if self.maxiter < 1:
            raise InvalidInput(f"`maxiter` must be at least 1, got {self.maxiter}")
        if not self.divtol > 1:
            raise InvalidInput(f"`divtol` must be above 1, got {self.divtol}")
        if self.mg_cycle not in CYCLES:
            raise InvalidInput(f"`mg_cycle` must be one of {CYCLES}, got {self.mg_cycle!r}")
        for name in ("mg_presmooth", "mg_postsmooth", "mg_coarsest"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise InvalidArgumentType(f"`{name}` must be an int, got {v!r}")
            if v < (1 if name == "mg_coarsest" else 0):
                raise InvalidInput(f"`{name}` must be at least "
                                 f"{1 if name == 'mg_coarsest' else 0}, got {v}")
        if self.mg_presmooth + self.mg_postsmooth < 1:
            raise InvalidInput("`mg_presmooth + mg_postsmooth` must be at least 1")


@dataclass
class LinearSolveInfo:
    """What one linear solve did.

    Attributes
    ----------
    method : str
        ``"direct"``, ``"bicgstab+ilu0"``, ``"bicgstab+jacobi"``, ``"bicgstab+mg"``, or
        ``"bicgstab+jacobi (ilu0 breakdown)"`` when ILU(0) had a non-positive pivot and the
        solve fell back to Jacobi.
    iterations : int
        Krylov iterations (1 for ``"direct"``, 0 for a warm start that already met ``rtol``).
    residual : float
        The true ``||b - M x|| / ||b||`` (0 for ``b = 0``).
    converged : bool
        ``residual <= rtol``.
    setup_time, solve_time : float
        Seconds in the preconditioner set-up (or factorization) and in the solve.
    residual_history : list of float
        The Krylov recurrence's relative residuals.
    message : str
        One line saying what happened.
    """

    method: str
    iterations: int
    residual: float
    converged: bool
    setup_time: float
    solve_time: float
    residual_history: list[float] = field(default_factory=list)
    message: str = ""


class LinearSolverError(SolverFailure):
    """A linear solve that diverged or failed (not merely unconverged within ``maxiter``).

    Attributes
    ----------
    method : str
        The solver, as in :attr:`LinearSolveInfo.method`.
    iteration : int
        The Krylov iteration at which it was detected (0 for ``"direct"``).
    residual : float
        The relative residual at that point (may be ``inf`` or ``nan``).
    """

    def __init__(self, method: str, iteration: int, residual: float, reason: str) -> None:
        self.method = method
        self.iteration = int(iteration)
        self.residual = float(residual)
        super().__init__(
            f"linear solver {method} failed at iteration {iteration}: {reason} "
            f"(relative residual {residual:.3e})"
        )


def multigrid(system: StencilSystem, settings: LinearSolverSettings) -> _Multigrid:
    """The multigrid hierarchy of ``system`` for ``settings`` (built once per system and
    settings, kept on the system; :meth:`StencilSystem.nbytes` counts it)."""
    key = (settings.ordering, settings.mg_cycle, settings.mg_presmooth,
           settings.mg_postsmooth, settings.mg_coarsest)
    mg = system._mg.get(key)
    if not isinstance(mg, _Multigrid):
        mg = _Multigrid(system, ordering=settings.ordering, cycle=settings.mg_cycle,
                        pre=settings.mg_presmooth, post=settings.mg_postsmooth,
                        coarsest=settings.mg_coarsest)
        system._mg = {key: mg}
    return mg


# ------------------------------------------------------------ BiCGSTAB vector kernels
@numba.njit(cache=True)
def _p_update(p, r, v, beta, omega):  # type: ignore[no-untyped-def]
    for i in range(p.shape[0]):
        p[i] = r[i] + beta * (p[i] - omega * v[i])


@numba.njit(cache=True)
def _s_update(s, r, alpha, v):  # type: ignore[no-untyped-def]
    # s = r - alpha v, returns ||s||^2
    acc = 0.0
    for i in range(s.shape[0]):
        si = r[i] - alpha * v[i]
        s[i] = si
        acc += si * si
    return acc


@numba.njit(cache=True)
def _dot2(t, s):  # type: ignore[no-untyped-def]
    # (t . t, t . s)
    tt = 0.0
    ts = 0.0
    for i in range(t.shape[0]):
        tt += t[i] * t[i]
        ts += t[i] * s[i]
    return tt, ts


@numba.njit(cache=True)
def _xr_update(x, r, rhat, alpha, p, omega, s, t):  # type: ignore[no-untyped-def]
    # x += alpha p + omega s; r = s - omega t; returns (||r||^2, rhat . r)
    rr = 0.0
    rh = 0.0
    for i in range(x.shape[0]):
        x[i] += alpha * p[i] + omega * s[i]
        ri = s[i] - omega * t[i]
        r[i] = ri
        rr += ri * ri
        rh += rhat[i] * ri
    return rr, rh


@numba.njit(cache=True)
def _axpy(x, alpha, p):  # type: ignore[no-untyped-def]
    for i in range(x.shape[0]):
        x[i] += alpha * p[i]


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
        ``info.residual`` is the true ``||b - M x|| / ||b||`` (0 for ``b = 0``);
        ``info.converged`` says whether it is at most the tolerance. Running out of
        ``maxiter`` is reported there, not raised.

    Raises
    ------
    LinearSolverError
        The solve diverged (non-finite numbers, or a residual above ``settings.divtol``
        times the larger of ``||b||`` and the initial residual), or SuperLU failed.
    ValueError
        Bad shapes, non-finite ``b`` or ``x0``, a bad ``rtol``, or (Jacobi) a zero diagonal.
    """
    if not isinstance(system, StencilSystem):
        raise InvalidArgumentType(f"`system` must be a StencilSystem, got {type(system).__name__}")
    st = settings or LinearSolverSettings()
    if not isinstance(st, LinearSolverSettings):
        raise InvalidArgumentType(
            f"`settings` must be a LinearSolverSettings, got {type(st).__name__}")
    tol = st.rtol if rtol is None else float(rtol)
    if not 0 < tol < 1:
        raise InvalidInput(f"`rtol` must lie in (0, 1), got {rtol}")
    b = np.ascontiguousarray(b, dtype=float)
    if b.shape != (system.size,):
        raise InvalidInput(f"`b` must have shape ({system.size},), got {b.shape}")
    if not np.all(np.isfinite(b)):
        raise InvalidInput("`b` must be finite")
    if x0 is not None:
        x0 = np.ascontiguousarray(x0, dtype=float)
        if x0.shape != b.shape:
            raise InvalidInput(f"`x0` must have shape {b.shape}, got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise InvalidInput("`x0` must be finite")
    bnorm = float(np.sqrt(_dot(b, b)))

    def rel(r: Array) -> float:
        return float(np.sqrt(_dot(r, r))) / bnorm if bnorm > 0 else 0.0

    def info(method: str, its: int, res: float, t_set: float, t_sol: float,
             hist: list[float]) -> LinearSolveInfo:
        ok = res <= tol
        if ok:
            msg = f"{method}: converged in {its} iterations, residual {res:.2e} <= {tol:g}"
        else:
            msg = (f"{method}: NOT converged, residual {res:.2e} > rtol = {tol:g} after "
                   f"{its} iterations (maxiter = {st.maxiter})")
        return LinearSolveInfo(method=method, iterations=its, residual=res, converged=ok,
                               setup_time=t_set, solve_time=t_sol, residual_history=hist,
                               message=msg)

    if st.method == "direct":
        t0 = time.perf_counter()
        try:
            lu = spla.splu(system.to_csr().tocsc())
        except RuntimeError as err:  # "Factor is exactly singular"
            raise LinearSolverError("direct", 0, np.inf, f"SuperLU: {err}") from err
        t1 = time.perf_counter()
        x = np.asarray(lu.solve(b))
        t2 = time.perf_counter()
        res = rel(system.residual(x, b))
        if not (np.all(np.isfinite(x)) and np.isfinite(res)):
            raise LinearSolverError("direct", 0, res, "non-finite solution")
        return x, info("direct", 1, res, t1 - t0, t2 - t1, [res])
    t0 = time.perf_counter()
    pre = st.preconditioner
    method = f"bicgstab+{pre}"
    ilu = None
    if pre == "ilu0":
        ilu = system.split_ilu(st.ordering)
        if ilu is None:  # not an M-matrix: ILU(0) broke down
            method = "bicgstab+jacobi (ilu0 breakdown)"
    if ilu is None and pre != "mg":
        d = system.diagonal
        if not np.all(d != 0.0):
            raise InvalidInput("`system` has a zero diagonal entry: Jacobi cannot scale it")
    t1 = time.perf_counter()
    if x0 is not None:
        res0 = system.residual_norm(x0, b) / bnorm if bnorm > 0 else 0.0
        if res0 <= tol:  # already converged: keep the warm start exactly
            t2 = time.perf_counter()
            return x0.copy(), info(method, 0, res0, t1 - t0, t2 - t1, [res0])
    if pre == "mg":
        mg = multigrid(system, st)
        t1 = time.perf_counter()
        x, its, hist, true = _solve_right(system, mg.apply, b, x0, tol, st.maxiter,
                                          st.divtol, method)
    elif ilu is not None:
        x, its, hist, true = _solve_eisenstat(system, ilu, b, x0, tol, st.maxiter,
                                              st.divtol, method)
    else:
        x, its, hist, true = _solve_jacobi(system, b, x0, tol, st.maxiter, st.divtol, method)
    t2 = time.perf_counter()
    res = true  # each solver ends on the true relative residual of its x
    if not np.isfinite(res):
        raise LinearSolverError(method, its, res, "non-finite solution")
    return x, info(method, its, res, t1 - t0, t2 - t1, hist)


def _solve_right(
    system: StencilSystem,
    precond: Callable[[Array, Array], Array],
    b: Array,
    x0: Array | None,
    rtol: float,
    maxiter: int,
    divtol: float,
    name: str,
) -> tuple[Array, int, list[float], float]:
    """BiCGSTAB on the right-preconditioned ``A M^{-1} y = r0``, ``x = x0 + M^{-1} y``.

    Its residual is the true one in exact arithmetic; the true residual is checked at the
    end and the iteration resumed from the new ``x`` until it is reached or ``maxiter``
    is spent. A warm start solves for the correction, so ``M^{-1}`` is never inverted.
    """
    bnorm = float(np.sqrt(_dot(b, b)))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, [0.0], 0.0
    z = np.empty_like(b)
    seam = system.has_seam
    wr, wc, wv = system.seam_rows, system.seam_cols, system.seam_vals

    def op(v: Array, out: Array) -> Array:
        precond(v, z)
        _matvec(system.S, system.offsets, z, out)
        if seam:
            _seam_add(wr, wc, wv, z, out, 1.0)
        return out

    x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=float)
    r = b.copy() if x0 is None else system.residual(x, b)
    its_total = 0
    hist: list[float] = []
    for _ in range(8):
        rn = float(np.sqrt(_dot(r, r)))
        if rn <= rtol * bnorm or its_total >= maxiter:
            break
        y, its, h = _bicgstab(op, r, None, rtol * bnorm / rn, maxiter - its_total,
                              divtol=divtol, name=name, its_before=its_total)
        its_total += its
        hist.extend(hh * rn / bnorm for hh in h)
        x += precond(y, z)
        r = system.residual(x, b)
        true = float(np.sqrt(_dot(r, r))) / bnorm
        if not np.isfinite(true):
            raise LinearSolverError(name, its_total, true, "non-finite true residual")
    return x, its_total, hist, float(np.sqrt(_dot(r, r))) / bnorm  # r is b - M x


def _solve_jacobi(
    system: StencilSystem,
    b: Array,
    x0: Array | None,
    rtol: float,
    maxiter: int,
    divtol: float,
    name: str,
) -> tuple[Array, int, list[float], float]:
    """BiCGSTAB on ``A D^{-1} y = b``, ``x = D^{-1} y``.

    Its residual is the true one in exact arithmetic; the recurrence drifts from it in
    floating point, so, as for ILU(0), the true residual is checked at the end and the
    iteration resumed with a tighter target until it is reached or ``maxiter`` is spent.
    """
    d = system.diagonal
    tmp = np.empty_like(b)
    seam = system.has_seam
    wr, wc, wv = system.seam_rows, system.seam_cols, system.seam_vals

    def op(v: Array, out: Array) -> Array:
        np.divide(v, d, out=tmp)
        _matvec(system.S, system.offsets, tmp, out)
        if seam:
            _seam_add(wr, wc, wv, tmp, out, 1.0)
        return out

    bnorm = float(np.sqrt(_dot(b, b)))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, [0.0], 0.0
    y = None if x0 is None else x0 * d
    target = rtol
    its_total = 0
    true = np.inf
    hist: list[float] = []
    x = np.zeros_like(b)
    for _ in range(8):
        y, its, h = _bicgstab(op, b, y, target, maxiter - its_total, divtol=divtol, name=name,
                              its_before=its_total)
        its_total += its
        hist.extend(h)
        x = y / d
        r = system.residual(x, b)
        true = float(np.sqrt(_dot(r, r))) / bnorm
        if not np.isfinite(true):
            raise LinearSolverError(name, its_total, true, "non-finite true residual")
        if true <= rtol or its_total >= maxiter:
            break
        target *= 0.5 * rtol / true  # the recurrence drifted from the true residual
    return x, its_total, hist, true


def _solve_eisenstat(
    system: StencilSystem,
    ilu: SplitILU,
    b: Array,
    x0: Array | None,
    rtol: float,
    maxiter: int,
    divtol: float,
    name: str,
) -> tuple[Array, int, list[float], float]:
    """BiCGSTAB on the split ILU(0)-preconditioned system, applied by Eisenstat's trick.

    In the reflected order, solves ``(I+Lh)^{-1} D~^{-1} A (I+Uh)^{-1} y =
    (I+Lh)^{-1} D~^{-1} b`` and returns ``x = (I+Uh)^{-1} y``. The Krylov residual is
    that of the transformed system, so the true residual is checked at the end and the
    iteration resumed with a tighter target until ``||b - A x|| <= rtol ||b||``.
    """
    shape, flips = system.shape, ilu.flips
    bnorm = float(np.sqrt(_dot(b, b)))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, [0.0], 0.0
    bhat = ilu.lower(_reflect_vector(b, shape, flips), np.empty_like(b))
    y = None
    if x0 is not None:
        y = ilu.upper_times(_reflect_vector(x0, shape, flips), np.empty_like(b))

    def true_norm(r: Array) -> float:
        return float(np.sqrt(ilu.true_norm2(r))) / bnorm

    target = rtol
    its_total = 0
    true = np.inf
    hist: list[float] = []
    x: Array | None = None
    for _ in range(8):
        x = None  # not alive beside the Krylov vectors
        y, its, h = _bicgstab(ilu.apply, bhat, y, target, maxiter - its_total, true_norm,
                              divtol=divtol, name=name, its_before=its_total,
                              overwrite_x0=True)
        its_total += its
        hist.extend(h)
        x = _reflect_vector(ilu.upper(y, np.empty_like(y)), shape, flips)
        true = system.residual_norm(x, b) / bnorm
        if not np.isfinite(true):
            raise LinearSolverError(name, its_total, true, "non-finite true residual")
        if true <= rtol or its_total >= maxiter:
            break
        target *= 0.5 * rtol / true  # the recurrence drifted from the true residual
    assert x is not None
    return x, its_total, hist, true


def _bicgstab(
    op: Callable[[Array, Array], Array],
    b: Array,
    x0: Array | None,
    rtol: float,
    maxiter: int,
    true_norm: Callable[[Array], float] | None = None,
    *,
    divtol: float = 1e10,
    name: str = "bicgstab",
    its_before: int = 0,
    overwrite_x0: bool = False,
) -> tuple[Array, int, list[float]]:
    """Unpreconditioned BiCGSTAB (van der Vorst 1992) on ``op(x) = b``.

    ``op(v, out)`` writes into ``out``. Stops when the relative residual is at most
    ``rtol``; with ``true_norm`` (the relative norm of the original system's residual
    belonging to a residual of this one) the test is on that norm instead, evaluated
    only where the ratio of the two norms last seen predicts convergence. Vector work runs
    in small fused numba kernels (five passes per iteration): BLAS threads that spin
    between calls starve the main thread on a busy two-core machine.

    Six vectors of ``b``'s size: ``x, r, rhat, p, v, t`` (``s = r - alpha v`` overwrites
    ``r``, whose old value is not needed again); with ``overwrite_x0`` the iterate is
    ``x0`` itself, not a copy.

    Raises :class:`LinearSolverError` (naming ``name``) when a residual is non-finite or
    exceeds ``divtol * max(1, initial relative residual)``.
    """
    bnorm = float(np.sqrt(_dot(b, b)))
    if bnorm == 0.0:
        return np.zeros_like(b), 0, [0.0]
    v = np.zeros_like(b)
    if x0 is None:
        x = np.zeros_like(b)
        r = b.copy()
    else:
        x = x0 if overwrite_x0 and x0.dtype == np.float64 else np.array(x0, dtype=float)
        r = b - op(x, v)
    rr = _dot(r, r)
    hist = [float(np.sqrt(rr)) / bnorm]
    if not np.isfinite(hist[0]):
        raise LinearSolverError(name, its_before, hist[0], "non-finite initial residual")
    stop = _Stopping(rtol, true_norm, divtol * max(1.0, hist[0]), divtol, name, its_before)
    stop.start(r, hist[-1])
    if stop.done(r, hist[-1]) or maxiter <= 0:
        return x, 0, hist
    its = _iterate(op, b, x, r, v, rr, bnorm, maxiter, hist, stop)
    return x, its, hist


class _Stopping:
    """The stopping and divergence tests of one :func:`_bicgstab` run.

    ``done`` tests the cheap (recurrence) relative residual against ``rtol``, or, with a
    ``true_norm``, the true one, evaluated only where the ratio of the two norms last seen
    predicts convergence. ``check`` raises :class:`LinearSolverError` on a non-finite
    residual or one above ``limit``.
    """

    def __init__(self, rtol: float, true_norm: Callable[[Array], float] | None,
                 limit: float, divtol: float, name: str, its_before: int) -> None:
        self.rtol = rtol
        self.true_norm = true_norm
        self.limit = limit
        self.divtol = divtol
        self.name = name
        self.its_before = its_before
        self.ratio = 1.0

    def start(self, r: Array, cheap: float) -> None:
        """The first ratio of the true to the cheap norm, at the initial residual."""
        if self.true_norm is not None:
            tn = self.true_norm(r)
            self.ratio = tn / max(cheap, 1e-300)

    def check(self, res: float, it: int) -> None:
        if not res <= self.limit:  # also catches nan
            why = "non-finite residual" if not np.isfinite(res) else (
                f"diverged: residual above divtol = {self.divtol:g} times its start")
            raise LinearSolverError(self.name, self.its_before + it, res, why)

    def done(self, vec: Array, cheap: float) -> bool:
        if self.true_norm is None:
            return cheap <= self.rtol
        if self.ratio * cheap > 2.0 * self.rtol:
            return False
        tn = self.true_norm(vec)
        self.ratio = tn / max(cheap, 1e-300)
        return tn <= self.rtol

    def overflow(self, it: int, res: float) -> LinearSolverError:
        return LinearSolverError(self.name, self.its_before + it, res,
                                 "non-finite inner product (overflow)")


def _iterate(
    op: Callable[[Array, Array], Array],
    b: Array,
    x: Array,
    r: Array,
    v: Array,
    rr: float,
    bnorm: float,
    maxiter: int,
    hist: list[float],
    stop: _Stopping,
) -> int:
    """The BiCGSTAB iterations of :func:`_bicgstab` from the residual ``r = b - op(x)``
    (``rr = r . r``, ``v`` zero): updates ``x`` in place, appends to ``hist``, returns the
    iteration count. A breakdown (``rho = 0``, or ``omega = 0``: ``t`` orthogonal to
    ``s``) restarts from the current iterate."""
    rhat = r.copy()
    rho_new = rr
    rho = alpha = omega = 1.0
    v[:] = 0.0
    p = np.zeros_like(b)
    s = r  # s = r - alpha v replaces r (see the docstring)
    tv = np.empty_like(b)
    its = 0
    while its < maxiter:
        its += 1
        if rho_new == 0.0:  # breakdown: restart from the current iterate
            np.subtract(b, op(x, v), out=r)
            rhat[:] = r
            rho_new = _dot(rhat, r)
            stop.check(float(np.sqrt(rho_new)) / bnorm, its)
            p[:] = 0.0
            v[:] = 0.0
            rho = alpha = omega = 1.0
            if rho_new == 0.0:
                break
        beta = (rho_new / rho) * (alpha / omega)
        rho = rho_new
        _p_update(p, r, v, beta, omega)
        op(p, v)
        rv = _dot(rhat, v)
        if not np.isfinite(rv):
            raise stop.overflow(its, hist[-1])
        if rv == 0.0:
            rho_new = 0.0
            continue
        alpha = rho / rv
        ss = _s_update(s, r, alpha, v)
        snorm = float(np.sqrt(ss)) / bnorm
        stop.check(snorm, its)
        if stop.done(s, snorm):
            _axpy(x, alpha, p)
            hist.append(snorm)
            break
        op(s, tv)
        tt, ts = _dot2(tv, s)
        if not (np.isfinite(tt) and np.isfinite(ts)):
            raise stop.overflow(its, snorm)
        omega = ts / tt if tt > 0 else 0.0
        rr, rho_new = _xr_update(x, r, rhat, alpha, p, omega, s, tv)
        hist.append(float(np.sqrt(rr)) / bnorm)
        stop.check(hist[-1], its)
        if stop.done(r, hist[-1]):
            break
        if omega == 0.0:  # breakdown (t orthogonal to s): restart, as for rho = 0
            rho_new = 0.0
    return its
