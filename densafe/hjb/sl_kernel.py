"""The compiled path kernel of the semi-Lagrangian primal (:mod:`densafe.hjb.semilagrangian`).

For a system with compiled parts (:class:`~densafe.verify.CompiledSystem`: ``rhs(x, u, p,
out)`` and ``nominal(x, p, out)``) and the cost eq. (26), ``QuadraticCost(R, reference=u0)``
without a state cost (or with no reference at all), the chain's work per node runs in
numba, node after node, without the GIL (threads on disjoint node ranges,
:func:`densafe.tasks.run_tasks`):

- :func:`paths`: the RK4 path of node ``i`` under its action, the step cost
  ``b_run = sum_m w_m C(x(t_m), u(t_m))``, the interpolated penalty
  ``b_pen = sum_m w_m I[sigma 1_Xd](x(t_m))`` and the landing point ``y_i`` (and the path
  points, when kept) -- what :meth:`_Chain.run` computes with numpy;
- :func:`improve`: the whole improvement of a node -- the lattice of candidate actions,
  u0's own loop (the action 0), the golden-section search per input axis in the lattice
  cells beside the best one and the monotone acceptance test -- each candidate's Q-value
  ``b(a) + gamma (I V)(y(a))`` computed on the fly, so nothing of size
  ``candidates x nodes`` is stored.

The arithmetic is that of the numpy path step by step (the same RK4 stages, projection,
wrap, path weights and interpolation: :func:`~densafe.density.semilagrangian.cell_of` and
:func:`~densafe.density.semilagrangian.corner_of`, inlined; the same lattice order, golden
brackets and iteration counts, the same tie rules), so both give the same ``V`` and policy
up to the rounding of a few sums (``|u - u0|^2_R`` and the RK4 sums are formed in another
order; tests/test_sl_primal.py compares them to 1e-10). The kernels are cached on disk by
what ``rhs`` and ``nominal`` are (:mod:`densafe._jitcache`).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from densafe._jitcache import cached
from densafe.density.semilagrangian import cell_of, corner_of
from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.problem import Cost, Dynamics, QuadraticCost
from densafe.tasks import run_tasks, thread_count

__all__ = ["CompiledChain", "compiled_chain", "why_not", "PARALLEL", "CHECK_NODES"]

Array = NDArray[np.float64]

#: Threads of the kernels: None takes ``numba.get_num_threads()``, False one, True at
#: least two (as :data:`densafe.density.rollout.PARALLEL`). The results do not depend on it.
PARALLEL: bool | None = None
#: Fewest nodes per task.
TASK_NODES = 256
#: Nodes on which the compiled ``rhs`` and ``nominal`` are compared with the problem's
#: ``dynamics`` and the cost's reference before the kernel is used.
CHECK_NODES = 256
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


# ------------------------------------------------------------------------- the kernels
@numba.njit(cache=True, inline="always")
def _interp_at(x2, table, lo, dx, shape, strides, per, i0, i1, th, live):  # type: ignore[no-untyped-def]
    """``(I table)(x2[:, 0])``: the arithmetic of ``interpolate_values``' kernel. ``live``
    (size 0: all) marks the cells, by their lower node, with a nonzero corner; another
    cell gives 0.0 at once, as the sum of its zero terms would."""
    n = x2.shape[0]
    cell_of(x2, 0, lo, dx, shape, per, i0, i1, th)
    if live.shape[0] != 0:
        low = 0
        for k in range(n):
            low += i0[k] * strides[k]
        if not live[low]:
            return 0.0
    s = 0.0
    for c in range(1 << n):
        col, wt = corner_of(c, n, i0, i1, th, strides)
        if wt != 0.0:
            s += wt * table[col]
    return s


@numba.njit(cache=True, inline="always")
def _inputs(act, r, ulo, uhi, deviation, u):  # type: ignore[no-untyped-def]
    """``u = clip(r + act)`` (deviation) or ``act``, with ``np.clip``'s arithmetic."""
    for q in range(u.shape[0]):
        if deviation:
            v = r[q] + act[q]
            if v < ulo[q]:
                v = ulo[q]
            elif v > uhi[q]:
                v = uhi[q]
            u[q] = v
        else:
            u[q] = act[q]


