"""The compiled kernels' shared scalar pieces of :mod:`densafe.integrators`."""

import numba
import numpy as np
import pytest

from densafe.integrators import quad_diff


@numba.njit
def _quad(u, v, R):  # type: ignore[no-untyped-def]
    return quad_diff(u, v, R)  # inlined, as the kernels call it


@pytest.mark.parametrize("m", [1, 2, 3])
def test_quad_diff_is_the_quadratic_form(m: int) -> None:
    rng = np.random.default_rng(m)
    for _ in range(20):
        A = rng.normal(size=(m, m))
        R = A @ A.T + np.eye(m)
        u, v = rng.normal(size=m), rng.normal(size=m)
        d = u - v
        q = _quad(u, v, R)
        assert q == pytest.approx(float(d @ R @ d), rel=1e-13)
        # the summation order the kernels rely on (bit for bit): a outer, b inner
        ref = 0.0
        for a in range(m):
            for b in range(m):
                ref += (u[a] - v[a]) * R[a, b] * (u[b] - v[b])
        assert q == ref


def test_quad_diff_of_the_input_box_test() -> None:
    # (clip(u) - u)^T R (clip(u) - u): zero inside the box, the clipped excess outside
    R = np.array([[2.0, 0.5], [0.5, 1.0]])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    inside = np.array([0.3, -0.9])
    assert _quad(np.clip(inside, lo, hi), inside, R) == 0.0
    out = np.array([3.0, -1.0])
    assert _quad(np.clip(out, lo, hi), out, R) == pytest.approx(2.0 * 4.0)
