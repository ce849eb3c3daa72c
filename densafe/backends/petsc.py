"""The primal-dual loop on PETSc and MPI: ``mpiexec -n K python ...`` (issue 11).

The grid is distributed by a PETSc ``DMDA`` (:class:`GridLayout`): its first
``d = min(n, 3)`` axes are split over the ranks (``DMDA`` has at most three dimensions);
the remaining axes ride along as the ``dof`` components of each ``DMDA`` point, so a
rank owns a box of whole hyper-rows. Periodic axes among the split ones are ``PERIODIC``
boundaries of the ``DMDA``, whose ghost points then wrap; periodic axes among the riding
ones wrap inside a rank. Stencil ``STAR``, width 1: the upwind scheme's own.

On that layout:

- the policy evaluation ``(kappa I - A_u) V = C_u + sigma 1_Xd`` (MATH.md) is assembled
  row by row on each rank's owned nodes into a distributed AIJ matrix (forward neighbour
  on axis k ``-max(f_k, 0)/dx_k``, backward ``-max(-f_k, 0)/dx_k``, diagonal ``kappa`` plus
  their magnitudes; a neighbour past a bounded edge contributes nothing) and solved by a
  PETSc KSP (:class:`KSPSettings`: BiCGSTAB with block-Jacobi/ILU(0) by default);
- policy improvement is the serial one (:func:`densafe.solve_hjb`: the fused exact step
  :func:`~densafe.hjb.improve.improve_compact`, or the lattice search and refinement on
  :func:`~densafe.hjb.improve.hamiltonian_from_value`), run on each rank's ghosted box
  (the ``DMDA``'s local vector of ``V``): every owned node sees its neighbours there, so
  its input is the serial one bit for bit; the ghost nodes' inputs are dropped
  (:func:`solve_hjb_petsc`, the stopping test of :func:`densafe.solve_hjb`);
- the discrete adjoint ``(kappa I - A_u)^T rho = phi_+`` is solved on the transposed
  matrix (:func:`density_adjoint_petsc`);
- KDE splits the trajectories over the ranks: every rank draws the same initial states
  from the same seed, simulates its contiguous share and scatters it onto the grid; the
  densities are summed by MPI (:func:`density_kde_petsc`): the serial result to rounding;
- Algorithm 1 (:func:`synthesize_petsc`) is :func:`densafe.synthesize` with every
  maximum and sum over the grid an MPI reduction; the history records are the same.

petsc4py and mpi4py are imported only when a function here is called; without them a
clear ImportError names the ``mpi`` extra and ``make test-mpi``.

References
----------
S. Balay et al., *PETSc/TAO Users Manual*, ANL-21/39, Argonne National Laboratory (DMDA,
KSP, MatMPIAIJ).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from densafe._validate import policy_array
from densafe.engine import Engine
from densafe.errors import InvalidArgumentType, InvalidInput, SolverFailure
from densafe.grid import Grid
from densafe.hjb.improve import (
    AffineQuadraticModel,
    CompactModel,
    GridWalk,
    hamiltonian_from_value,
    improve_compact,
    input_lattice,
    probe_affine_quadratic,
    refine_inputs,
    search_inputs,
)
from densafe.hjb.solver import HJBSettings, HJBSolution
from densafe.problem import ControlAffine, QuadraticCost, SafeControlProblem, as_input_box

__all__ = [
    "KSPSettings",
    "GridLayout",
    "PolicyIteration",
    "solve_hjb_petsc",
    "density_adjoint_petsc",
    "density_kde_petsc",
    "synthesize_petsc",
    "import_petsc",
]

Array = NDArray[np.float64]

_INSTALL_HINT = (
    "the PETSc backend needs petsc4py and mpi4py: `pip install 'densafe[mpi]'` (a PETSc "
    "build), or on Debian `make test-mpi`, which installs python3-petsc4py and "
    "python3-mpi4py and a matching environment in build/venv-mpi"
)


def import_petsc() -> tuple[Any, Any]:
    """``(PETSc, MPI)``, initializing petsc4py on first use.

    Sets ``PETSC_DIR`` to Debian's installed PETSc when it is unset and one is there.

    Raises
    ------
    ImportError
        Naming the ``mpi`` extra and ``make test-mpi`` when petsc4py or mpi4py is missing.
    """
    if "PETSC_DIR" not in os.environ:
        base = "/usr/lib/petscdir"
        if os.path.isdir(base):
            for name in sorted(os.listdir(base), reverse=True):
                real = os.path.join(base, name, "x86_64-linux-gnu-real")
                if name.startswith("petsc") and os.path.isdir(real):
                    os.environ["PETSC_DIR"] = real
                    break
    try:
        import petsc4py

        petsc4py.init()  # a no-op once initialized
        from mpi4py import MPI
        from petsc4py import PETSc
    except ImportError as err:
        raise ImportError(f"{_INSTALL_HINT} ({err})") from err
    return PETSc, MPI


# ------------------------------------------------------------------------ settings
KSP_PRESETS: dict[str, dict[str, Any]] = {
    "bjacobi-ilu": {"ksp_type": "bcgs", "pc_type": "bjacobi", "sub_pc_type": "ilu"},
    "asm-ilu": {"ksp_type": "bcgs", "pc_type": "asm", "sub_pc_type": "ilu"},
    "hypre": {"ksp_type": "bcgs", "pc_type": "hypre", "sub_pc_type": "none"},
    "gmres-bjacobi-ilu": {"ksp_type": "gmres", "pc_type": "bjacobi", "sub_pc_type": "ilu"},
}


@dataclass(frozen=True)
class KSPSettings:
    """The PETSc Krylov solver of the policy evaluation and of the adjoint.

    The tolerance is taken from :class:`~densafe.hjb.LinearSolverSettings` (``rtol``,
    ``maxiter``, ``divtol``): the test is on the true residual ``||b - M V|| / ||b||``
    (right preconditioning, unpreconditioned norm), as the serial solvers'. PETSc options
    with the prefix ``densafe_`` (``-densafe_ksp_type gmres``, ``-densafe_pc_asm_overlap 2``)
    override these fields at run time.

    Parameters
    ----------
    ksp_type : str
        A PETSc ``KSPType`` (``"bcgs"`` is BiCGSTAB).
    pc_type : str
        A PETSc ``PCType``: ``"bjacobi"`` (one block per rank), ``"asm"`` (overlapping
        Schwarz) or ``"hypre"`` (BoomerAMG).
    sub_pc_type : str
        The preconditioner of each block of ``bjacobi``/``asm`` (``"ilu"``: ILU(0)).
    asm_overlap : int
        Overlap of ``asm``.
    """

    ksp_type: str = "bcgs"
    pc_type: str = "bjacobi"
    sub_pc_type: str = "ilu"
    asm_overlap: int = 1

    def __post_init__(self) -> None:
        for name in ("ksp_type", "pc_type", "sub_pc_type"):
            v = getattr(self, name)
            if not isinstance(v, str) or not v:
                raise InvalidInput(f"`{name}` must be a non-empty PETSc type name, got {v!r}")
        if isinstance(self.asm_overlap, bool) or not isinstance(self.asm_overlap, int) \
                or self.asm_overlap < 0:
            raise InvalidInput(
                f"`asm_overlap` must be a non-negative int, got {self.asm_overlap!r}")

    @classmethod
    def preset(cls, name: str) -> KSPSettings:
        """One of :data:`KSP_PRESETS`: ``"bjacobi-ilu"`` (default), ``"asm-ilu"``, ``"hypre"``,
        ``"gmres-bjacobi-ilu"``."""
        try:
            return cls(**KSP_PRESETS[name])
        except KeyError:
            raise InvalidInput(
                f"`name` must be one of {sorted(KSP_PRESETS)}, got {name!r}") from None

    @property
    def label(self) -> str:
        sub = f"/{self.sub_pc_type}" if self.pc_type in ("bjacobi", "asm") else ""
        return f"{self.ksp_type}+{self.pc_type}{sub}"


# -------------------------------------------------------------------------- layout
class GridLayout:
    """A :class:`~densafe.grid.Grid` distributed by a PETSc ``DMDA``.

    Grid axis ``k < d = min(n, 3)`` is ``DMDA`` dimension ``d - 1 - k`` (so that a rank's
    piece of a PETSc vector is its box of the grid in C order); axes ``k >= d`` are the
    ``dof`` components. Every grid node is one entry of a global vector; the PETSc global
    number of a rank's ``j``-th owned node (C order in its box) is ``start + j``.

    Parameters
    ----------
    grid : Grid
    comm : mpi4py or petsc4py communicator, optional
        Default ``COMM_WORLD``.

    Attributes
    ----------
    owned : tuple of slice
        The rank's box of the grid, one slice per axis (full on the riding axes).
    shape : tuple of int
        Its shape.
    size : int
        Its number of nodes.
    start : int
        The PETSc global number of its first node.
    """

    def __init__(self, grid: Grid, comm: Any = None) -> None:
        if not isinstance(grid, Grid):
            raise InvalidArgumentType(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
        PETSc, MPI = import_petsc()
        self.PETSc = PETSc
        self.grid = grid
        if comm is None:
            pcomm = PETSc.COMM_WORLD
        elif isinstance(comm, PETSc.Comm):
            pcomm = comm
        else:
            pcomm = PETSc.Comm(comm)
        self.pcomm = pcomm
        self.comm = pcomm.tompi4py()
        self.rank = int(self.comm.Get_rank())
        self.nranks = int(self.comm.Get_size())
        n = grid.ndim
        d = min(n, 3)
        self.d = d
        inner = grid.shape[d:]
        self.dof = int(np.prod(inner, dtype=np.int64)) if inner else 1
        B = PETSc.DM.BoundaryType
        sizes = tuple(grid.shape[d - 1 - j] for j in range(d))
        bt = tuple(B.PERIODIC if grid.periodic[d - 1 - j] else B.NONE for j in range(d))
        for j in range(d):
            if sizes[j] < 2:
                raise InvalidInput(f"the PETSc backend needs at least 2 nodes on axis {d - 1 - j}")
        da = PETSc.DMDA().create(
            dim=d, dof=self.dof, sizes=sizes, boundary_type=bt,
            stencil_type=PETSc.DMDA.StencilType.STAR, stencil_width=1, comm=pcomm,
            setup=False,
        )
        da.setUp()
        self.da = da
        ranges = da.getRanges()
        granges = da.getGhostRanges()
        own = [ranges[d - 1 - k] for k in range(d)]
        ghost = [granges[d - 1 - k] for k in range(d)]
        self.owned = tuple(slice(a, b) for a, b in own) + tuple(slice(0, m) for m in inner)
        self.shape = tuple(b - a for a, b in own) + tuple(inner)
        self.ghost_shape = tuple(b - a for a, b in ghost) + tuple(inner)
        # the owned box inside the ghosted box
        self.in_ghost = tuple(slice(a - ga, b - ga) for (a, b), (ga, _) in zip(own, ghost,
                                                                                strict=True)) \
            + tuple(slice(0, m) for m in inner)
        self.size = int(np.prod(self.shape, dtype=np.int64))
        self._gvec = da.createGlobalVec()
        self._lvec = da.createLocalVec()
        self.start = int(self._gvec.getOwnershipRange()[0])
        if self._gvec.getLocalSize() != self.size:
            raise RuntimeError("DMDA layout: local vector size differs from the owned box")

    # ---------------------------------------------------------------- reductions
    def sum(self, v: float) -> float:
        from mpi4py import MPI

        return float(self.comm.allreduce(float(v), op=MPI.SUM))

    def max(self, v: float) -> float:
        from mpi4py import MPI

        return float(self.comm.allreduce(float(v), op=MPI.MAX))

    def all(self, v: bool) -> bool:
        from mpi4py import MPI

        return bool(self.comm.allreduce(bool(v), op=MPI.LAND))

    # ---------------------------------------------------------------- fields
    def points(self) -> Array:
        """Coordinates of the owned nodes, shape ``(n, *shape)``."""
        axes = [a[s] for a, s in zip(self.grid.axes, self.owned, strict=True)]
        return np.stack(np.meshgrid(*axes, indexing="ij"))

    def local(self, full: ArrayLike, lead: int = 0) -> Array:
        """The owned block of a full-grid field of shape ``(*lead_shape, *grid.shape)``."""
        a = np.asarray(full)
        idx = (slice(None),) * lead + self.owned
        return np.ascontiguousarray(a[idx])

    def gather(self, block: Array, root: int | None = None) -> Array | None:
        """The full field from the owned blocks ``(*lead, *shape)``: on every rank
        (``root=None``) or on ``root`` only (None elsewhere)."""
        lead = block.shape[: block.ndim - self.grid.ndim]
        pieces = (self.comm.allgather((self.owned, block)) if root is None
                  else self.comm.gather((self.owned, block), root=root))
        if pieces is None:
            return None
        out = np.empty(lead + self.grid.shape, dtype=block.dtype)
        for owned, b in pieces:
            out[(slice(None),) * len(lead) + tuple(owned)] = b
        return out

    def vec(self, block: Array | None = None) -> Any:
        """A new PETSc global vector, filled from an owned block when given."""
        v = self.da.createGlobalVec()
        if block is not None:
            v.getArray()[:] = np.asarray(block, dtype=float).ravel()
        return v

    def ghosted(self, block: Array) -> Array:
        """The owned block with its ghost layer from the neighbouring ranks (the DMDA's
        local vector), shape ``ghost_shape``."""
        self._gvec.getArray()[:] = np.asarray(block, dtype=float).ravel()
        self.da.globalToLocal(self._gvec, self._lvec)
        return np.array(self._lvec.getArray(readonly=True)).reshape(self.ghost_shape)

    @cached_property
    def ghost_walk(self) -> GridWalk:
        """The ghosted box as a :class:`~densafe.hjb.improve.GridWalk` for the fused
        improvement kernels: split axes bounded (the DMDA's ghosts hold the neighbours,
        periodic wraps included; past a bounded edge there is none), riding axes as the
        grid's."""
        _, dx, _, _, _ = self.grid.kernel_constants()
        shape = np.asarray(self.ghost_shape, dtype=np.int64)
        strides = np.ones(shape.size, dtype=np.int64)
        for k in range(shape.size - 2, -1, -1):
            strides[k] = strides[k + 1] * shape[k + 1]
        periodic = np.array([k >= self.d and self.grid.periodic[k]
                             for k in range(self.grid.ndim)], dtype=np.bool_)
        return GridWalk(shape, strides, periodic, np.ascontiguousarray(dx, dtype=float))

    def ghost_points(self) -> Array:
        """Coordinates of the ghosted box's nodes, shape ``(n, *ghost_shape)`` (a ghost
        across a periodic seam has the coordinates of the node it copies)."""
        axes = []
        for k in range(self.grid.ndim):
            first = self.owned[k].start - self.in_ghost[k].start
            idx = (first + np.arange(self.ghost_shape[k])) % self.grid.shape[k]
            axes.append(self.grid.axes[k][idx])
        return np.stack(np.meshgrid(*axes, indexing="ij"))

    def to_ghost_box(self, block: Array, lead: int = 0) -> Array:
        """An owned block ``(*lead_shape, *shape)`` extended to the ghosted box by
        repeating its edge values: for inputs at ghost nodes whose results are dropped."""
        width = [(0, 0)] * lead + [(g.start, gs - g.stop) for g, gs in
                                   zip(self.in_ghost, self.ghost_shape, strict=True)]
        return np.pad(np.asarray(block, dtype=float), width, mode="edge")

    def owned_of_ghost(self, ghost: Array, lead: int = 0) -> Array:
        """The owned block of a field on the ghosted box (contiguous)."""
        return np.ascontiguousarray(ghost[(slice(None),) * lead + self.in_ghost])

    def _padded(self, ghost: Array, fill: float) -> Array:
        """Pad the ghosted box by one layer: ``fill`` past a bounded edge (and on split
        axes, where the DMDA's ghosts already carry periodic wraps), wrap on riding
        periodic axes."""
        out = ghost
        for k in range(self.grid.ndim):
            width = [(0, 0)] * self.grid.ndim
            width[k] = (1, 1)
            if k >= self.d and self.grid.periodic[k]:
                out = np.pad(out, width, mode="wrap")
            else:
                out = np.pad(out, width, mode="constant", constant_values=fill)
        return out

    def neighbours(self, ghost: Array, fill: float) -> tuple[list[Array], list[Array]]:
        """``back[k], fwd[k]``: the values at ``I - e_k`` and ``I + e_k`` for every owned
        node ``I`` (``fill`` where that neighbour does not exist), from a ghosted field."""
        p = self._padded(ghost, fill)
        base = [slice(s.start + 1, s.stop + 1) for s in self.in_ghost]
        back, fwd = [], []
        for k in range(self.grid.ndim):
            lo = list(base)
            hi = list(base)
            lo[k] = slice(base[k].start - 1, base[k].stop - 1)
            hi[k] = slice(base[k].start + 1, base[k].stop + 1)
            back.append(p[tuple(lo)])
            fwd.append(p[tuple(hi)])
        return back, fwd

    @cached_property
    def columns(self) -> tuple[list[Array], list[Array]]:
        """PETSc global numbers of the backward and forward neighbours of the owned
        nodes, int64, ``-1`` where the neighbour is missing (bounded edge)."""
        idx = self.start + np.arange(self.size, dtype=float).reshape(self.shape)
        back, fwd = self.neighbours(self.ghosted(idx), -1.0)
        return ([np.rint(b).astype(np.int64) for b in back],
                [np.rint(f).astype(np.int64) for f in fwd])

    def differences(self, V: Array) -> tuple[Array, Array]:
        """``D^+ V, D^- V`` on the owned nodes, each ``(n, *shape)``; zero where the
        neighbour is missing (as :func:`densafe.hjb.operator.forward_backward_differences`)."""
        back, fwd = self.neighbours(self.ghosted(V), np.nan)
        n = self.grid.ndim
        Dp = np.empty((n,) + self.shape)
        Dm = np.empty((n,) + self.shape)
        for k in range(n):
            dx = self.grid.spacing[k]
            Dp[k] = np.where(np.isnan(fwd[k]), 0.0, (fwd[k] - V) / dx)
            Dm[k] = np.where(np.isnan(back[k]), 0.0, (V - back[k]) / dx)
        return Dp, Dm

    # ---------------------------------------------------------------- the system
    def system_csr(self, drift: Array, kappa: float
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64], Array]:
        """Local rows of ``kappa I - A_u`` in CSR form ``(indptr, cols, values)`` with
        global column numbers, sorted in every row; ``drift`` ``(n, *shape)``."""
        n = self.grid.ndim
        N = self.size
        back, fwd = self.columns
        K = 2 * n + 1
        cols = np.empty((K, N), dtype=np.int64)
        vals = np.zeros((K, N))
        f = np.asarray(drift, dtype=float).reshape(n, N)
        for k in range(n):
            dx = self.grid.spacing[k]
            cb = back[k].ravel()
            cf = fwd[k].ravel()
            cols[k] = cb
            cols[K - 1 - k] = cf
            vals[k] = np.where(cb >= 0, -np.maximum(-f[k], 0.0) / dx, 0.0)
            vals[K - 1 - k] = np.where(cf >= 0, -np.maximum(f[k], 0.0) / dx, 0.0)
        cols[n] = self.start + np.arange(N)
        vals[n] = kappa - (vals.sum(axis=0) - vals[n])  # kappa + sum of the off-diagonal rates
        cols = cols.T
        vals = vals.T
        key = np.where(cols >= 0, cols, np.iinfo(np.int64).max)
        order = np.argsort(key, axis=1, kind="stable")
        cols = np.take_along_axis(cols, order, axis=1)
        vals = np.take_along_axis(vals, order, axis=1)
        valid = cols >= 0
        indptr = np.concatenate([[0], np.cumsum(valid.sum(axis=1))]).astype(np.int64)
        return indptr, cols[valid], vals[valid]

    def matrix(self, drift: Array, kappa: float) -> Any:
        """The distributed PETSc AIJ matrix of ``kappa I - A_u``."""
        PETSc = self.PETSc
        indptr, cols, vals = self.system_csr(drift, kappa)
        IT = PETSc.IntType
        A = PETSc.Mat().createAIJ(
            size=((self.size, self.grid.size), (self.size, self.grid.size)),
            csr=(indptr.astype(IT), cols.astype(IT), vals), comm=self.pcomm,
        )
        A.assemble()
        return A