@numba.njit(nogil=True, error_model="numpy", inline="always")
def _path(rhs, nominal, p, X, i, act, c, gk, bk, sk, pen, any_pen, live, path, keep):  # type: ignore[no-untyped-def]
    """The path of node ``i`` under the action ``act`` (m,): returns ``(b_run, b_pen,
    bad)`` with the landing point in ``sk[0]`` (``bad`` the first substep whose state is
    not finite, 0 if none). ``c`` = (R, ulo, uhi, w, h, M, deviation, cost_ref), ``gk`` the
    grid's kernel constants, ``bk`` = (blo, bhi, wrap_on, wlo, wL, wper), ``sk`` the
    scratch arrays (x, x2 = x as a column, xs, k1, k2, k3, k4, u, r, i0, i1, th)."""
    R, ulo, uhi, w, h, M, deviation, cost_ref = c
    lo, dx, shape, strides, per = gk
    blo, bhi, wrap_on, wlo, wL, wper = bk
    x, x2, xs, k1, k2, k3, k4, u, r, i0, i1, th = sk
    n = x.shape[0]
    m = u.shape[0]
    for a in range(n):
        x[a] = X[a, i]
    hh = 0.5 * h
    h6 = h / 6.0
    # the inputs and cost at x, then k1 = F(x, u)
    if cost_ref:
        nominal(x, p, r)
    else:
        for q in range(m):
            r[q] = 0.0
    _inputs(act, r, ulo, uhi, deviation, u)
    rhs(x, u, p, k1)
    cst = 0.0
    for q in range(m):
        s = 0.0
        for j in range(m):
            s += R[q, j] * (u[j] - r[j])
        cst += (u[q] - r[q]) * s
    run = w[0] * cst
    pv = w[0] * pen[i]
    for mm in range(1, M + 1):
        for st in range(1, 4):
            if st == 1:
                for a in range(n):
                    xs[a] = x[a] + hh * k1[a]
            elif st == 2:
                for a in range(n):
                    xs[a] = x[a] + hh * k2[a]
            else:
                for a in range(n):
                    xs[a] = x[a] + h * k3[a]
            if cost_ref and deviation:
                nominal(xs, p, r)
            _inputs(act, r, ulo, uhi, deviation, u)
            if st == 1:
                rhs(xs, u, p, k2)
            elif st == 2:
                rhs(xs, u, p, k3)
            else:
                rhs(xs, u, p, k4)
        finite = True
        for a in range(n):
            v = x[a] + h6 * (k1[a] + 2.0 * k2[a] + 2.0 * k3[a] + k4[a])
            if v < blo[a]:  # np.clip's arithmetic; NaN stays NaN
                v = blo[a]
            elif v > bhi[a]:
                v = bhi[a]
            if wrap_on and wper[a]:
                y = (v - wlo[a]) % wL[a]
                v = wlo[a] + (0.0 if y >= wL[a] else y)
            if not math.isfinite(v):
                finite = False
            x[a] = v
        if not finite:
            return run, pv, mm
        if cost_ref:
            nominal(x, p, r)
        _inputs(act, r, ulo, uhi, deviation, u)
        rhs(x, u, p, k1)
        cst = 0.0
        for q in range(m):
            s = 0.0
            for j in range(m):
                s += R[q, j] * (u[j] - r[j])
            cst += (u[q] - r[q]) * s
        run = run + w[mm] * cst
        if any_pen:
            pv = pv + w[mm] * _interp_at(x2, pen, lo, dx, shape, strides, per, i0, i1, th,
                                         live)
        if keep:
            for a in range(n):
                path[mm - 1, a, i] = x[a]
    return run, pv, 0


@numba.njit(inline="always")
def _scratch(n, m):  # type: ignore[no-untyped-def]
    x = np.empty(n)
    return (x, x.reshape((n, 1)), np.empty(n), np.empty(n), np.empty(n), np.empty(n),
            np.empty(n), np.empty(m), np.empty(m), np.empty(n, np.int64),
            np.empty(n, np.int64), np.empty(n))


