"""The primal: the discounted HJB equation on a grid (upwind scheme, policy iteration)."""

from densafe.hjb.linsolve import LinearSolveInfo, LinearSolverSettings, StencilSystem, solve_linear
from densafe.hjb.operator import (
    UpwindStencil,
    forward_backward_differences,
    system_matrix,
    upwind_generator,
)
from densafe.hjb.solver import HJBSettings, HJBSolution, evaluate_policy, penalty_field, solve_hjb

__all__ = [
    "HJBSettings",
    "HJBSolution",
    "LinearSolveInfo",
    "LinearSolverSettings",
    "StencilSystem",
    "UpwindStencil",
    "evaluate_policy",
    "forward_backward_differences",
    "penalty_field",
    "solve_hjb",
    "solve_linear",
    "system_matrix",
    "upwind_generator",
]