# --------------------------------------------------------------------------- solver
@dataclass
class _SolveInfo:
    converged: bool
    iterations: int
    residual: float
    reason: int
    method: str


class _KSP:
    """One PETSc KSP with the densafe tolerance semantics."""

    def __init__(self, layout: GridLayout, ksp: KSPSettings, prefix: str = "densafe_") -> None:
        PETSc = layout.PETSc
        self.layout = layout
        self.settings = ksp
        self.ksp = PETSc.KSP().create(comm=layout.pcomm)
        self.ksp.setOptionsPrefix(prefix)
        opts = PETSc.Options(prefix)
        self.ksp.setType(ksp.ksp_type)
        pc = self.ksp.getPC()
        pc.setType(ksp.pc_type)
        if ksp.pc_type in ("bjacobi", "asm") and not opts.hasName("sub_pc_type"):
            opts["sub_pc_type"] = ksp.sub_pc_type
            self._set = ["sub_pc_type"]
        else:
            self._set = []
        if ksp.pc_type == "asm" and not opts.hasName("pc_asm_overlap"):
            pc.setASMOverlap(ksp.asm_overlap)
        if ksp.pc_type == "hypre":
            pc.setHYPREType("boomeramg")
        self.ksp.setPCSide(PETSc.PC.Side.RIGHT)
        self.ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        self.ksp.setFromOptions()

    def solve(self, A: Any, b: Array, x0: Array | None, rtol: float, maxiter: int,
              divtol: float) -> tuple[Array, _SolveInfo]:
        lay = self.layout
        self.ksp.setOperators(A)
        self.ksp.setTolerances(rtol=rtol, atol=0.0, divtol=divtol, max_it=maxiter)
        bv = lay.vec(b)
        xv = lay.vec(x0 if x0 is not None else None)
        if x0 is None:
            xv.set(0.0)
        self.ksp.setInitialGuessNonzero(x0 is not None)
        self.ksp.solve(bv, xv)
        reason = int(self.ksp.getConvergedReason())
        its = int(self.ksp.getIterationNumber())
        r = bv.duplicate()
        A.mult(xv, r)
        r.aypx(-1.0, bv)  # r = b - A x
        bnorm = bv.norm()
        res = float(r.norm() / bnorm) if bnorm > 0 else float(r.norm())
        x = np.array(xv.getArray(readonly=True)).reshape(lay.shape)
        for v in (bv, xv, r):
            v.destroy()
        ok = reason > 0 and res <= 10.0 * rtol  # the true residual (rounding slack)
        method = f"petsc:{self.ksp.getType()}+{self.ksp.getPC().getType()}"
        return x, _SolveInfo(ok, its, res, reason, method)

    def destroy(self) -> None:
        self.ksp.destroy()


