"""The toy example of Fig. 3: a damped rotation fed by a Gaussian supply.

``x' = A x`` with ``A = [[-0.05, 0.6], [-0.6, -0.05]]``, ``phi_+ = N(mu, 0.1 I)``,
``mu = (-2, 2)``, ``kappa = 0.15``; ``kappa + div f = 0.05 > 0`` everywhere, so
Proposition 1 applies. ``densafe toy`` computes ``rho_s`` on a grid over ``[-4, 4]^2`` by
KDE, by characteristics and by the discrete adjoint, and compares them (the runner is
:func:`densafe.app.run_toy`, ``densafe toy``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from densafe.grid import Grid
from densafe.supply import Gaussian

__all__ = ["A_TOY", "MU_TOY", "COV_TOY", "KAPPA_TOY", "toy_closed_loop", "toy_supply",
           "toy_grid", "toy_divergence", "compare"]

Array = NDArray[np.float64]

A_TOY = np.array([[-0.05, 0.6], [-0.6, -0.05]])
MU_TOY = np.array([-2.0, 2.0])
COV_TOY = 0.1 * np.eye(2)
KAPPA_TOY = 0.15
BOX = 4.0

#: Defaults of :func:`densafe.app.run_toy` (and of ``densafe toy``).
DEFAULT_SAMPLES = 50_000
DEFAULT_GRID = 161
DEFAULT_T_S = 0.025  # the KDE refuses 0.04 (a step moves farther than h = 0.075)


def toy_closed_loop(x: Array) -> Array:
    """``f(x) = A x``, state-first ``(2, *b) -> (2, *b)``."""
    result: Array = np.einsum("ij,j...->i...", A_TOY, x)
    return result


def toy_divergence(x: Array) -> Array:
    """``div f = tr A = -0.1``, shape ``b``."""
    return np.full(np.shape(x)[1:], np.trace(A_TOY))


def toy_supply() -> Gaussian:
    """``phi_+ = N(mu, 0.1 I)`` with unit intensity (``Phi_+ = 1``)."""
    return Gaussian(MU_TOY, COV_TOY)


def toy_grid(n: int = DEFAULT_GRID) -> Grid:
    """``n x n`` nodes over ``[-4, 4]^2``."""
    return Grid([-BOX, -BOX], [BOX, BOX], (n, n))


def compare(a: Array, b: Array) -> tuple[float, float]:
    """Relative L1 and max differences of ``a`` against the reference ``b``."""
    l1 = float(np.abs(a - b).sum() / np.abs(b).sum())
    mx = float(np.abs(a - b).max() / np.abs(b).max())
    return l1, mx
