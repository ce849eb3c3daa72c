import numpy as np
import pytest
from scipy import integrate
from scipy.linalg import expm

from densafe.density import density_characteristics
from densafe.density.characteristics import fd_divergence
from densafe.supply import Gaussian

A = np.array([[-0.3, 0.8], [-0.5, -0.2]])
KAPPA = 0.4
SUP = Gaussian([1.0, -0.5], [[0.2, 0.05], [0.05, 0.1]], intensity=2.0)


def f(x):
    return np.einsum("ij,j...->i...", A, x)


def exact(x, T):
    # linear flow in closed form: Phi_f(x, -t) = e^{-A t} x, lambda(t) = (kappa + tr A) t
    def integrand(t):
        return SUP.pdf((expm(-A * t) @ x)[:, None])[0] * np.exp(-(KAPPA + np.trace(A)) * t)

    return integrate.quad(integrand, 0, T, limit=400, epsabs=1e-13, epsrel=1e-11)[0]


def test_linear_closed_form():
    pts = np.array([[1.0, 0.0, -0.5, 2.0, 1.2], [-0.5, 0.3, 0.4, 1.0, -0.9]])
    T = 25.0
    r = density_characteristics(pts, f, None, SUP, KAPPA, t_max=T, dt=0.02)
    ref = np.array([exact(p, T) for p in pts.T])
    np.testing.assert_allclose(r.density, ref, rtol=1e-6, atol=1e-9)
    assert r.info["min_rate"] == pytest.approx(KAPPA + np.trace(A), rel=1e-6)


def test_fourth_order_in_dt():
    pts = np.array([[1.0, 0.5], [-0.5, 0.0]])
    ref = np.array([exact(p, 10.0) for p in pts.T])
    errs = []
    dts = (0.4, 0.2, 0.1)
    for dt in dts:
        r = density_characteristics(pts, f, None, SUP, KAPPA, t_max=10.0, dt=dt,
                                    divergence=lambda y: np.full(y.shape[1:], np.trace(A)))
        errs.append(np.abs(r.density - ref).max())
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert slope == pytest.approx(4.0, abs=0.5)


def test_fd_divergence_nonlinear():
    def g(x):
        return np.stack([np.sin(x[0]) * x[1], x[1] ** 3 - x[0]])

    y = np.random.default_rng(0).normal(size=(2, 20))
    np.testing.assert_allclose(fd_divergence(g)(y), np.cos(y[0]) * y[1] + 3 * y[1] ** 2,
                               rtol=1e-7, atol=1e-8)