@numba.njit(nogil=True, error_model="numpy")
def _q(rhs, nominal, p, X, i, act, c, gk, bk, sk, pen, any_pen, live, path, V, gamma, bad):  # type: ignore[no-untyped-def]
    """The Q-value ``b(act) + gamma (I V)(y(act))`` of node ``i`` (non-finite path:
    ``bad[i]`` set, inf returned)."""
    run, pv, b = _path(rhs, nominal, p, X, i, act, c, gk, bk, sk, pen, any_pen, live, path,
                         False)
    if b != 0:
        if bad[i] == 0 or b < bad[i]:
            bad[i] = b
        return np.inf
    lo, dx, shape, strides, per = gk
    x2, i0, i1, th = sk[1], sk[9], sk[10], sk[11]
    return run + pv + gamma * _interp_at(x2, V, lo, dx, shape, strides, per, i0, i1, th,
                                         live[:0])


def _paths_py(rhs, nominal, p, X, A, c, gk, bk, pen, any_pen, live, path, keep, run, pv, Y, bad,  # type: ignore[no-untyped-def]
              j0, j1):
    n, m = X.shape[0], A.shape[0]
    sk = _scratch(n, m)
    act = np.empty(m)
    x = sk[0]
    for i in range(j0, j1):
        for q in range(m):
            act[q] = A[q, i]
        r_, p_, b = _path(rhs, nominal, p, X, i, act, c, gk, bk, sk, pen, any_pen, live, path,
                             keep)
        run[i] = r_
        pv[i] = p_
        bad[i] = b
        for a in range(n):
            Y[a, i] = x[a]


def _lattice_py(rhs, nominal, p, X, A, qcur, alo, ahi, frac, c, gk, bk, pen, any_pen, live, path,  # type: ignore[no-untyped-def]
                V, gamma, best, qbest, bad, j0, j1):
    """The lattice (itertools.product order, the first input slowest) and the action 0
    (deviation mode) per node: ``best``, ``qbest`` (strict improvement over ``qcur``)."""
    n, m = X.shape[0], A.shape[0]
    nc = frac.shape[0]
    deviation = c[6]
    total = nc**m
    sk = _scratch(n, m)
    cand = np.empty(m)
    bq = np.empty(m)
    for i in range(j0, j1):
        for q in range(m):
            bq[q] = A[q, i]
        qb = qcur[i]
        for j in range(total + (1 if deviation else 0)):
            if j < total:
                rem = j
                for q in range(m - 1, -1, -1):
                    cq = rem % nc
                    rem //= nc
                    cand[q] = alo[q, i] + frac[cq] * (ahi[q, i] - alo[q, i])
            else:
                for q in range(m):
                    cand[q] = 0.0
            qc = _q(rhs, nominal, p, X, i, cand, c, gk, bk, sk, pen, any_pen, live, path, V, gamma,
                    bad)
            if qc < qb:
                qb = qc
                for q in range(m):
                    bq[q] = cand[q]
        for q in range(m):
            best[q, i] = bq[q]
        qbest[i] = qb