# ----------------------------------------------------------------- policy iteration
class _Improver:
    """One improvement strategy on a rank's ghosted box, chosen once per solve:
    ``improve(V_ghost, current_ghost) -> u_ghost``, as the serial ones of
    :func:`densafe.solve_hjb`."""

    name: str = ""
    detail: str = ""
    resolution: float = 0.0

    def improve(self, V: Array, current: Array | None) -> Array:
        raise NotImplementedError


class _Exact(_Improver):
    """The exact affine-quadratic step fused with the differences of V (compact model)."""

    def __init__(self, lay: GridLayout, model: AffineQuadraticModel, lo: Array, hi: Array,
                 name: str, detail: str) -> None:
        self.walk = lay.ghost_walk
        if model.shape == lay.ghost_shape:
            self.model = CompactModel.of(model)
        else:  # a model of the owned nodes (probed): its edge values at the ghosts
            n, m, N = model.G.shape
            gs = lay.ghost_shape
            Gn = int(np.prod(gs, dtype=np.int64))

            def ext(f: Array, c: int) -> Array:
                return lay.to_ghost_box(f.reshape((c,) + lay.shape), 1).reshape(c, Gn)

            self.model = CompactModel.of_fields(model.origin, ext(model.a, n),
                                                ext(model.G.reshape(n * m, N), n * m),
                                                ext(model.g, m),
                                                ext(model.R.reshape(m * m, N), m * m), gs)
        self.lo, self.hi, self.name, self.detail = lo, hi, name, detail

    def improve(self, V: Array, current: Array | None) -> Array:
        return improve_compact(self.model, V, self.walk, self.lo, self.hi, current)


