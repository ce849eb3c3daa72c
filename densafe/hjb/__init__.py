"""The primal: the discounted HJB equation on a grid (upwind scheme, policy iteration)."""

from densafe.hjb.improve import AffineQuadraticModel, ProbeResult, probe_affine_quadratic
from densafe.hjb.linsolve import LinearSolveInfo, LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import (
    UpwindStencil,
    forward_backward_differences,
    system_matrix,
    upwind_generator,
)
from densafe.hjb.solver import (
    HJBSettings,
    HJBSolution,
    PolicyEvaluationError,
    evaluate_policy,
    penalty_field,
    solve_hjb,
)

try:  # the divergence error of the linear solvers, where this version of linsolve has it
    from densafe.hjb.linsolve import LinearSolverError
except ImportError:  # pragma: no cover

    class LinearSolverError(RuntimeError):  # type: ignore[no-redef]
        """Placeholder: this version of the linear solvers raises no error of its own."""


__all__ = [
    "AffineQuadraticModel",
    "HJBSettings",
    "HJBSolution",
    "LinearSolveInfo",
    "LinearSolverError",
    "LinearSolverSettings",
    "PolicyEvaluationError",
    "ProbeResult",
    "StencilSystem",
    "UpwindStencil",
    "evaluate_policy",
    "forward_backward_differences",
    "penalty_field",
    "probe_affine_quadratic",
    "solve_hjb",
    "solve_linear",
    "system_matrix",
    "upwind_generator",
]