def _golden_py(rhs, nominal, p, X, A, qcur, left, right, its, c, gk, bk, pen, any_pen, live, path,  # type: ignore[no-untyped-def]
               V, gamma, best, qbest, out, bad, j0, j1):
    """Golden section per input axis in ``[left, right]`` (``its[k]`` iterations, as the
    numpy path's global count), then the monotone acceptance test into ``out``."""
    n, m = X.shape[0], A.shape[0]
    r = (math.sqrt(5.0) - 1.0) / 2.0
    sk = _scratch(n, m)
    bq = np.empty(m)
    ac = np.empty(m)
    for i in range(j0, j1):
        for q in range(m):
            bq[q] = best[q, i]
        qb = qbest[i]
        for k in range(m):
            lft = left[k, i]
            rgt = right[k, i]
            cc = rgt - r * (rgt - lft)
            d = lft + r * (rgt - lft)
            for q in range(m):
                ac[q] = bq[q]
            ac[k] = cc
            fc = _q(rhs, nominal, p, X, i, ac, c, gk, bk, sk, pen, any_pen, live, path, V,
                    gamma, bad)
            ac[k] = d
            fd = _q(rhs, nominal, p, X, i, ac, c, gk, bk, sk, pen, any_pen, live, path, V,
                    gamma, bad)
            for _ in range(its[k]):
                go_left = fc < fd
                if go_left:
                    rgt = d
                    new = rgt - r * (rgt - lft)
                else:
                    lft = cc
                    new = lft + r * (rgt - lft)
                ac[k] = new
                fn = _q(rhs, nominal, p, X, i, ac, c, gk, bk, sk, pen, any_pen, live, path, V,
                        gamma, bad)
                if go_left:
                    cc, d, fc, fd = new, cc, fn, fc
                else:
                    cc, d, fc, fd = d, new, fd, fn
            if fc < qb:
                bq[k] = cc
                qb = fc
            if fd < qb:
                bq[k] = d
                qb = fd
        eps = 1e-12 * (1.0 + abs(qcur[i]))
        take = qb < qcur[i] - eps
        for q in range(m):
            out[q, i] = bq[q] if take else A[q, i]


_paths_kernel = cached(numba.njit(nogil=True, error_model="numpy")(_paths_py))
_lattice_kernel = cached(numba.njit(nogil=True, error_model="numpy")(_lattice_py))
_golden_kernel = cached(numba.njit(nogil=True, error_model="numpy")(_golden_py))


# ------------------------------------------------------------------------- the wrapper
def _parts(compiled: Any) -> tuple[Any, Any, Array]:
    rhs = getattr(compiled, "rhs", None)
    nominal = getattr(compiled, "nominal", None)
    p = getattr(compiled, "p", None)
    if not (hasattr(rhs, "py_func") and hasattr(nominal, "py_func") and p is not None):
        raise InvalidInput("`compiled` must be a densafe.verify.CompiledSystem (numba "
                           "`rhs`, `nominal` and `p`)")
    pa = np.ascontiguousarray(np.asarray(p, dtype=float))
    if pa.ndim != 1:
        raise InvalidInput(f"`compiled` p must be a 1-D parameter array, got shape {pa.shape}")
    return rhs, nominal, pa


def why_not(grid: Grid, dynamics: Dynamics, cost: Cost, lo: Array, hi: Array,
            compiled: Any) -> str:
    """Why the compiled kernel cannot stand in for the numpy path ('' when it can).

    It can for a :class:`~densafe.problem.QuadraticCost` without a state cost whose
    reference is None or equals ``compiled.nominal``, with ``compiled.rhs`` equal to
    ``dynamics``: both compared on :data:`CHECK_NODES` nodes of the grid (every
    ``size // CHECK_NODES``-th; inputs of the box, fixed seed) to 1e-12 relative (the
    reference) and 1e-9 relative (the dynamics)."""
    if compiled is None:
        return "no compiled parts"
    if not isinstance(cost, QuadraticCost):
        return f"the cost is a {type(cost).__name__}, not a QuadraticCost"
    if cost.state_cost is not None:
        return "the cost has a state cost (a Python callable)"
    rhs, nominal, p = _parts(compiled)
    n, m = grid.ndim, lo.size
    if cost.R.shape != (m, m):
        return "the cost's R does not match the input box"
    idx = np.unique(np.linspace(0, grid.size - 1, min(CHECK_NODES, grid.size)).astype(np.int64))
    X = np.ascontiguousarray(grid.points().reshape(n, -1)[:, idx])
    rng = np.random.default_rng(20261221)
    U = lo[:, None] + (hi - lo)[:, None] * rng.random((m, idx.size))
    try:
        F = np.asarray(dynamics(X, U), dtype=float).reshape(n, -1)
        ref = None if cost.reference is None else cost.ref(X).reshape(m, -1)
    except Exception as err:  # noqa: BLE001 - not comparable: the numpy path decides
        return f"the dynamics or the reference cannot be compared ({type(err).__name__})"
    out = np.empty(n)
    uo = np.empty(m)
    for j in range(idx.size):
        xj = np.ascontiguousarray(X[:, j])
        rhs(xj, np.ascontiguousarray(U[:, j]), p, out)
        with np.errstate(invalid="ignore"):  # inf == inf agrees (the paths then fail)
            same = (out == F[:, j]) | (np.abs(out - F[:, j])
                                       <= 1e-9 * np.maximum(1.0, np.abs(F[:, j])))
        if not np.all(same):
            return f"the compiled rhs differs from `dynamics` at node {int(idx[j])}"
        if ref is not None:
            nominal(xj, p, uo)
            if not np.all(np.abs(uo - ref[:, j]) <= 1e-12 * np.maximum(1.0, np.abs(ref[:, j]))):
                return (f"the cost's reference differs from the compiled nominal at node "
                        f"{int(idx[j])}")
    return ""