class _Search(_Improver):
    """Lattice search, then golden-section refinement, on ``H`` from V (compiled loop)."""

    def __init__(self, lay: GridLayout, dynamics: Any, cost: Any, lo: Array, hi: Array,
                 n_candidates: int, refine_tol: float | None, detail: str) -> None:
        self.x = lay.ghost_points()
        self.walk = lay.ghost_walk
        self.dynamics, self.cost, self.lo, self.hi = dynamics, cost, lo, hi
        self.candidates = input_lattice(lo, hi, n_candidates)
        span = hi - lo
        self.step = span / (n_candidates - 1)
        self.tol = None if refine_tol is None else refine_tol * span
        self.name = "lattice" if refine_tol is None else "search"
        self.resolution = 0.0 if refine_tol is None else 2.0 * refine_tol
        lat = f"lattice of {n_candidates} inputs per axis"
        self.detail = detail + (
            f"; {lat}" if refine_tol is None
            else f"; {lat}, golden-section refinement to {refine_tol:.2g} of the input range"
        )

    def improve(self, V: Array, current: Array | None) -> Array:
        H = hamiltonian_from_value(self.x, self.dynamics, self.cost, V, self.walk)
        u = search_inputs(H, self.x.shape[1:], self.candidates, current)
        if self.tol is None:
            return u
        return refine_inputs(H, u, self.lo, self.hi, self.step, self.tol,
                       1 if self.lo.size == 1 else 2)


def _choose_improver(lay: GridLayout, x: Array, dynamics: Any, cost: Any, lo: Array,
                     hi: Array, st: HJBSettings) -> _Improver:
    """The serial choice (:func:`densafe.solve_hjb`), made on the local nodes and agreed
    by all ranks: a probe must pass on every rank for the exact path."""
    grid = lay.grid
    typed = isinstance(dynamics, ControlAffine) and isinstance(cost, QuadraticCost)
    why = "improvement='search' requested"
    if st.improvement != "search":
        if typed:
            model = AffineQuadraticModel.from_typed(lay.ghost_points(), dynamics, cost, lo, hi)
            return _Exact(lay, model, lo, hi, "typed-exact", "ControlAffine dynamics and a "
                          "QuadraticCost")
        probe = probe_affine_quadratic(x, dynamics, cost, lo, hi, rtol=st.probe_rtol,
                                       samples=st.probe_samples)
        if lay.all(probe.model is not None):
            assert probe.model is not None
            return _Exact(lay, probe.model, lo, hi, "probed-exact", "probed: " + probe.message)
        msg = probe.message if probe.model is None else "failed on another rank"
        if st.improvement == "exact":
            raise InvalidInput(
                f"`settings.improvement='exact'` needs dynamics affine and a cost quadratic "
                f"(and convex) in u, but probing found: {msg}"
            )
        why = "probe failed: " + msg
    tol = st.refine_tol
    if tol is None:
        tol = 0.01 * float(np.min(grid.spacing / (grid.hi - grid.lo)))
    return _Search(lay, dynamics, cost, lo, hi, st.n_candidates, tol if st.refine else None,
                   why)


def _fields(x: Array, dynamics: Any, cost: Any, u: Array) -> tuple[Array, Array]:
    f = np.asarray(dynamics(x, u), dtype=float)
    if f.shape != x.shape:
        raise InvalidInput(f"`dynamics(x, u)` must return an array shaped like x {x.shape}, "
                         f"got {f.shape}")
    c = np.asarray(cost(x, u), dtype=float)
    if c.shape != x.shape[1:]:
        raise InvalidInput(f"`cost(x, u)` must return an array of shape {x.shape[1:]}, "
                         f"got {c.shape}")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(c))):
        raise InvalidInput("`dynamics` or `cost` returned a non-finite value at a grid node")
    return f, c


@dataclass
class LocalSolution:
    """What :meth:`PolicyIteration.solve` returns: :class:`~densafe.hjb.HJBSolution`'s
    fields with ``value`` ``(*layout.shape)`` and ``policy`` ``(m, *layout.shape)`` the
    rank's own blocks; the counts and histories are global."""

    value: Array
    policy: Array
    converged: bool
    message: str
    iterations: int
    residual_history: list[float]
    value_change: list[float]
    policy_change: list[float]
    linear_iterations: list[int]
    timings: dict[str, float]
    linear_converged: bool
    linear_residual: float
    improvement: str
    improvement_detail: str

    def gathered(self, layout: GridLayout, root: int | None = None) -> HJBSolution | None:
        """The :class:`~densafe.hjb.HJBSolution` with full arrays (on ``root``, or every
        rank when None)."""
        V = layout.gather(self.value, root)
        u = layout.gather(self.policy, root)
        if V is None or u is None:
            return None
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(value=V, policy=u)
        return HJBSolution(grid=layout.grid, **fields)


