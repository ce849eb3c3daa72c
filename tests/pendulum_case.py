"""A shared test case of the dual's engines (imported by the rollout and KDE tests).

x1' = x2, x2' = -sin(x1) - 0.2 x2 + u on a grid with a periodic angle axis; the policy is
a nonlinear table (multilinear in between), so the engines' interpolation is exercised.
"""

import numba
import numpy as np

from densafe.grid import Grid

GRID = Grid([-np.pi, -3.0], [np.pi, 3.0], (24, 19), periodic=[True, False])
TABLE = (np.sin(GRID.points()[0]) * 0.8 - 0.5 * np.tanh(GRID.points()[1]))[None]


def F(x, u):
    return np.stack([x[1], -np.sin(x[0]) - 0.2 * x[1] + u[0]])


@numba.njit(cache=True)
def rhs(x, u, p, out):
    out[0] = x[1]
    out[1] = -np.sin(x[0]) - p[0] * x[1] + u[0]


P = np.array([0.2])


def x0_of(N, seed=0):
    """``N`` initial states, uniform on [-3, 3] x [-2, 2]."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-3, 3, N), rng.uniform(-2, 2, N)])


def slab(x):
    """A thin danger slab in x2."""
    return (x[1] > 1.1) & (x[1] < 1.15)
