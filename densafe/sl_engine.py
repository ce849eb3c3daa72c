"""Algorithm 1 with the semi-Lagrangian primal (opt-in; the upwind primal stays the default).

:class:`SemiLagrangianEngine` is a :class:`~densafe.engine.SerialEngine` whose penalized
HJB solve is :func:`~densafe.hjb.semilagrangian.solve_hjb_sl` (policy iteration on the
semi-Lagrangian Markov decision chain, whose value is exactly 0 where u0's own loop runs
clean) and whose ``adjoint`` density is that chain's exact dual for the policy it returned
(:meth:`~densafe.hjb.semilagrangian.SLSolution.density`)::

    from densafe.sl_engine import SemiLagrangianEngine
    res = synthesize(problem, grid, engine=SemiLagrangianEngine(problem, grid))

The nominal region (``synthesis.nominal_region``) is not needed by this chain and is
ignored (:meth:`SemiLagrangianEngine.set_known`): with the action 0 the chain follows u0's
own loop at zero cost already. With ``density = "adjoint"`` the record's ``dual_cost``
stays ``<rho, C_u>`` with ``C_u`` the running cost at the nodes, which this chain only
approximates (its exact pairing is ``<phi_+, V> = <Y, b_run> + <rho, penalty>``,
:class:`~densafe.hjb.semilagrangian.SLSolution`); ``penalty_cost = <rho, penalty>`` and the
danger mass are exact.
"""

from __future__ import annotations

import hashlib
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.density.result import DensityResult
from densafe.density.stationary import _adjoint_result
from densafe.engine import Primal, SerialEngine
from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.hjb.semilagrangian import DEFAULT_SL_CFL, SLSolution, solve_hjb_sl
from densafe.problem import QuadraticCost, SafeControlProblem

__all__ = ["SemiLagrangianEngine"]

Array = NDArray[np.float64]
ADJOINT_KEYS = ("solver", "rtol")


class SemiLagrangianEngine(SerialEngine):
    """The serial engine with the semi-Lagrangian primal and its exact dual.

    Parameters
    ----------
    problem : SafeControlProblem
    grid : Grid
    **options
        Keyword options of :func:`~densafe.hjb.semilagrangian.solve_hjb_sl` (``cfl``,
        ``dt``, ``substeps``, ``n_candidates``, ``refine_tol``, ``policy_tol``,
        ``max_iter``, ``solver``, ``rtol``, ``mode``); an unknown key raises
        :class:`~densafe.errors.InvalidInput` naming it.
    compiled : CompiledSystem, optional
        The system's compiled parts: with them the chain's paths and improvement run in
        the compiled kernels where they fit (``solve_hjb_sl``'s ``compiled``; the same
        ``V`` and policy to rounding).
    """

    name = "semi-lagrangian"
    OPTIONS = ("cfl", "dt", "substeps", "n_candidates", "refine_tol", "policy_tol",
               "max_iter", "solver", "rtol", "mode")

    def __init__(self, problem: SafeControlProblem, grid: Grid, *, compiled: Any = None,
                 **options: Any) -> None:
        super().__init__(problem, grid, None)
        self.compiled = compiled
        bad = sorted(set(options) - set(self.OPTIONS))
        if bad:
            raise InvalidInput(f"unknown option(s) of the semi-Lagrangian primal: {bad}; "
                               f"known: {list(self.OPTIONS)}")
        self.options: dict[str, Any] = {"cfl": DEFAULT_SL_CFL} | options
        self.last: SLSolution | None = None
        #: the action of every policy this engine returned (a few MB each), so that the
        #: exact dual of any earlier iterate can be rebuilt (the returned iterate)
        self.actions: dict[bytes, Array] = {}

    def set_known(self, region: NDArray[np.bool_], value: Array | None = None) -> None:
        """Ignored: the chain follows u0's loop at zero cost without Dirichlet data."""

    @staticmethod
    def _key(policy: Array) -> bytes:
        return hashlib.sha256(np.ascontiguousarray(policy, dtype=float).tobytes()).digest()

    def _initial_action(self, policy: Array | None) -> Array | None:
        if policy is None:
            return None
        known = self.actions.get(self._key(policy))
        if known is not None:
            return known
        cost = self.problem.cost
        if self.options.get("mode", "auto") != "constant" and isinstance(cost, QuadraticCost) \
                and cost.reference is not None:
            m = self.problem.u_lo.size
            bshape = (m,) + (1,) * self.grid.ndim
            c0 = np.clip(cost.ref(self.x), self.problem.u_lo.reshape(bshape),
                         self.problem.u_hi.reshape(bshape))
            dev: Array = np.asarray(policy, dtype=float) - c0
            return dev
        return np.asarray(policy, dtype=np.float64)

    def solve(self, penalty: Array | float, penalty_set: NDArray[np.bool_] | None,
              value: Array | None, policy: Array | None) -> Primal:
        p = self.problem
        sol = solve_hjb_sl(self.grid, dynamics=p.dynamics, cost=p.cost, kappa=p.kappa,
                           u_lo=p.u_lo, u_hi=p.u_hi, sigma=penalty, danger=penalty_set,
                           initial_action=self._initial_action(policy),
                           compiled=self.compiled, **self.options)
        self.last = sol
        self.actions[self._key(sol.policy)] = sol.action
        rtol = float(self.options.get("rtol", 1e-10))
        lin = bool(sol.linear_residual <= rtol * (1 + 1e-9))
        return Primal(sol.value, sol.policy, sol.iterations, bool(sol.converged), lin,
                      float(sol.linear_residual), sol.message)

    def adjoint(self, policy: Array, options: dict[str, Any]) -> DensityResult:
        """The exact dual of the chain of a policy this engine returned."""
        bad = sorted(set(options) - set(ADJOINT_KEYS))
        if bad:
            raise InvalidInput(f"the semi-Lagrangian primal's adjoint takes only "
                               f"{list(ADJOINT_KEYS)} as `density` options, got {bad}")
        t0 = time.perf_counter()
        sol = self.last
        if sol is None or not np.array_equal(policy, sol.policy):
            action = self.actions.get(self._key(policy))
            if action is None:
                raise InvalidInput("the semi-Lagrangian adjoint is the exact dual of a "
                                   "policy this engine returned; `policy` is not one")
            p = self.problem
            sol = solve_hjb_sl(self.grid, dynamics=p.dynamics, cost=p.cost, kappa=p.kappa,
                               u_lo=p.u_lo, u_hi=p.u_hi, initial_action=action,
                               evaluate_only=True, compiled=self.compiled, **self.options)
        t1 = time.perf_counter()
        rtol = float(options.get("rtol", 1e-11))
        rho, _ = sol.density(self.phi, solver=str(options.get("solver", "auto")), rtol=rtol)
        t2 = time.perf_counter()
        info: dict[str, Any] = {"scheme": "semi-lagrangian primal", "dt": sol.dt,
                                "substeps": sol.substeps, "residual": rtol}
        return _adjoint_result(self.grid, rho, self.phi, self.problem.supply,
                               self.problem.kappa, info, rtol,
                               f"semi-Lagrangian primal chain, dt = {sol.dt:.4g}; ",
                               (t0, t1, t2))

    def describe(self) -> dict[str, Any]:
        return {"primal": "semi-lagrangian",
                "primal_options": {k: v for k, v in self.options.items()},
                "primal_engine": "numpy" if self.last is None else self.last.engine}