class PolicyIteration:
    """Policy iteration on a :class:`GridLayout`, the loop of :func:`densafe.solve_hjb`.

    Parameters
    ----------
    layout : GridLayout
    dynamics, cost, kappa, u_lo, u_hi :
        As :func:`densafe.solve_hjb`.
    settings : HJBSettings, optional
        ``linear.rtol``, ``linear.maxiter`` and ``linear.divtol`` set the KSP's test.
    ksp : KSPSettings, optional
    """

    def __init__(self, layout: GridLayout, *, dynamics: Any, cost: Any, kappa: float,
                 u_lo: ArrayLike, u_hi: ArrayLike, settings: HJBSettings | None = None,
                 ksp: KSPSettings | None = None) -> None:
        st = settings or HJBSettings()
        if not isinstance(st, HJBSettings):
            raise InvalidArgumentType(f"`settings` must be an HJBSettings, got {type(st).__name__}")
        kp = ksp or KSPSettings()
        if not isinstance(kp, KSPSettings):
            raise InvalidArgumentType(f"`ksp` must be a KSPSettings, got {type(kp).__name__}")
        k = float(kappa)
        if not (math.isfinite(k) and k > 0):
            raise InvalidInput(f"`kappa` must be positive and finite, got {kappa!r}")
        if not callable(dynamics):
            raise InvalidInput("`dynamics` must be callable as F(x, u)")
        if not callable(cost):
            raise InvalidInput("`cost` must be callable as C(x, u)")
        self.layout, self.dynamics, self.cost, self.kappa = layout, dynamics, cost, k
        self.lo, self.hi = as_input_box(u_lo, u_hi)
        self.settings, self.ksp_settings = st, kp
        self.x = layout.points()
        m = self.lo.size
        probe = np.broadcast_to(np.clip(0.0, self.lo, self.hi).reshape(
            (m,) + (1,) * layout.grid.ndim), (m,) + layout.shape)
        _fields(self.x, dynamics, cost, np.ascontiguousarray(probe))
        t0 = time.perf_counter()
        self.improver = _choose_improver(layout, self.x, dynamics, cost, self.lo, self.hi, st)
        self.t_choose = time.perf_counter() - t0
        self._ksp: _KSP | None = None
        self.last_matrix: Any = None

    @property
    def solver(self) -> _KSP:
        if self._ksp is None:
            self._ksp = _KSP(self.layout, self.ksp_settings)
        return self._ksp

    def improve(self, V: Array, current: Array | None) -> Array:
        """The improved policy on the owned nodes: the serial step on the ghosted box."""
        lay = self.layout
        cur = None if current is None else lay.to_ghost_box(current, 1)
        return lay.owned_of_ghost(self.improver.improve(lay.ghosted(V), cur), 1)

    def evaluate(self, drift: Array, rhs: Array, V0: Array | None,
                 rtol: float) -> tuple[Array, _SolveInfo, float, float]:
        t0 = time.perf_counter()
        if self.last_matrix is not None:
            self.last_matrix.destroy()
        A = self.layout.matrix(drift, self.kappa)
        self.last_matrix = A
        t1 = time.perf_counter()
        lin = self.settings.linear
        V, info = self.solver.solve(A, rhs, V0, rtol, lin.maxiter, lin.divtol)
        return V, info, t1 - t0, time.perf_counter() - t1

    def solve(self, penalty: Array, *, initial_value: Array | None = None,
              initial_policy: Array | None = None,
              callback: Callable[[int, Array, Array], None] | None = None) -> LocalSolution:
        """Policy iteration with the penalty ``sigma 1_Xd`` on the owned nodes
        (``(*layout.shape)``); warm starts are owned blocks too."""
        t_start = time.perf_counter()
        lay, st = self.layout, self.settings
        m = self.lo.size
        bshape = (m,) + (1,) * lay.grid.ndim
        V = None if initial_value is None else np.asarray(initial_value, dtype=float)
        t_imp = self.t_choose
        if initial_policy is not None:
            u = np.clip(np.asarray(initial_policy, dtype=float).reshape((m,) + lay.shape),
                        self.lo.reshape(bshape), self.hi.reshape(bshape))
        else:
            t0 = time.perf_counter()
            u = self.improve(np.zeros(lay.shape) if V is None else V, None)
            t_imp += time.perf_counter() - t0
        f, c = _fields(self.x, self.dynamics, self.cost, u)
        span = np.maximum(self.hi - self.lo, 1e-300).reshape(bshape)
        pol_tol = max(st.policy_tol, self.improver.resolution)
        res_hist: list[float] = []
        lin_its: list[int] = []
        dV_hist: list[float] = []
        du_hist: list[float] = []
        t_asm = t_lin = 0.0
        converged = lin_ok = False
        info: _SolveInfo | None = None
        rel_change = 1.0
        it = 0
        message = f"policy iteration stopped at max_iter={st.max_iter} before converging"
        while it < st.max_iter:
            it += 1
            rtol = st.linear.rtol
            if st.inexact:
                rtol = max(rtol, min(1e-3, 0.1 * rel_change))
            V_new, info, ta, tl = self.evaluate(f, c + penalty, V, rtol)
            if not lay.all(bool(np.all(np.isfinite(V_new)))):
                raise SolverFailure(
                    f"solve_hjb_petsc: policy evaluation {it}: the KSP ({info.method}) "
                    f"returned non-finite values (relative residual {info.residual:.3e})")
            t_asm += ta
            t_lin += tl
            res_hist.append(info.residual)
            lin_its.append(info.iterations)
            lin_ok = bool(info.converged and rtol <= st.linear.rtol)
            scale = max(1.0, lay.max(float(np.max(np.abs(V_new), initial=0.0))))
            dV = (lay.max(float(np.max(np.abs(V_new - V), initial=0.0))) if V is not None
                  else float("inf"))
            dV_hist.append(dV)
            rel_change = dV / scale if np.isfinite(dV) else 1.0
            V = V_new
            if callback is not None:
                callback(it, V, u)
            t0 = time.perf_counter()
            u_new = self.improve(V, u)
            t_imp += time.perf_counter() - t0
            du = lay.max(float(np.max(np.abs(u_new - u) / span, initial=0.0)))
            du_hist.append(du)
            if du <= pol_tol and lin_ok:
                converged = True
                message = (
                    f"policy iteration converged in {it} evaluations "
                    f"(last value change {dV:.3g}, policy change {du:.3g} of the input range, "
                    f"linear residual {info.residual:.2g}; PETSc {info.method} on "
                    f"{lay.nranks} rank{'s' if lay.nranks > 1 else ''})"
                )
                break
            if du <= pol_tol:
                rel_change = 0.0
                if not lin_ok:
                    continue
            u = u_new
            f, c = _fields(self.x, self.dynamics, self.cost, u)
        assert V is not None and info is not None
        if not converged and not lin_ok:
            message += (f"; the last linear solve is above the linear tolerance: relative "
                        f"residual {info.residual:.3e} > {st.linear.rtol:.1e} "
                        f"(KSP reason {info.reason})")
        return LocalSolution(
            value=V, policy=u, converged=converged, message=message, iterations=it,
            residual_history=res_hist, value_change=dV_hist, policy_change=du_hist,
            linear_iterations=lin_its,
            timings={"assembly": t_asm, "linear": t_lin, "improvement": t_imp,
                     "total": time.perf_counter() - t_start},
            linear_converged=lin_ok, linear_residual=float(info.residual),
            improvement=self.improver.name, improvement_detail=self.improver.detail,
        )

    def destroy(self) -> None:
        if self.last_matrix is not None:
            self.last_matrix.destroy()
            self.last_matrix = None
        if self._ksp is not None:
            self._ksp.destroy()
            self._ksp = None


