"""One iteration's primal and dual on a layout: the seam between Algorithm 1 and a backend.

:func:`densafe.synthesize` is written once, against :class:`Engine`: every array it holds
is the engine's *local* block of a grid field (the whole grid for :class:`SerialEngine`,
a rank's box for the PETSc backend's ``PetscEngine``), and every maximum or sum over the
grid goes through :meth:`Engine.max` / :meth:`Engine.sum`. The density method is a small
strategy object (:class:`DensityMethod`): it owns its penalty adjoint, its trajectory check
and its cost estimate, so the loop never tests a method's name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numba
import numpy as np
from numpy.typing import NDArray

from densafe._jitcache import cached
from densafe.density import stationary_density
from densafe.density.kde import kde_on_grid
from densafe.density.result import DensityResult
from densafe.density.rollout import closed_loop, horizon_steps, rollout
from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.hjb import HJBSettings, solve_hjb
from densafe.integrators import quad_diff, rk4_stage, rk4_update
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine, SafeControlProblem
from densafe.supply import as_generator

__all__ = ["Engine", "SerialEngine", "nominal_region", "nominal_loops", "Primal", "Dual",
           "DensityMethod", "DENSITY_METHODS",
           "density_method", "trajectory_check", "check_sampling_before_start",
           "auto_sampling_interval", "max_node_speed", "input_candidates"]

Array = NDArray[np.float64]


@dataclass
class Primal:
    """What the loop reads of one penalized HJB solve (local blocks)."""

    value: Array
    policy: Array
    iterations: int
    converged: bool
    linear_converged: bool
    residual: float | None
    message: str


@dataclass
class Dual:
    """What the loop reads of one density estimate (local blocks, global numbers)."""

    density: Array
    mass: dict[str, Any]
    n_danger: int | None = None
    n_trajectories: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    simulated_cost: float | None = None


def mass_summary(mc: Any) -> dict[str, Any]:
    """A :class:`~densafe.density.result.MassCheck` as the JSON record of ``checks``."""
    if mc is None:
        return {"passed": False, "message": "the density method reported no mass check"}
    return {"passed": bool(mc.passed), "message": str(getattr(mc, "message", "")),
            "expected": float(mc.expected), "measured": float(mc.measured)}


class Engine:
    """The operations of Algorithm 1 on one layout of the grid (the implementer's contract).

    Attributes
    ----------
    grid : Grid
    problem : SafeControlProblem
    danger, phi, x : local blocks of the danger mask, ``phi_+`` and the node coordinates
    is_root : bool
        This process prints, checkpoints and returns the full arrays.
    checkpoints : bool
        Whether the loop may write checkpoints from this engine.
    """

    grid: Grid
    problem: SafeControlProblem
    danger: NDArray[np.bool_]
    phi: Array
    x: Array
    is_root: bool = True
    checkpoints: bool = True
    name: str = "serial"

    def max(self, v: float) -> float:
        return float(v)

    def sum(self, v: float) -> float:
        return float(v)

    def full(self, block: Array) -> Array:
        """The whole field from local blocks, on every process (small uses only)."""
        return block

    def result_array(self, block: NDArray[Any]) -> NDArray[Any]:
        """The whole field for the returned result (on the root; may be empty elsewhere)."""
        return block

    def solve(self, penalty: Array | float, penalty_set: NDArray[np.bool_] | None,
              value: Array | None, policy: Array | None) -> Primal:
        """Policy iteration with the penalty ``penalty 1_Xd`` (a field of local blocks or
        one number), warm-started from ``value`` / ``policy``."""
        raise NotImplementedError

    def kde(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        raise NotImplementedError

    def adjoint(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        raise NotImplementedError

    def characteristics(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        raise NotImplementedError

    def policy_table(self, policy: Array) -> Array | None:
        """The whole policy table on the root (None elsewhere), for simulations."""
        return policy

    def running_cost(self, policy: Array) -> Array:
        """The running cost ``C(x, u)`` of the primal's chain at the local nodes: the
        cost of ``policy``, and at a Dirichlet node ``kappa V_known`` (the rate that its
        row ``kappa V = kappa V_known`` charges), so that ``<phi_+, V> = <rho, C>`` holds
        with the adjoint density of the same chain."""
        return np.asarray(self.problem.cost(self.x, policy), dtype=float)

    def broadcast(self, obj: Any) -> Any:
        return obj

    def describe(self) -> dict[str, Any]:
        """Entries added to the result's ``settings`` (the backend, for a distributed one)."""
        return {}

    def close(self) -> None:
        pass


#: Nodes per batch of the adjoint's drift (typed dynamics): the dynamics' temporaries on
#: the whole grid were 96 B/node for the Segway, above the adjoint's solve.
_ADJOINT_SLAB = 1 << 14


class SerialEngine(Engine):
    """The whole grid in one process: :func:`densafe.solve_hjb` and the density functions."""

    def __init__(self, problem: SafeControlProblem, grid: Grid,
                 hjb_settings: HJBSettings | None = None) -> None:
        self.problem, self.grid, self.hjb_settings = problem, grid, hjb_settings
        self.danger = problem.danger_mask(grid)
        self.phi = problem.supply.on_grid(grid)
        self.known: NDArray[np.bool_] | None = None
        self.known_policy: Array | None = None
        self.known_value: Array | None = None

    @property
    def x(self) -> Array:  # type: ignore[override]
        """The node coordinates, made each time they are asked for: kept, they were
        ``8 n`` bytes per node held through every solve (32 for the Segway), for a few
        cost evaluations between the solves."""
        return self.grid.points()

    def set_known(self, region: NDArray[np.bool_], value: Array | None = None) -> None:
        """Solve with ``region`` as a Dirichlet region where ``V = value`` (0 when None)
        and ``u = clip(u0)`` (:func:`nominal_loops`)."""
        p = self.problem
        u0 = p.cost.reference  # type: ignore[attr-defined]
        m = p.u_lo.size
        u = np.asarray(u0(self.x), dtype=float).reshape((m,) + self.grid.shape)
        bshape = (m,) + (1,) * self.grid.ndim
        self.known = region
        self.known_policy = np.clip(u, p.u_lo.reshape(bshape), p.u_hi.reshape(bshape))
        self.known_value = None if value is None or not np.any(value[region]) \
            else np.where(region, value, 0.0)

    def running_cost(self, policy: Array) -> Array:
        c = super().running_cost(policy)
        if self.known is not None and self.known_value is not None:
            c[self.known] = self.problem.kappa * self.known_value[self.known]
        return c

    def solve(self, penalty: Array | float, penalty_set: NDArray[np.bool_] | None,
              value: Array | None, policy: Array | None) -> Primal:
        p = self.problem
        sol = solve_hjb(self.grid, dynamics=p.dynamics, cost=p.cost, kappa=p.kappa,
                        u_lo=p.u_lo, u_hi=p.u_hi, sigma=penalty, danger=penalty_set,
                        initial_value=value, initial_policy=policy, settings=self.hjb_settings,
                        known=self.known, known_policy=self.known_policy,
                        known_value=self.known_value)
        res = float(sol.residual_history[-1]) if sol.residual_history else None
        return Primal(sol.value, sol.policy, sol.iterations, bool(sol.converged),
                      bool(sol.linear_converged), res, sol.message)

    def _density(self, policy: Array, method: str, options: dict[str, Any]) -> DensityResult:
        p = self.problem
        return stationary_density(self.grid, p.dynamics, GridPolicy(self.grid, policy),
                                  p.supply, p.kappa, method=method, **options)

    def kde(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        return self._density(policy, "kde", options)

    def adjoint(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        if self.known is None or options.get("scheme", "upwind") != "upwind":
            return self._density(policy, "adjoint", options)
        # the exact transpose of the primal's chain: no drift on the Dirichlet rows (the
        # mass that reaches the region stays there, decaying at kappa; u0 would keep it
        # away from X_d), so <phi_+, V> = <rho, C_u + penalty> holds to the solve
        p, known = self.problem, self.known.ravel()
        flat = policy.reshape(policy.shape[0], -1)

        def drift(x: Array) -> Array:  # x: all nodes, (n, N); made and dropped by the
            if not isinstance(p.dynamics, ControlAffine):  # adjoint before its solve
                f = np.asarray(p.dynamics(x, flat), dtype=float)
            else:  # typed dynamics are pointwise: their temporaries a slab at a time
                f = np.empty(x.shape)
                for a in range(0, x.shape[1], _ADJOINT_SLAB):
                    sl = slice(a, a + _ADJOINT_SLAB)
                    f[:, sl] = p.dynamics(x[:, sl], flat[:, sl])
            f[:, known] = 0.0
            return f

        return stationary_density(self.grid, drift, None, p.supply, p.kappa,
                                  method="adjoint", **options)

    def characteristics(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        return self._density(policy, "characteristics", options)


# ------------------------------------------------------------------ sampling
def input_candidates(lo: Array, hi: Array) -> list[Array]:
    """The input box's centre and its vertices (at most 16; else the two extreme ones)."""
    m = lo.size
    cands = [0.5 * (lo + hi)]
    if m <= 4:
        cands += list(np.array(np.meshgrid(*[(lo[j], hi[j]) for j in range(m)],
                                           indexing="ij")).reshape(m, -1).T)
    else:
        cands += [lo, hi]
    return cands


def max_node_speed(problem: SafeControlProblem, grid: Grid) -> Array:
    """``max_x |F_k(x, u)|`` per axis over the nodes and the input box's vertices."""
    x = grid.points()
    lo, hi = problem.u_lo, problem.u_hi
    m = lo.size
    fmax = np.zeros(grid.ndim)
    for c in input_candidates(lo, hi):
        u = np.broadcast_to(c.reshape((m,) + (1,) * grid.ndim), (m,) + grid.shape)
        f = np.abs(np.asarray(problem.dynamics(x, np.ascontiguousarray(u)), dtype=float))
        fmax = np.maximum(fmax, np.nan_to_num(f, nan=np.inf).reshape(grid.ndim, -1).max(1))
    return fmax


#: ``t_s = "auto"``: this fraction of the largest interval :func:`check_sampling_before_start`
#: allows.
AUTO_T_S_FRACTION = 0.9


def auto_sampling_interval(problem: SafeControlProblem, grid: Grid, bandwidth: Any) -> float:
    """The KDE's ``t_s = "auto"``: 0.9 of the largest ``t_s`` no policy can make too coarse."""
    h = np.broadcast_to(np.asarray(bandwidth, dtype=float), (grid.ndim,))
    fmax = max_node_speed(problem, grid)
    moving = fmax > 0
    if not moving.any():
        return 1.0
    return AUTO_T_S_FRACTION * float(np.min(h[moving] / fmax[moving]))


def check_sampling_before_start(problem: SafeControlProblem, grid: Grid, t_s: float,
                                bandwidth: Any) -> None:
    """Refuse a KDE ``t_s`` that some policy could make too coarse, before any work.

    The KDE refuses a recorded step longer than the kernel half-width ``h_k`` (its samples
    would skip nodes). Any policy of the input box moves at most ``max |F_k(x, u)|`` per
    unit time at a node ``x``, the maximum over the box's vertices (exact for
    control-affine dynamics): with ``t_s`` at most ``h_k / max_x |F_k|`` on every axis no
    iterate can fail the KDE's check later. Raises ValueError naming ``density.t_s`` and the
    largest ``t_s`` that works.
    """
    h = np.broadcast_to(np.asarray(bandwidth, dtype=float), (grid.ndim,))
    fmax = max_node_speed(problem, grid)
    need = fmax * float(t_s) / h
    if np.any(need > 1.0 + 1e-12):
        k = int(np.argmax(need))
        best = float(np.min(h[fmax > 0] / fmax[fmax > 0]))
        raise InvalidInput(
            f"`density.t_s` = {t_s:g} is too coarse for the KDE bandwidth: on axis {k} the "
            f"dynamics move up to {fmax[k]:.4g} per unit time at the grid nodes (some input "
            f"of the box), {fmax[k] * t_s:.4g} in one sample, more than the kernel "
            f"half-width h = {h[k]:.4g}; use `density.t_s` <= {0.999 * best:.3g} (or a "
            f"wider `density.bandwidth`, or `density.t_s = 'auto'`)")



# ------------------------------------------------------------------ where u0 is optimal
_REGION_CHUNK = 1 << 16  # nodes simulated at once by nominal_region
#: The shortest step (over the cap) the region's step halving goes down to: a state whose
#: RK4 step still jumps more than half a cell there is not in the region.
_REGION_MIN_STEP = 2.0 ** -30


@numba.njit(error_model="numpy", nogil=True)
def _region_kernel(rhs, nominal, distance, p, start, stop, lo, dx, shape, strides,  # type: ignore[no-untyped-def]
                   periodic, blo, bhi, near, u_lo, u_hi, R, cost_tol, cap, horizon,
                   min_step, with_cost, kappa, out, value):
    """:func:`nominal_region`'s test for the nodes ``start .. stop - 1``, one node at a
    time, with the system's compiled ``rhs``, ``nominal`` and ``distance``: RK4 of u0's
    clipped closed loop for ``horizon``, every state (the node's included) checked for a
    zero running cost ``(clip(u0) - u0)^T R (clip(u0) - u0) <= cost_tol``, finite, in the
    box on bounded axes (periodic ones wrap), nearest node not in ``near``, ``distance >=
    0``; each step the numpy path's: ``min(cap, time left)``, at most half a cell at the
    state's own speed, halved while the step moves the state more than half a cell on
    some axis (down to ``min_step``: then the node is out). ``value[node]`` gets the
    loop's discounted cost ``int_0^T exp(-kappa t) C dt`` (RK4's own quadrature of the
    stages' costs) when ``with_cost``, else 0."""
    n = lo.shape[0]
    m = u_lo.shape[0]
    uc = np.empty(m)  # u0 clipped to the box
    x = np.empty(n)
    xs = np.empty(n)
    xn = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    u = np.empty(m)
    for node in range(start, stop):
        rem = node
        for a in range(n - 1, -1, -1):  # C order: the last axis varies fastest
            x[a] = lo[a] + (rem % shape[a]) * dx[a]
            rem //= shape[a]
        ok = True
        left = horizon
        cost = 0.0
        q2 = q3 = q4 = 0.0
        while True:
            # the state's test (the numpy path's `clean`)
            near_at = 0
            for a in range(n):
                if not math.isfinite(x[a]):
                    ok = False
                    break
                if not periodic[a] and (x[a] < blo[a] or x[a] > bhi[a]):
                    ok = False
                    break
                i = int(np.rint((x[a] - lo[a]) / dx[a]))
                if periodic[a]:
                    i = i % shape[a]
                elif i < 0:
                    i = 0
                elif i > shape[a] - 1:
                    i = shape[a] - 1
                near_at += i * strides[a]
            if not ok or near[near_at] or distance(x, p) < 0.0:
                ok = False
                break
            nominal(x, p, u)
            for j in range(m):
                uc[j] = min(max(u[j], u_lo[j]), u_hi[j])
            q1 = quad_diff(uc, u, R)  # (clip(u0) - u0)^T R (clip(u0) - u0)
            if not q1 <= cost_tol:
                ok = False
                break
            if left <= 0.0:
                break
            rhs(x, uc, p, k1)
            speed = 0.0
            for a in range(n):
                speed = max(speed, abs(k1[a]) / dx[a])
            h = min(left, cap)
            if speed * h > 0.5:
                h = 0.5 / speed
            while True:
                hh = 0.5 * h
                for st in range(1, 4):  # RK4 of x' = F(x, clip(u0(x)))
                    for a in range(n):
                        xs[a] = rk4_stage(st, x[a], k1[a], k2[a], k3[a], hh, h)
                    nominal(xs, p, u)
                    for j in range(m):
                        uc[j] = min(max(u[j], u_lo[j]), u_hi[j])
                    if st == 1:
                        q2 = quad_diff(uc, u, R)
                        rhs(xs, uc, p, k2)
                    elif st == 2:
                        q3 = quad_diff(uc, u, R)
                        rhs(xs, uc, p, k3)
                    else:
                        q4 = quad_diff(uc, u, R)
                        rhs(xs, uc, p, k4)
                h6 = h / 6.0
                within = True
                for a in range(n):
                    xn[a] = rk4_update(x[a], k1[a], k2[a], k3[a], k4[a], h6)
                    if not abs(xn[a] - x[a]) <= 0.5 * dx[a]:
                        within = False
                if within or h < min_step:
                    break
                h *= 0.5
            if not within:
                ok = False
                break
            if with_cost:  # the loop's discounted cost over this step (RK4's weights)
                t = horizon - left
                e0 = math.exp(-kappa * t)
                eh = math.exp(-kappa * (t + 0.5 * h))
                e1 = math.exp(-kappa * (t + h))
                cost += h6 * (q1 * e0 + 2.0 * (q2 + q3) * eh + q4 * e1)
            left = 0.0 if h == left else left - h
            for a in range(n):
                v = xn[a]
                if periodic[a] and math.isfinite(v):
                    L = bhi[a] - blo[a]
                    y = (v - blo[a]) - L * math.floor((v - blo[a]) / L)
                    if y >= L:
                        y = 0.0
                    v = blo[a] + y
                x[a] = v
        out[node] = ok
        value[node] = cost if ok else 0.0


_REGION_KERNEL = cached(_region_kernel)  # on disk, keyed by what rhs, nominal, distance are


def _compiled_region_ok(problem: SafeControlProblem, compiled: Any, grid: Grid) -> bool:
    """Whether the compiled region test computes the numpy one: the system's compiled
    parts with a compiled distance, a cost ``|u - u0|^2_R`` (no state cost) whose ``u0`` is
    the compiled nominal and a compiled rhs equal to the dynamics (both compared on nodes of
    the grid, :func:`densafe.hjb.sl_kernel.why_not`), and a problem whose danger set is
    ``distance < 0`` (it has a distance; a robot with a grid margin has none)."""
    from densafe.hjb.sl_kernel import why_not

    if compiled is None or problem.distance is None:
        return False
    if not hasattr(getattr(compiled, "distance", None), "py_func"):
        return False
    if getattr(problem.cost, "reference", None) is None:
        return False
    try:
        reason = why_not(grid, problem.dynamics, problem.cost, problem.u_lo, problem.u_hi,
                         compiled)
    except (TypeError, ValueError):  # not compiled parts of the expected kind
        return False
    return reason == ""


def nominal_region(problem: SafeControlProblem, grid: Grid, danger: NDArray[np.bool_],
                   margin: Any, *, tail: float = 1e-3, cost_tol: float = 1e-12,
                   compiled: Any = None) -> NDArray[np.bool_] | None:
    """The nodes from which the nominal controller is exactly optimal, at zero cost:
    :func:`nominal_loops` without ``saturated`` (its mask only; see there)."""
    out = nominal_loops(problem, grid, danger, margin, tail=tail, cost_tol=cost_tol,
                        compiled=compiled)
    return None if out is None else out[0]


def nominal_loops(problem: SafeControlProblem, grid: Grid, danger: NDArray[np.bool_],
                  margin: Any, *, tail: float = 1e-3, cost_tol: float = 1e-12,
                  saturated: bool = False, compiled: Any = None,
                  ) -> tuple[NDArray[np.bool_], Array] | None:
    """The nodes from which the nominal controller's own loop stays far from the penalty,
    and the loop's discounted cost from each: ``(region, value)``, ``value`` 0 off the
    region (and everywhere without ``saturated``).

    The cost (26) is ``|u - u0|^2 >= 0`` and the penalty ``>= 0``, so wherever the closed
    loop of ``u0`` itself runs at zero running cost (``u0`` inside the input box, no state
    cost) and never comes within ``margin`` of the penalty, ``V = 0`` and ``u* = u0``
    solve the continuous problem. The upwind chain does not see this: its jumps carry the
    cost of the nodes where ``u0`` saturates to every node (the Segway's discrete ``V``
    is at least 2.08 everywhere with no penalty at all), and the gradient of that
    diffused cost bends ``u*`` away from ``u0`` far from ``X_d``. These nodes are given to
    :func:`densafe.solve_hjb` as a Dirichlet region (``known``).

    A node is in the region when RK4 of ``x' = F(x, u0(x))`` from it, for the horizon
    ``T`` with ``exp(-kappa T) = tail``, with steps that move no state more than half a
    cell on any axis:

    - keeps ``C(x, u0(x)) <= cost_tol`` (``u0`` unsaturated, no state cost);
    - stays in the grid's box (bounded axes);
    - keeps every state more than ``margin[k]`` (per axis, plus half a cell for the
      path between two tested states) from every ``danger`` node, and out of
      ``problem.danger``.

    Beyond ``T`` the value there is at most ``tail`` times the largest value, which is
    what the Dirichlet value 0 neglects.

    The step is chosen per state (:func:`_region_step`): ``min(cap, time left)``,
    shortened to half a cell at the state's own speed ``max_k |F_k(x)| / dx_k``, and halved
    while the RK4 step still moves the state more than half a cell on some axis (a later
    stage faster than the first). So consecutive states of a loop are at most half a cell
    apart per axis, measured on the step itself (the single global step it replaces, half
    a cell at the fastest speed at any node, bounded the jumps only through the nodes'
    speeds), and every state is tested: the half cell added to ``margin`` covers the path
    between them as before. The cap is ``min(1 / L, T / 50)``, ``L`` the closed loop's
    largest change over one cell at the nodes in cells per unit time (``max_k sum_j
    |F_k(x + dx_j e_j) - F_k(x)| / dx_k``): a Lipschitz bound in cell units, under which
    RK4 is stable and accurate (``h L <= 1``) where the loop is slow, e.g. near its
    equilibrium. On the Segway (three spacings of margin) this cuts the steps of a region
    node from 2337 to a few hundred and changes 0.3% of the region's nodes at 570k nodes
    (BENCHMARKS.md).

    With ``compiled`` (the system's :class:`~densafe.verify.CompiledSystem`), a cost
    without state cost whose reference is its compiled nominal, and a problem with a
    distance (so that ``danger`` is ``distance < 0``), the same test runs in one compiled
    kernel per node (the nodes shared out among threads); otherwise in numpy, in chunks of
    nodes. The two evaluate the system's model with different arithmetic, so a node whose
    loop grazes a limit of the test to rounding can fall either way.

    **With** ``saturated`` (and a cost without state cost), the test of the running cost
    is dropped: a loop of ``clip(u0)`` may saturate, and ``value`` is its discounted cost
    ``int_0^T exp(-kappa t) |clip(u0) - u0|^2_R dt`` (RK4's quadrature of the stages'
    costs, the tail beyond ``T`` neglected: at most ``tail`` times the largest cost rate
    over ``kappa``). That is the exact cost of the policy ``clip(u0)`` from the node, an
    upper bound on the optimal value there, and the optimum itself wherever no deviation
    from ``clip(u0)`` lowers the saturation still to come. It is what the issue's premise
    "far from X_d, u* = u0" takes as the answer; the upwind chain, left to itself, gets
    neither (its diffused ``V`` is above this value at the Segway's saturated far nodes,
    BENCHMARKS.md). Given as Dirichlet data ``V = value``, ``u* = clip(u0)``.

    Returns None when the problem has no nominal controller to follow (its cost is not a
    :class:`~densafe.problem.QuadraticCost` with a ``reference``) or its callables are
    not typed (batched evaluation is promised only by
    :class:`~densafe.problem.ControlAffine` / ``QuadraticCost``).
    """
    from scipy import ndimage

    from densafe.problem import ControlAffine, QuadraticCost

    cost, dyn = problem.cost, problem.dynamics
    if not (isinstance(cost, QuadraticCost) and cost.reference is not None
            and isinstance(dyn, ControlAffine)):
        return None
    u0 = cost.reference
    lo, hi = problem.u_lo[:, None], problem.u_hi[:, None]
    h = np.broadcast_to(np.asarray(margin, dtype=float), (grid.ndim,))
    reach = [int(math.ceil(h[k] / grid.spacing[k] + 0.5)) for k in range(grid.ndim)]
    near = ndimage.maximum_filter(
        danger.astype(np.uint8), size=[2 * r + 1 for r in reach],
        mode=["wrap" if p else "constant" for p in grid.periodic], cval=0).astype(bool)

    def nodes(start: int, stop: int) -> Array:
        idx = np.unravel_index(np.arange(start, stop), grid.shape)
        return np.stack([grid.lo[k] + idx[k] * grid.spacing[k] for k in range(grid.ndim)])

    def nominal(xs: Array) -> Array:
        u: Array = np.clip(np.asarray(u0(xs), dtype=float).reshape(lo.shape[0], -1), lo, hi)
        return u

    def closed(xs: Array) -> Array:
        return np.asarray(dyn(xs, nominal(xs)), dtype=float)

    chunks = [(i, min(i + _REGION_CHUNK, grid.size)) for i in range(0, grid.size,
                                                                      _REGION_CHUNK)]
    cells = grid.spacing[:, None]
    lip = 0.0  # the closed loop's change over one cell, in cells per unit time
    for c in chunks:
        x0 = nodes(*c)
        f0 = closed(x0)
        change = np.zeros(x0.shape[1])
        for j in range(grid.ndim):
            xj = x0.copy()
            xj[j] += grid.spacing[j]
            change += np.max(np.abs(closed(xj) - f0) / cells, axis=0)
        lip = max(lip, float(np.max(change)))
    if not np.isfinite(lip):
        return None
    T = math.log(1.0 / tail) / problem.kappa
    cap = min(1.0 / lip if lip > 0 else T, T / 50)
    with_cost = bool(saturated and cost.state_cost is None)
    tol = math.inf if with_cost else cost_tol
    kappa = float(problem.kappa)
    if compiled is not None and _compiled_region_ok(problem, compiled, grid):
        return _region_compiled(problem, grid, compiled, near, tol, cap, T, with_cost)
    glo, ghi = grid.lo[:, None], grid.hi[:, None]
    bounded = ~np.asarray(grid.periodic, bool)

    def clean(xs: Array, c: Array) -> NDArray[np.bool_]:  # c: the running cost at xs
        ok = c <= tol
        ok &= np.all(np.isfinite(xs), axis=0)
        if bounded.any():
            ok &= np.all((xs[bounded] >= glo[bounded]) & (xs[bounded] <= ghi[bounded]), axis=0)
        ok &= ~near[grid.nearest_index(xs)]
        ok &= ~np.asarray(problem.danger(xs), dtype=bool)
        return np.asarray(ok)

    def rate(xs: Array) -> Array:  # the running cost of clip(u0) at states xs
        return np.asarray(cost(xs, nominal(xs)), dtype=float)

    region = np.zeros(grid.size, bool)
    value = np.zeros(grid.size)
    for start, stop in chunks:  # the nodes in chunks: memory independent of the grid
        x = nodes(start, stop)
        alive = np.arange(start, stop)
        left = np.full(stop - start, T)  # the horizon still to run, per state
        acc = np.zeros(stop - start)  # the discounted cost so far, per state
        while True:
            uc = nominal(x)  # u0 at the states: the cost test, then RK4's first stage
            cx = np.asarray(cost(x, uc), dtype=float)
            keep = clean(x, cx)
            done = keep & (left <= 0.0)
            region[alive[done]] = True
            value[alive[done]] = acc[done]
            keep &= ~done
            alive, x, uc, cx, left, acc = (alive[keep], x[:, keep], uc[:, keep], cx[keep],
                                           left[keep], acc[keep])
            if alive.size == 0:
                break
            k1 = np.asarray(dyn(x, uc), dtype=float)
            xn, h, q = _region_step(closed, x, k1, left, cap, grid.spacing,
                                    rate if with_cost else None, kappa, cx)
            if with_cost:
                acc += np.exp(-kappa * (T - left)) * q
            left = np.where(h == left, 0.0, left - h)
            x = grid.wrap(xn) if grid.any_periodic else xn
    return region.reshape(grid.shape), value.reshape(grid.shape)


def _region_step(closed: Any, x: Array, k1: Array, left: Array, cap: float,
                 spacing: Array, rate: Any = None, kappa: float = 0.0,
                 c1: Array | None = None) -> tuple[Array, Array, Array | None]:
    """One step of :func:`nominal_loops`' loops (numpy; the kernel's own arithmetic).

    Each state ``x[:, i]`` (first stage ``k1[:, i]`` of ``closed``) steps by
    ``h = min(left, cap)``, shortened to half a cell at its own speed (``max_k |k1_k| /
    dx_k``), and halved while the RK4 step moves it more than half a cell on some axis;
    one that does so still at ``h < 2^-30 cap`` (or whose step is not finite) gets NaN,
    which the region's test rejects. Returns the new states (not wrapped), ``h``, and with
    ``rate`` (the running cost at states) and ``c1`` (its value at ``x``) the step's cost
    discounted to its start, RK4's weights on the four stages of the step taken (else
    None)."""
    cells = np.asarray(spacing, dtype=float)[:, None]
    half = 0.5 * cells

    def rk4(xs: Array, h: Array, f1: Array) -> tuple[Array, list[Array]]:  # a step per state
        hh = 0.5 * h
        s2 = xs + hh * f1
        k2 = closed(s2)
        s3 = xs + hh * k2
        k3 = closed(s3)
        s4 = xs + h * k3
        k4 = closed(s4)
        out: Array = xs + (h / 6.0) * (f1 + 2.0 * (k2 + k3) + k4)
        return out, [s2, s3, s4]

    speed = np.max(np.abs(k1) / cells, axis=0)  # cells per unit time
    h = np.minimum(left, cap)
    fast = speed * h > 0.5
    h[fast] = 0.5 / speed[fast]
    xn, stages = rk4(x, h[None, :], k1)
    idx = np.flatnonzero(~np.all(np.abs(xn - x) <= half, axis=0))  # NaN counts as a jump
    while idx.size:  # a later stage ran faster: halve the step there
        short = h[idx] < _REGION_MIN_STEP * cap
        xn[:, idx[short]] = np.nan  # no step keeps it within half a cell: out
        idx = idx[~short]
        h[idx] *= 0.5
        xn[:, idx], redo = rk4(x[:, idx], h[None, idx], k1[:, idx])
        for st, new in zip(stages, redo, strict=True):
            st[:, idx] = new
        idx = idx[~np.all(np.abs(xn[:, idx] - x[:, idx]) <= half, axis=0)]
    if rate is None or c1 is None:
        return xn, h, None
    q2, q3, q4 = (rate(st) for st in stages)
    q = (h / 6.0) * (c1 + 2.0 * (q2 + q3) * np.exp(-0.5 * kappa * h)
                     + q4 * np.exp(-kappa * h))
    return xn, h, q


#: Nodes per task of the compiled region test (the tasks are shared out among threads).
_REGION_TASK = 1 << 12


def _region_compiled(problem: SafeControlProblem, grid: Grid, compiled: Any,
                     near: NDArray[np.bool_], cost_tol: float, cap: float,
                     horizon: float, with_cost: bool,
                     ) -> tuple[NDArray[np.bool_], Array]:
    from densafe.problem import QuadraticCost
    from densafe.tasks import run_tasks, thread_count

    cost = problem.cost
    assert isinstance(cost, QuadraticCost)
    lo, dx, shape, strides, periodic = grid.kernel_constants()
    out = np.zeros(grid.size, dtype=np.bool_)
    value = np.zeros(grid.size)
    near_flat = np.ascontiguousarray(near.ravel())
    blo, bhi = np.asarray(grid.lo, dtype=float), np.asarray(grid.hi, dtype=float)
    p = np.ascontiguousarray(compiled.p, dtype=float)
    args = (np.ascontiguousarray(problem.u_lo, dtype=float),
            np.ascontiguousarray(problem.u_hi, dtype=float),
            np.ascontiguousarray(cost.R, dtype=float))
    ntask = -(-grid.size // _REGION_TASK)

    def task(t: int) -> None:
        _REGION_KERNEL(compiled.rhs, compiled.nominal, compiled.distance, p,
                       t * _REGION_TASK, min((t + 1) * _REGION_TASK, grid.size), lo, dx,
                       shape, strides, periodic, blo, bhi, near_flat, *args, float(cost_tol),
                       float(cap), float(horizon), _REGION_MIN_STEP * float(cap),
                       bool(with_cost), float(problem.kappa), out, value)

    run_tasks(task, ntask, thread_count(None))
    return out.reshape(grid.shape), value.reshape(grid.shape)


# ------------------------------------------------------------------ trajectory check
def trajectory_check(problem: SafeControlProblem, grid: Grid, policy: Array, n: int,
                     seed: int) -> dict[str, Any]:
    """Simulate ``n`` runs of the grid policy from the supply; count those entering X_d.

    The step keeps every run within half a cell per step (``max |f_k| dt <= dx_k / 2``
    over the grid nodes), the horizon is that of the KDE (``exp(-kappa T) < 1e-3``).
    ``starts`` lists the initial states of the first few runs that entered.
    """
    pol = GridPolicy(grid, policy)
    x = grid.points()
    f = np.asarray(problem.dynamics(x, pol.table), dtype=float)
    rate = float(np.max(np.abs(f).reshape(grid.ndim, -1) / grid.spacing[:, None]))
    dt = 0.5 / rate if rate > 0 else 1.0
    T = math.log(1e3) / problem.kappa
    dt = min(dt, T / 50)
    steps = horizon_steps(problem.kappa, dt, 1e-3)
    x0 = problem.supply.sample(n, as_generator(seed + 7919))
    ro = rollout(closed_loop(problem.dynamics, pol), x0, t_s=dt, n_steps=steps,
                 record_every=steps, danger=problem.danger,
                 wrap=grid.wrap if grid.any_periodic else None)
    entered = np.asarray(ro.entered_danger, dtype=bool)
    hit = np.flatnonzero(entered)[:10]
    return {"entered": int(entered.sum()), "of": int(n), "dt": dt, "horizon": steps * dt,
            "starts": [x0[:, i].tolist() for i in hit]}


# ------------------------------------------------------------------ density methods
class DensityMethod:
    """A density method as Algorithm 1 uses it (scipy's ``OdeSolver`` pattern).

    Subclasses give :meth:`estimate` and may override :meth:`penalty` (the adjoint of the
    estimator applied to ``sigma``), :meth:`after_first` and :meth:`checks_trajectories`.

    Parameters
    ----------
    options : dict
        The method's keyword options (the ``[density]`` table); the loop's own entries
        (``danger``, ``rng``, ``running_cost``) are added by :meth:`prepare`.
    """

    name: ClassVar[str] = ""
    #: True: the estimate comes with its own trajectories tested against X_d.
    own_trajectories: ClassVar[bool] = False

    def __init__(self, options: dict[str, Any]) -> None:
        self.options = dict(options)

    def prepare(self, problem: SafeControlProblem, grid: Grid, seed: int) -> None:
        """Add the entries the loop supplies (the problem's danger test, the seed) and
        resolve the options that depend on the grid; refuse bad ones before any work."""

    def penalty(self, engine: Engine, sigma: Array) -> tuple[Array, NDArray[np.bool_] | None]:
        """The primal penalty for ``sigma``: ``sigma 1_Xd`` on the nodes by default."""
        return sigma, engine.danger

    def estimate(self, engine: Engine, policy: Array) -> Dual:
        raise NotImplementedError

    def penalty_reach(self, grid: Grid) -> Array | None:
        """How far (per axis) the primal's penalty and the estimate's danger mass reach
        from the danger nodes: the margin of :func:`nominal_region` (None: not known
        yet)."""
        reach: Array = 3.0 * np.asarray(grid.spacing, dtype=float)
        return reach

    def after_first(self, dual: Dual) -> None:
        """Called after every estimate (KDE: fix the bandwidth chosen on the first)."""

    def fingerprint_options(self) -> dict[str, Any]:
        """The options that change the iterates, for the checkpoint's fingerprint."""
        return {k: v for k, v in self.options.items()
                if k not in ("danger", "compiled", "running_cost", "danger_distance")}

    #: options whose change on resume restarts the search from the checkpoint's sigma
    estimator_keys: ClassVar[tuple[str, ...]] = ()


def _dual(dens: DensityResult, engine: Engine, cost: float | None) -> Dual:
    return Dual(density=dens.density, mass=mass_summary(dens.mass_check),
                n_danger=dens.n_danger_trajectories,
                n_trajectories=int(dens.info.get("n_trajectories", 0)), info=dens.info,
                simulated_cost=cost)


class KdeMethod(DensityMethod):
    """The paper's KDE (eqs. 21-23); its own trajectories are the safety check.

    The Lagrangian term is ``<sigma, K_h * rho> = <K_h * sigma, rho>``: a sample at ``x``
    adds ``(K_h * sigma)(x)`` to the constraint, so the primal penalty is ``sigma``
    smoothed by the same kernel. With the unsmoothed ``sigma 1_Xd`` a trajectory grazing
    ``X_d`` within the bandwidth puts KDE mass on ``X_d`` while its discrete value never
    sees the penalty, and the ascent stalls.
    """

    name = "kde"
    own_trajectories = True
    estimator_keys = ("t_s", "n_trajectories")

    def prepare(self, problem: SafeControlProblem, grid: Grid, seed: int) -> None:
        from densafe.density.kde import check_bandwidth
        from densafe.density.stationary import cells_bandwidth

        o = self.options
        if o.get("bandwidth_cells") is not None:
            if o.get("bandwidth") is not None:
                raise InvalidInput("give `density.bandwidth` or `density.bandwidth_cells`, "
                                 "not both")
            o["bandwidth"] = cells_bandwidth(o.pop("bandwidth_cells"), grid)
        else:
            o.pop("bandwidth_cells", None)
        h = o.get("bandwidth")
        if h is not None:
            h = o["bandwidth"] = check_bandwidth(h, grid.ndim, grid)
        if isinstance(o.get("t_s"), str):
            if o["t_s"] != "auto":
                raise InvalidInput(f"`density.t_s` must be a positive number or \"auto\", "
                                 f"got {o['t_s']!r}")
            if h is None:
                raise InvalidInput("`density.t_s = \"auto\"` needs `density.bandwidth` or "
                                 "`density.bandwidth_cells`")
            o["t_s"] = auto_sampling_interval(problem, grid, h)
        if h is not None:
            check_sampling_before_start(problem, grid, float(o.get("t_s", 0.01)), h)
        o.setdefault("rng", seed)
        o.setdefault("danger", problem.danger)
        o.setdefault("running_cost", problem.cost)
        dist = getattr(o.get("compiled"), "distance", None)
        if (o["danger"] is problem.danger and problem.distance is not None
                and dist is not None and hasattr(dist, "py_func")):
            # the system's compiled distance: negative exactly where problem.danger is true
            # (the problem's contract when it has a distance; a robot with a grid margin
            # has none, since its danger set then reaches beyond distance < 0), so the
            # rollout kernel runs the danger test and the KDE's scatter itself
            # (density_kde's `danger_distance`)
            o.setdefault("danger_distance", dist)

    def penalty_reach(self, grid: Grid) -> Array | None:
        """The kernel's half-width ``h`` (the support of ``K_h * sigma`` around the danger
        nodes, and of the KDE's danger mass) plus one cell (the upwind stencil's reach):
        beyond it no row of the primal sees the penalty."""
        h = self.options.get("bandwidth")
        return None if h is None else np.asarray(h, dtype=float) + np.asarray(
            grid.spacing, dtype=float)

    def penalty(self, engine: Engine, sigma: Array) -> tuple[Array, NDArray[np.bool_] | None]:
        h = self.options.get("bandwidth")
        if h is None or not engine.max(float(np.max(sigma, initial=0.0))) > 0:
            return sigma, engine.danger
        grid = engine.grid
        full = engine.full(sigma)
        on = full.ravel() > 0
        pts = grid.points().reshape(grid.ndim, -1)[:, on]
        smooth = kde_on_grid(grid, pts, full.ravel()[on] * grid.cell_volume, h)
        return _local(engine, smooth), None

    def estimate(self, engine: Engine, policy: Array) -> Dual:
        dens = engine.kde(policy, self.options)
        cost = dens.info.get("cost")
        return _dual(dens, engine, None if cost is None else float(cost))

    def after_first(self, dual: Dual) -> None:
        if self.options.get("bandwidth") is None:
            self.options["bandwidth"] = np.asarray(dual.info["bandwidth"], dtype=float)

    def fingerprint_options(self) -> dict[str, Any]:
        return {k: v for k, v in super().fingerprint_options().items() if k != "rng"}


class AdjointMethod(DensityMethod):
    """The exact dual of the discretized HJB; a separate Monte Carlo run checks safety."""

    name = "adjoint"

    def estimate(self, engine: Engine, policy: Array) -> Dual:
        dens = engine.adjoint(policy, self.options)
        return _dual(dens, engine, None)


class CharacteristicsMethod(DensityMethod):
    """The ODE approach of Sec. II; a separate Monte Carlo run checks safety."""

    name = "characteristics"

    def prepare(self, problem: SafeControlProblem, grid: Grid, seed: int) -> None:
        self.options.setdefault("danger", problem.danger)

    def estimate(self, engine: Engine, policy: Array) -> Dual:
        dens = engine.characteristics(policy, self.options)
        return _dual(dens, engine, None)


def _local(engine: Engine, full: Array) -> Array:
    local = getattr(engine, "local", None)
    return full if local is None else np.asarray(local(full))


DENSITY_METHODS: dict[str, type[DensityMethod]] = {
    "kde": KdeMethod, "adjoint": AdjointMethod, "characteristics": CharacteristicsMethod,
}


def density_method(name: str, options: dict[str, Any]) -> DensityMethod:
    """The strategy object of the density method ``name``."""
    try:
        cls = DENSITY_METHODS[name]
    except KeyError:
        raise InvalidInput(f"`density` must be one of {tuple(DENSITY_METHODS)}, "
                         f"got {name!r}") from None
    return cls(options)