def _live_cells(grid: Grid, table: Array) -> NDArray[np.bool_]:
    """The nodes that are the lower corner of a cell with a nonzero ``table`` value
    (conservative: a superset, the axes rolled)."""
    live = (table != 0).reshape(grid.shape)
    for k in range(grid.ndim):
        live = live | np.roll(live, -1, axis=k)
    return np.ascontiguousarray(live.ravel())


class CompiledChain:
    """The chain's paths and the improvement in the compiled kernels (module doc).

    Parameters
    ----------
    grid : Grid
    compiled : CompiledSystem
    cost : QuadraticCost
        Without a state cost (:func:`why_not` says whether it fits).
    lo, hi : ndarray, shape (m,)
        The input box.
    deviation : bool
        Actions are deviations from the reference (``clip(u0 + a)``), else inputs.
    pen : ndarray, shape (size,)
        The penalty at the nodes.
    weights : ndarray, shape (substeps + 1,)
        The path weights.
    dt, gamma : float
    substeps : int
    """

    def __init__(self, grid: Grid, compiled: Any, cost: QuadraticCost, lo: Array, hi: Array,
                 deviation: bool, pen: Array, weights: Array, dt: float, gamma: float,
                 substeps: int) -> None:
        self.grid = grid
        self.rhs, self.nominal, self.p = _parts(compiled)
        self.X = np.ascontiguousarray(grid.points().reshape(grid.ndim, -1))
        self.pen = np.ascontiguousarray(pen.ravel(), dtype=float)
        self.any_pen = bool(np.any(self.pen != 0))
        self.live = _live_cells(grid, self.pen)
        self.gamma = float(gamma)
        per = np.asarray(grid.periodic, dtype=np.bool_)
        self.c = (np.ascontiguousarray(cost.R, dtype=float), np.ascontiguousarray(lo),
                  np.ascontiguousarray(hi), np.ascontiguousarray(weights, dtype=float),
                  float(dt) / int(substeps), int(substeps), bool(deviation),
                  cost.reference is not None)
        self.gk = grid.kernel_constants()
        self.bk = (np.ascontiguousarray(np.where(per, -np.inf, grid.lo)),
                   np.ascontiguousarray(np.where(per, np.inf, grid.hi)), bool(grid.any_periodic),
                   np.ascontiguousarray(grid.lo, dtype=float),
                   np.ascontiguousarray(np.where(per, grid.hi - grid.lo, 1.0)), per)
        self.M = int(substeps)

    def _tasks(self, kernel: Any, *args: Any) -> None:
        N = self.X.shape[1]
        T = max(1, min(thread_count(PARALLEL), N // TASK_NODES))
        if T == 1:
            kernel(*args, 0, N)
            return
        kernel(*args, 0, 0)  # compile (or load) here, not in a worker
        ntask = min(4 * T, max(1, N // TASK_NODES))
        cut = [N * j // ntask for j in range(ntask + 1)]
        run_tasks(lambda j: kernel(*args, cut[j], cut[j + 1]), ntask, T)

    @staticmethod
    def _raise_bad(bad: NDArray[np.int64]) -> None:
        hit = bad > 0
        if np.any(hit):
            raise InvalidInput(f"the paths of {int(hit.sum())} nodes are not finite after "
                               f"{int(bad[hit].min())} substeps: the dynamics are not finite "
                               "there")

    def run(self, a: Array, keep: bool = False) -> tuple[Array, Array, Array, list[Array]]:
        """``(b_run, b_pen, y, path)`` for the actions ``a`` ``(m, N)`` of all nodes."""
        n, N = self.X.shape
        A = np.ascontiguousarray(a, dtype=float)
        run, pv, Y = np.empty(N), np.empty(N), np.empty((n, N))
        bad = np.zeros(N, dtype=np.int64)
        path = np.empty((self.M if keep else 0, n, N if keep else 0))
        self._tasks(_paths_kernel, self.rhs, self.nominal, self.p, self.X, A, self.c, self.gk,
                    self.bk, self.pen, self.any_pen, self.live, path, keep, run, pv, Y, bad)
        self._raise_bad(bad)
        return run, pv, Y, [path[k] for k in range(path.shape[0])]

    def improve(self, V: Array, a: Array, q_cur: Array, alo: Array, ahi: Array, span: Array,
                n_candidates: int, refine_tol: float) -> Array:
        """One monotone improvement (the numpy path's ``_improve``, node by node)."""
        n, N = self.X.shape
        m = a.shape[0]
        A = np.ascontiguousarray(a, dtype=float)
        Vf = np.ascontiguousarray(V, dtype=float).ravel()
        qc = np.ascontiguousarray(q_cur, dtype=float)
        alo_c = np.ascontiguousarray(alo, dtype=float)
        ahi_c = np.ascontiguousarray(ahi, dtype=float)
        frac = np.linspace(0.0, 1.0, n_candidates)
        best, qbest = np.empty((m, N)), np.empty(N)
        bad = np.zeros(N, dtype=np.int64)
        nopath = np.empty((0, n, 0))
        self._tasks(_lattice_kernel, self.rhs, self.nominal, self.p, self.X, A, qc, alo_c,
                    ahi_c, frac, self.c, self.gk, self.bk, self.pen, self.any_pen, self.live,
                    nopath, Vf,
                    self.gamma, best, qbest, bad)
        self._raise_bad(bad)
        # the golden brackets and the numpy path's global iteration count per axis
        cell = (ahi_c - alo_c) / (n_candidates - 1)
        left = np.ascontiguousarray(np.maximum(best - cell, alo_c))
        right = np.ascontiguousarray(np.minimum(best + cell, ahi_c))
        its = np.zeros(m, dtype=np.int64)
        for k in range(m):
            tol = refine_tol * float(span[k, 0])
            width = float(np.max(right[k] - left[k])) if N else 0.0
            its[k] = max(0, math.ceil(math.log(max(tol, 1e-300) / max(width, 1e-300))
                                      / math.log(GOLDEN)))
        out = np.empty((m, N))
        self._tasks(_golden_kernel, self.rhs, self.nominal, self.p, self.X, A, qc, left, right,
                    its, self.c, self.gk, self.bk, self.pen, self.any_pen, self.live,
                    nopath, Vf,
                    self.gamma, best, qbest, out, bad)
        self._raise_bad(bad)
        return out


def compiled_chain(grid: Grid, dynamics: Dynamics, cost: Cost, lo: Array, hi: Array,
                   deviation: bool, pen: Array, weights: Array, dt: float, gamma: float,
                   substeps: int, compiled: Any) -> tuple[CompiledChain | None, str]:
    """The :class:`CompiledChain`, or None and the reason (:func:`why_not`)."""
    reason = why_not(grid, dynamics, cost, lo, hi, compiled)
    if reason:
        return None, reason
    assert isinstance(cost, QuadraticCost)
    return CompiledChain(grid, compiled, cost, lo, hi, deviation, pen, weights, dt, gamma,
                         substeps), ""