def _penalty(grid: Grid, sigma: ArrayLike | None, danger: ArrayLike | None) -> Array:
    from densafe.hjb.solver import penalty_field

    return np.asarray(penalty_field(grid, sigma, danger), dtype=float)


def solve_hjb_petsc(
    grid: Grid,
    *,
    dynamics: Any,
    cost: Any,
    kappa: float,
    u_lo: ArrayLike,
    u_hi: ArrayLike,
    sigma: ArrayLike | None = None,
    danger: ArrayLike | None = None,
    initial_value: ArrayLike | None = None,
    initial_policy: ArrayLike | None = None,
    settings: HJBSettings | None = None,
    callback: Callable[[int, Array, Array], None] | None = None,
    ksp: KSPSettings | None = None,
    comm: Any = None,
    root: int | None = None,
) -> HJBSolution:
    """:func:`densafe.solve_hjb` on PETSc: same arguments and result, distributed.

    Every rank passes the same full-grid arguments; each keeps its own block. The
    ``callback`` gets the rank's blocks ``(iteration, V_local, u_local)``.

    Parameters
    ----------
    ksp : KSPSettings, optional
        The Krylov method and preconditioner (default BiCGSTAB + block-Jacobi/ILU(0)).
    comm : communicator, optional
        Default ``COMM_WORLD``.
    root : int or None
        Gather the arrays of the result to this rank only (the others get None);
        None (default): to every rank.

    Returns
    -------
    HJBSolution
        With ``value`` (grid.shape) and ``policy`` ((m, *grid.shape)); ``timings`` are the
        calling rank's.
    """
    if not isinstance(grid, Grid):
        raise InvalidInput(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
    lo, hi = as_input_box(u_lo, u_hi)
    m = lo.size
    pen = _penalty(grid, sigma, danger)
    V0 = None if initial_value is None else np.asarray(initial_value, dtype=float)
    if V0 is not None and (V0.shape != grid.shape or not np.all(np.isfinite(V0))):
        raise InvalidInput(f"`initial_value` must be finite with shape {grid.shape}")
    u0 = None
    if initial_policy is not None:
        u0 = policy_array("initial_policy", initial_policy, grid.shape, m)
    lay = GridLayout(grid, comm)
    pi = PolicyIteration(lay, dynamics=dynamics, cost=cost, kappa=kappa, u_lo=lo, u_hi=hi,
                         settings=settings, ksp=ksp)
    try:
        sol = pi.solve(lay.local(pen),
                       initial_value=None if V0 is None else lay.local(V0),
                       initial_policy=None if u0 is None else lay.local(u0, lead=1),
                       callback=callback)
    finally:
        pi.destroy()
    out = sol.gathered(lay, root)
    return out  # type: ignore[return-value]


# ----------------------------------------------------------------------------- dual
def density_adjoint_petsc(
    layout: GridLayout,
    drift: Array,
    kappa: float,
    phi: Array,
    *,
    rtol: float = 1e-11,
    maxiter: int = 5000,
    ksp: KSPSettings | None = None,
    supply_total: float | None = None,
    matrix: Any = None,
) -> tuple[Array, dict[str, Any]]:
    """``rho`` on the owned nodes from ``(kappa I - A_u)^T rho = phi_+`` (MATH.md).

    Parameters
    ----------
    layout : GridLayout
    drift : ndarray, shape (n, *layout.shape)
        The closed-loop drift at the owned nodes.
    kappa : float
    phi : ndarray, shape layout.shape
        ``phi_+`` at the owned nodes.
    rtol, maxiter :
        The KSP's tolerance on the true residual (as :func:`densafe.density.density_adjoint`).
    ksp : KSPSettings, optional
    supply_total : float, optional
        ``Phi_+`` for the mass check's detail line.
    matrix : PETSc Mat, optional
        ``kappa I - A_u`` if already assembled for this drift (its transpose is solved).

    Returns
    -------
    rho : ndarray, shape layout.shape
    info : dict
        ``residual``, ``iterations``, ``mass_residual``, ``phi_mass``, ``mass_check``
        (a :class:`~densafe.density.result.MassCheck` of ``kappa sum(rho) = sum(phi)``).
    """
    from densafe.density.result import MassCheck
    from densafe.density.stationary import ADJOINT_MASS_RTOL

    lay = layout
    t0 = time.perf_counter()
    A = lay.matrix(drift, kappa) if matrix is None else matrix
    At = A.transpose()  # an explicit transpose: every PC applies to it
    solver = _KSP(lay, ksp or KSPSettings(), prefix="densafe_adjoint_")
    t1 = time.perf_counter()
    try:
        rho, inf = solver.solve(At, np.asarray(phi, dtype=float), None, rtol, maxiter, 1e10)
    finally:
        solver.destroy()
        At.destroy()
        if matrix is None:
            A.destroy()
    t2 = time.perf_counter()
    if not inf.converged:
        raise SolverFailure(
            f"density_adjoint_petsc: the KSP ({inf.method}) stopped at residual "
            f"{inf.residual:.2e} > rtol = {rtol:g} after {inf.iterations} iterations "
            f"(reason {inf.reason})")
    dv = lay.grid.cell_volume
    sum_rho = lay.sum(float(rho.sum()))
    sum_phi = lay.sum(float(np.sum(phi)))
    norm_phi = math.sqrt(lay.sum(float(np.sum(np.square(phi)))))
    info: dict[str, Any] = {"solver": inf.method, "residual": inf.residual,
                            "iterations": inf.iterations}
    info["mass_residual"] = float(kappa * sum_rho / sum_phi - 1.0)
    info["phi_mass"] = float(sum_phi * dv)
    bound = math.sqrt(lay.grid.size) * inf.residual * norm_phi / sum_phi
    rtol_mass = max(ADJOINT_MASS_RTOL, 4.0 * bound)
    detail = "" if supply_total is None else \
        f"{100 * info['phi_mass'] / supply_total:.4g}% of Phi_+ lies on the grid"
    info["mass_check"] = MassCheck.compare("adjoint", info["phi_mass"] / kappa, sum_rho * dv,
                                           0.0, rtol_mass, detail=detail)
    info["total_mass"] = sum_rho * dv
    info["timings"] = {"setup": t1 - t0, "solve": t2 - t1, "total": t2 - t0}
    return rho, info


def density_kde_petsc(
    layout: GridLayout,
    grid: Grid,
    dynamics: Any,
    policy: Any,
    supply: Any,
    kappa: float,
    **options: Any,
) -> Any:
    """:func:`densafe.density.density_kde` with the trajectories split over the ranks.

    Every rank draws the same ``N`` initial states (same seed), simulates its contiguous
    share, scatters it onto the full grid with the global sample masses (eq. 21, ``1/N``),
    and the densities are summed by MPI. The bandwidth, when not given, is the serial
    one: every rank computes it from the serial pilot chunk. The result equals the serial
    one to rounding.

    Returns
    -------
    DensityResult
        ``density`` on the full grid (every rank).
    """
    from mpi4py import MPI

    from densafe.density.kde import check_bandwidth
    from densafe.density.result import DensityResult, MassCheck
    from densafe.density.stationary import KDE_MASS_RTOL

    lay = layout
    t0 = time.perf_counter()
    opts = dict(options)
    X0, M, t_s, masses = _kde_samples(grid, supply, kappa, opts)
    N = int(X0.shape[1])
    h = opts.pop("bandwidth", None)
    if h is None:
        h = _serial_bandwidth(grid, dynamics, policy, X0, M, t_s, masses, opts)
    h = check_bandwidth(h, grid.ndim, grid)
    share = _kde_share(lay, grid, dynamics, policy, supply, kappa, X0, M, h, opts)
    total = np.empty_like(share.rho)
    lay.comm.Allreduce(share.rho, total, op=MPI.SUM)
    outflow = lay.sum(share.outflow)
    cost = lay.sum(share.cost)
    n_danger = int(lay.comm.allreduce(share.n_danger, op=MPI.SUM))
    offenders = sorted(o for part in lay.comm.allgather(share.offenders) for o in part)[:10]
    deposited = float(masses.sum() * N)
    measured = float(total.sum() * grid.cell_volume)
    check = MassCheck.compare(
        "kde", deposited - outflow, measured, outflow, KDE_MASS_RTOL, scale=deposited,
        detail=f"{100 * outflow / deposited:.3g}% of the sampled mass left the grid",
    )
    danger = opts.get("danger")
    info: dict[str, Any] = {"bandwidth": h, "n_steps": M, "t_s": t_s, "n_trajectories": N,
                            "outflow": outflow, "outflow_fraction": outflow / deposited,
                            "ranks": lay.nranks, "outside": _merge_outside(lay, share.outside)}
    if opts.get("running_cost") is not None:
        info["cost"] = cost
    if danger is not None:
        info["danger_trajectories"] = offenders
        info["danger_starts"] = [X0[:, i].tolist() for i, _ in offenders]
    return DensityResult(
        density=total, method="kde", total_mass=measured, expected_mass=supply.total / kappa,
        captured_fraction=float(kappa * deposited / supply.total), n_samples=N * (M + 1),
        timings={"total": time.perf_counter() - t0}, info=info, mass_check=check,
        n_danger_trajectories=n_danger if danger is not None else None,
    )


def _kde_samples(grid: Grid, supply: Any, kappa: float,
                 opts: dict[str, Any]) -> tuple[Array, int, float, Array]:
    """The initial states (every rank the same), the horizon, ``t_s`` and the sample
    masses of :func:`density_kde_petsc`; pops its own keys from ``opts``."""
    from densafe.density.rollout import horizon_steps
    from densafe.density.stationary import kde_sample_weights
    from densafe.supply import as_generator

    rng = opts.pop("rng", None)
    x0 = opts.pop("x0", None)
    n_traj = opts.pop("n_trajectories", 10_000)
    t_s = float(opts.get("t_s", 0.01))
    if not (math.isfinite(t_s) and t_s > 0):
        raise InvalidInput(f"`t_s` must be positive and finite, got {t_s}")
    horizon_tol = opts.get("horizon_tol", 1e-3)
    n_steps = opts.pop("n_steps", None)
    opts.pop("progress", None)
    if x0 is None:
        if int(n_traj) != n_traj or n_traj < 1:
            raise InvalidInput(f"`n_trajectories` must be a positive integer, got {n_traj}")
        X0 = supply.sample(int(n_traj), as_generator(rng))
    else:
        X0 = np.asarray(x0, dtype=float)
        if X0.ndim != 2 or X0.shape[0] != grid.ndim:
            raise InvalidInput(f"`x0` must have shape ({grid.ndim}, N), got {X0.shape}")
    N = int(X0.shape[1])
    M = horizon_steps(kappa, t_s, horizon_tol) if n_steps is None else int(n_steps)
    return X0, M, t_s, kde_sample_weights(kappa, t_s, M, supply.total, N)


def _serial_bandwidth(grid: Grid, dynamics: Any, policy: Any, X0: Array, M: int, t_s: float,
                      masses: Array, opts: Mapping[str, Any]) -> Any:
    """The serial default bandwidth: from the samples of the serial first chunk."""
    from densafe.density.kde import default_bandwidth
    from densafe.density.rollout import closed_loop, rollout
    from densafe.density.stationary import PILOT_TRAJECTORIES

    N = int(X0.shape[1])
    chunk = max(1, min(N, int(opts.get("max_chunk_bytes", 2e8) // (8 * grid.ndim * (M + 1)))))
    first = min(chunk, PILOT_TRAJECTORIES)
    step = opts.get("step")
    f = None if step is not None else closed_loop(dynamics, policy)
    ro = rollout(f, X0[:, :first], t_s=t_s, n_steps=M, substeps=opts.get("substeps", 1),
                 method=opts.get("method", "rk4"), step=step,
                 wrap=grid.wrap if grid.any_periodic else None)
    samples = np.ascontiguousarray(ro.states.transpose(1, 2, 0).reshape(grid.ndim, -1))
    return default_bandwidth(grid, samples, np.tile(masses, first))


@dataclass
class _KDEShare:
    """One rank's part of the KDE, its masses scaled to the global ``1 / N``."""

    rho: Array
    outflow: float = 0.0
    cost: float = 0.0
    n_danger: int = 0
    offenders: list[tuple[int, float]] = dataclasses.field(default_factory=list)
    outside: list[dict[str, Any]] = dataclasses.field(default_factory=list)


def _kde_share(lay: GridLayout, grid: Grid, dynamics: Any, policy: Any, supply: Any,
               kappa: float, X0: Array, M: int, h: Any, opts: dict[str, Any]) -> _KDEShare:
    """The serial KDE of this rank's contiguous share of the trajectories."""
    from densafe.density.stationary import density_kde

    N = int(X0.shape[1])
    bounds = np.linspace(0, N, lay.nranks + 1).round().astype(int)
    a, b = int(bounds[lay.rank]), int(bounds[lay.rank + 1])
    out = _KDEShare(np.zeros(grid.shape))
    if b <= a:
        return out
    res = density_kde(grid, dynamics, policy, supply, kappa, x0=X0[:, a:b], bandwidth=h,
                      n_steps=M, **opts)
    share = (b - a) / N  # local masses are t_s Phi_+ / (b - a): rescale to 1 / N
    out.rho = res.density * share
    out.outflow = float(res.info["outflow"]) * share
    out.cost = float(res.info.get("cost", 0.0)) * share
    out.outside = [o | {"mass": o["mass"] * share} for o in res.info.get("outside", [])]
    if res.n_danger_trajectories is not None:
        out.n_danger = int(res.n_danger_trajectories)
        out.offenders = [(int(i) + a, float(t)) for i, t in
                         res.info.get("danger_trajectories", [])]
    return out


def _merge_outside(lay: GridLayout, outside: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ranks' records of mass that left the grid, merged per (axis, side)."""
    merged: dict[tuple[int, str], dict[str, Any]] = {}
    for part in lay.comm.allgather(outside):
        for o in part:
            key = (o["axis"], o["side"])
            if key not in merged:
                merged[key] = dict(o)
            else:
                far = min if o["side"] == "lo" else max
                merged[key]["mass"] += o["mass"]
                merged[key]["farthest"] = far(merged[key]["farthest"], o["farthest"])
    return sorted(merged.values(), key=lambda o: (o["axis"], o["side"]))


# ---------------------------------------------------------------------- Algorithm 1
class PetscEngine(Engine):
    """:class:`densafe.engine.Engine` on a :class:`GridLayout`: Algorithm 1's loop
    (:func:`densafe.synthesize`) runs unchanged on every rank, with the owned blocks of
    every field and MPI reductions for every maximum and sum.

    The primal is :class:`PolicyIteration`; the adjoint density is
    :func:`density_adjoint_petsc` and the KDE :func:`density_kde_petsc`.
    ``"characteristics"`` is not distributed. Checkpoints are not written.
    """

    name = "petsc"
    checkpoints = False

    def __init__(self, problem: SafeControlProblem, grid: Grid, *,
                 hjb_settings: HJBSettings | None = None, ksp: KSPSettings | None = None,
                 comm: Any = None, root: int | None = 0) -> None:
        self.problem, self.grid = problem, grid
        self.ksp = ksp
        self.lay = lay = GridLayout(grid, comm)
        self.root = root
        self.is_root = root is None or lay.rank == root
        self.danger = lay.local(problem.danger_mask(grid)).astype(bool)
        self.phi = lay.local(problem.supply.on_grid(grid))
        self.x = lay.points()
        self.pi = PolicyIteration(lay, dynamics=problem.dynamics, cost=problem.cost,
                                  kappa=problem.kappa, u_lo=problem.u_lo, u_hi=problem.u_hi,
                                  settings=hjb_settings, ksp=ksp)

    # reductions and fields
    def max(self, v: float) -> float:
        return self.lay.max(v)

    def sum(self, v: float) -> float:
        return self.lay.sum(v)

    def local(self, full: Array) -> Array:
        return self.lay.local(full)

    def full(self, block: Array) -> Array:
        out = self.lay.gather(block)
        assert out is not None
        return out

    def result_array(self, block: NDArray[Any]) -> NDArray[Any]:
        g = self.lay.gather(block, self.root)
        lead = block.ndim - self.grid.ndim
        return np.empty((0,) * (lead + self.grid.ndim)) if g is None else g

    def policy_table(self, policy: Array) -> Array | None:
        return self.lay.gather(policy, root=0)

    def broadcast(self, obj: Any) -> Any:
        return self.lay.comm.bcast(obj, root=0)

    def describe(self) -> dict[str, Any]:
        return {"backend": "petsc", "ranks": self.lay.nranks,
                "ksp": (self.ksp or KSPSettings()).label}

    # the primal and the dual
    def solve(self, penalty: Array | float, penalty_set: NDArray[np.bool_] | None,
              value: Array | None, policy: Array | None) -> Any:
        from densafe.engine import Primal

        field = penalty if penalty_set is None else penalty * penalty_set
        field = np.broadcast_to(np.asarray(field, dtype=float), self.danger.shape)
        sol = self.pi.solve(np.ascontiguousarray(field), initial_value=value,
                            initial_policy=policy)
        res = float(sol.residual_history[-1]) if sol.residual_history else None
        return Primal(sol.value, sol.policy, sol.iterations, bool(sol.converged),
                      bool(sol.linear_converged), res, sol.message)

    def kde(self, policy: Array, options: dict[str, Any]) -> Any:
        from densafe.policy import GridPolicy

        u_full = self.lay.gather(policy)
        assert u_full is not None
        p = self.problem
        dens = density_kde_petsc(self.lay, self.grid, p.dynamics, GridPolicy(self.grid, u_full),
                                 p.supply, p.kappa, **options)
        return dataclasses.replace(dens, density=self.lay.local(dens.density))

    def adjoint(self, policy: Array, options: dict[str, Any]) -> Any:
        from densafe.density.result import DensityResult

        if options.get("scheme", "upwind") != "upwind":
            raise InvalidInput("`density.scheme` = 'semi-lagrangian' is not distributed by the "
                             "PETSc backend: use the serial backend or scheme 'upwind'")
        p = self.problem
        drift = np.asarray(p.dynamics(self.x, policy), dtype=float)
        rtol = float(options.get("rtol", 1e-11))
        rho, info = density_adjoint_petsc(self.lay, drift, p.kappa, self.phi, rtol=rtol,
                                          ksp=self.ksp, supply_total=p.supply.total)
        return DensityResult(density=rho, method="adjoint", total_mass=info["total_mass"],
                             expected_mass=p.supply.total / p.kappa, captured_fraction=1.0,
                             timings=info["timings"], info=info, mass_check=info["mass_check"])

    def characteristics(self, policy: Array, options: dict[str, Any]) -> Any:
        raise InvalidInput("`density='characteristics'` is not distributed by the PETSc "
                         "backend: use 'adjoint' or 'kde'")

    def close(self) -> None:
        self.pi.destroy()


def synthesize_petsc(
    problem: SafeControlProblem,
    grid: Grid,
    settings: Any = None,
    *,
    density_options: Mapping[str, Any] | None = None,
    hjb_settings: HJBSettings | None = None,
    ksp: KSPSettings | None = None,
    comm: Any = None,
    root: int | None = 0,
    progress: bool = False,
    callback: Callable[[int, dict[str, Any]], None] | None = None,
    **overrides: Any,
) -> Any:
    """Algorithm 1 (:func:`densafe.synthesize`) on PETSc and MPI: the same loop on a
    :class:`PetscEngine`.

    Call it on every rank with the same arguments (``mpiexec -n K``). Every maximum and
    sum of the loop is an MPI reduction, so the history records equal those of
    :func:`densafe.synthesize` to solver tolerance. ``"characteristics"`` is not
    distributed (ValueError). Checkpoints are not written (use the serial loop).

    Parameters
    ----------
    problem, grid, settings, density_options, hjb_settings, callback, **overrides :
        As :func:`densafe.synthesize`.
    ksp : KSPSettings, optional
    comm : communicator, optional
    root : int or None
        The rank that gets the full arrays (the others get the same result with
        zero-size ``value``, ``policy``, ``density``, ``sigma`` and ``danger``); None: all.
    progress : bool
        A tqdm bar on the root rank.

    Returns
    -------
    SynthesisResult
    """
    from densafe.synthesis import SynthesisSettings, synthesize

    st = SynthesisSettings.of(settings, **overrides)
    if not isinstance(problem, SafeControlProblem):
        raise InvalidArgumentType(
            f"`problem` must be a SafeControlProblem, got {type(problem).__name__}")
    if not isinstance(grid, Grid):
        raise InvalidArgumentType(f"`grid` must be a densafe.Grid, got {type(grid).__name__}")
    if st.primal != "upwind":
        raise InvalidInput(f"`primal` = {st.primal!r} is not distributed by the PETSc backend: "
                           "it runs the upwind primal only (use the serial backend)")
    if st.density == "characteristics":
        raise InvalidInput("`density='characteristics'` is not distributed by the PETSc "
                         "backend: use 'adjoint' or 'kde'")
    engine = PetscEngine(problem, grid, hjb_settings=hjb_settings, ksp=ksp, comm=comm,
                         root=root)
    try:
        return synthesize(problem, grid, st, density_options=density_options,
                          progress=progress, callback=callback, engine=engine)
    finally:
        engine.close()
