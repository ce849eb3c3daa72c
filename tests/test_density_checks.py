"""The dual's self-checks: mass identities, the characteristics refusal, danger counting,
the t_s refusal, periodic axes, and convergence orders against a closed-form density."""

import numpy as np
import pytest
from scipy.integrate import trapezoid  # np.trapezoid needs numpy >= 2
from scipy.linalg import expm

from densafe.density import (
    DensityError,
    density_adjoint,
    density_characteristics,
    density_kde,
)
from densafe.grid import Grid
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine
from densafe.supply import Gaussian, TruncatedGaussian

# ------------------------------------------------------------- a smooth closed loop
# x1' = x2, x2' = -x1 - 0.3 x2 + u with u = -0.7 x2 tabulated on the grid (multilinear
# interpolation of a linear table is exact): A_cl has trace -1, so with kappa = 2 the rate
# kappa + div f = 1 > 0 (Proposition 1) and the density is smooth.
DYN = ControlAffine.linear([[0.0, 1.0], [-1.0, -0.3]], [[0.0], [1.0]])
K_GAIN = np.array([0.0, 0.7])
KAPPA = 2.0
GRID = Grid([-2.5, -2.5], [2.5, 2.5], (41, 41))
SUP = Gaussian([1.5, 0.0], 0.05)


def _policy(g):
    return GridPolicy(g, -(K_GAIN[:, None, None] * g.points()).sum(axis=0)[None])


@pytest.fixture(scope="module")
def smooth_characteristics():
    return density_characteristics(GRID, DYN, _policy(GRID), SUP, KAPPA, dt=0.05)


def test_mass_check_passes_for_all_methods_on_a_smooth_linear_system(smooth_characteristics):
    pol = _policy(GRID)
    rk = density_kde(GRID, DYN, pol, SUP, KAPPA, n_trajectories=500, t_s=0.02, rng=0)
    ra = density_adjoint(GRID, DYN, pol, SUP, KAPPA)
    rc = smooth_characteristics
    for r in (rk, ra, rc):
        c = r.mass_check
        assert c is not None and c.passed, c
        assert c.measured == pytest.approx(r.total_mass, rel=1e-12)
        assert "passed" in c.message and r.method in c.message
    assert rk.mass_check.rtol <= 1e-9  # KDE: exact to rounding (normalized kernels)
    assert ra.mass_check.rtol <= 1e-8  # adjoint: to the solver's residual
    # the characteristics check compares with an independent forward Monte Carlo
    assert rc.mass_check.expected == pytest.approx(rc.info["check_mass"])
    assert abs(rc.mass_check.error) < 0.01


def test_characteristics_set_mass_agrees_with_kde(smooth_characteristics):
    """Mass in a test set: characteristics against 8 independent KDE batches.

    Tolerance: 4 standard errors of the batch mean, plus the KDE's smoothing bias on the
    set, ``(h^2 / 10) sum_S lap(rho) dV`` (the Epanechnikov variance is ``h^2 / 5``),
    estimated from the characteristics density itself.
    """
    g, rc = GRID, smooth_characteristics
    X = g.points()
    S = (X[0] - 0.8) ** 2 + (X[1] + 0.8) ** 2 < 0.5**2
    pol = _policy(g)
    ms = []
    for seed in range(8):
        rk = density_kde(g, DYN, pol, SUP, KAPPA, n_trajectories=400, t_s=0.02, rng=seed)
        ms.append(rk.density[S].sum() * g.cell_volume)
    h = rk.info["bandwidth"]
    se = np.std(ms, ddof=1) / np.sqrt(len(ms))
    lap = [np.gradient(np.gradient(rc.density, g.spacing[k], axis=k), g.spacing[k], axis=k)
           for k in range(2)]
    bias = sum(h[k] ** 2 / 10 * lap[k][S].sum() * g.cell_volume for k in range(2))
    m_char = rc.density[S].sum() * g.cell_volume
    assert m_char > 0.1 * rc.total_mass  # the set holds a real share of the mass
    assert abs(np.mean(ms) - m_char) <= 4 * se + abs(bias)


def test_characteristics_refuses_a_bang_bang_closed_loop():
    """x' = u, u = -sign(x) in [-1, 1]^2 on the grid: a discontinuous closed loop."""
    g = Grid([-3, -3], [3, 3], (31, 31))
    X = g.points()
    pol = GridPolicy(g, np.clip(-np.sign(X), -1, 1))
    dyn = ControlAffine(
        lambda x: np.zeros_like(x),
        lambda x: np.broadcast_to(np.eye(2).reshape((2, 2) + (1,) * (x.ndim - 1)),
                                  (2, 2) + x.shape[1:]),
    )
    sup = TruncatedGaussian([-2, 0], np.diag([0.04, 0.04]), [-2.5, -0.5], [-1.5, 0.5])
    kappa = 0.5
    disc = X[0] ** 2 + X[1] ** 2 < 0.5**2
    with pytest.raises(DensityError, match="refused") as ei:
        density_characteristics(g, dyn, pol, sup, kappa, dt=0.05, horizon_tol=1e-2,
                                danger=disc)
    msg = str(ei.value)
    assert "Proposition 1" in msg and "discontinuous" in msg and "exceeds" in msg
    assert ei.value.check is not None and not ei.value.check.passed
    assert ei.value.check.measured > 10 * sup.total / kappa
    assert isinstance(ei.value, ValueError)
    # KDE and the adjoint keep their identities on the same closed loop, and both put at
    # most the total mass in the disc
    rk = density_kde(g, dyn, pol, sup, kappa, n_trajectories=300, t_s=0.05, rng=0)
    ra = density_adjoint(g, dyn, pol, sup, kappa)
    for r in (rk, ra):
        assert r.mass_check.passed
        assert 0 < r.density[disc].sum() * g.cell_volume < sup.total / kappa


def test_kde_counts_trajectories_that_cross_a_thin_slab_between_nodes():
    """x' = (1, 0): every trajectory from x1 < 0 crosses the slab 0.312 < x1 < 0.328, which
    holds no grid node (spacing 0.1) and no recorded sample (t_s = 0.1, samples at
    x1 = x1(0) + 0.1 j); the substeps (0.01) see it. Starts with x2 > 0.5 pass above a
    slab limited to |x2| < 0.5."""
    g = Grid([-1, -1], [1, 1], (21, 21))
    x0 = np.array([[-0.55, -0.55, -0.55, -0.55], [0.0, 0.2, 0.7, -0.9]])

    def slab(x):
        return (x[0] > 0.312) & (x[0] < 0.328) & (np.abs(x[1]) < 0.5)

    assert not slab(g.points().reshape(2, -1)).any()

    def f(x):
        return np.stack([np.ones_like(x[0]), np.zeros_like(x[0])])

    r = density_kde(g, f, None, Gaussian([0, 0], 0.1), 1.0, x0=x0, t_s=0.1, substeps=10,
                    n_steps=15, bandwidth=0.15, danger=slab)
    assert r.n_danger_trajectories == 2
    (i0, t0), (i1, t1) = r.info["danger_trajectories"]
    assert (i0, i1) == (0, 1)
    # closed form: x1(t) = -0.55 + t is inside for 0.862 < t < 0.878: the substep at 0.87
    assert t0 == pytest.approx(0.87, abs=1e-9) and t1 == pytest.approx(0.87, abs=1e-9)
    # recorded samples alone would miss it
    r1 = density_kde(g, f, None, Gaussian([0, 0], 0.1), 1.0, x0=x0, t_s=0.1, substeps=1,
                     n_steps=15, bandwidth=0.15, danger=slab)
    assert r1.n_danger_trajectories == 0
    r0 = density_kde(g, f, None, Gaussian([0, 0], 0.1), 1.0, x0=x0, t_s=0.1, n_steps=15,
                     bandwidth=0.15)
    assert r0.n_danger_trajectories is None and "danger_trajectories" not in r0.info


def test_coarse_sampling_interval_is_refused_naming_t_s():
    from densafe.systems.segway import Params, paper_supply, segway_dynamics, u0

    g = Grid([-2.1, -0.6, -0.4, -1.5], [2.1, 2.0, 0.4, 1.5], (49, 14, 18, 12))
    pol = GridPolicy(g, np.asarray(u0(Params())(g.points())).reshape((1,) + g.shape))
    with pytest.raises(ValueError, match="`t_s` = 100 is too coarse") as ei:
        density_kde(g, segway_dynamics(), pol, paper_supply(), 0.5, n_trajectories=16,
                    t_s=100.0, substeps=2000, rng=0)
    assert "h = " in str(ei.value) and "moves" in str(ei.value)
    # a linear drift refused exactly when |F| t_s > h: here |F| = 1 and h = 0.15
    g2 = Grid([-1, -1], [1, 1], (21, 21))

    def f(x):
        return np.stack([np.ones_like(x[0]), np.zeros_like(x[0])])

    x0 = np.array([[-0.5], [0.0]])
    density_kde(g2, f, None, Gaussian([0, 0], 0.1), 1.0, x0=x0, t_s=0.149, n_steps=3,
                bandwidth=0.15)
    with pytest.raises(ValueError, match="t_s"):
        density_kde(g2, f, None, Gaussian([0, 0], 0.1), 1.0, x0=x0, t_s=0.151, n_steps=3,
                    bandwidth=0.15)


# ----------------------------------------------------------------------- periodic
def test_kde_on_a_periodic_axis_wraps_rollouts_and_keeps_all_mass():
    """Transport x' = (1, 0) round a circle of period 2 (axis 0), axis 1 bounded."""
    g = Grid([-1, -1], [1, 1], (40, 21), periodic=[True, False])

    def f(x):
        return np.stack([np.ones_like(x[0]), np.zeros_like(x[0])])

    sup = Gaussian([0.5, 0.0], 0.01)
    r = density_kde(g, f, None, sup, 0.5, n_trajectories=300, t_s=0.04, rng=1)
    assert r.mass_check.passed
    assert r.info["outflow"] < 1e-12 * r.total_mass  # nothing leaves round the circle
    # discounted transport on a circle of period L: rho(x1) sums the images, and in the
    # mean over x2 the stationary marginal is exact:
    # int rho dx2 = sum_m int_0^inf N(x1 - t + m L) e^{-kappa t} dt
    marg = r.density.sum(axis=1) * g.spacing[1]
    t = np.linspace(0, 14, 140_001)
    x1 = g.axes[0]
    dist = (x1[:, None] - 0.5 - t[None]) % 2.0
    dist = np.minimum(dist, 2.0 - dist)
    ref = trapezoid(np.exp(-dist**2 / 0.02) / np.sqrt(0.02 * np.pi)
                       * np.exp(-0.5 * t)[None], t, axis=1)
    ref *= r.captured_fraction / (1 - np.exp(-0.5 * 14))
    assert np.abs(marg - ref).max() < 0.1 * ref.max()  # statistical and kernel error


def test_adjoint_conserves_mass_on_a_periodic_grid():
    g = Grid([0.0, -1.0], [2 * np.pi, 1.0], (32, 21), periodic=[True, False])
    rng = np.random.default_rng(0)
    drift = np.stack([1.0 + 0.5 * np.sin(g.points()[0]), rng.normal(size=g.shape)])
    sup = TruncatedGaussian([0.1, 0.0], np.diag([0.3, 0.05]), [-3, -1], [3, 1])
    r = density_adjoint(g, drift, None, sup, 0.7)
    assert r.mass_check.passed
    assert 0.7 * r.total_mass == pytest.approx(sup.total, rel=1e-6)  # all of phi on the grid


# ------------------------------------------------ convergence against a closed form
A_LIN = np.array([[-0.5, 1.0], [-1.0, -0.5]])
KAPPA_LIN = 3.0  # kappa + tr A = 2 > 0: Proposition 1 holds
SUP_LIN = Gaussian([1.2, 0.0], 0.2)
TOL_LIN = 1e-4


def _closed_form(pts, T):
    """rho(x) = int_0^T phi(e^{-A t} x) e^{-(kappa + tr A) t} dt (as in
    test_characteristics), by 20-point Gauss-Legendre on 20 panels."""
    xs, ws = np.polynomial.legendre.leggauss(20)
    edges = np.linspace(0, T, 21)
    out = np.zeros(pts.shape[1])
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        for x, w in zip(xs, ws, strict=True):
            t = 0.5 * (a + b) + 0.5 * (b - a) * x
            out += (0.5 * (b - a) * w * SUP_LIN.pdf(expm(-A_LIN * t) @ pts)
                    * np.exp(-(KAPPA_LIN + np.trace(A_LIN)) * t))
    return out


def test_kde_and_adjoint_converge_to_the_closed_form_at_their_orders():
    """Relative L1 error at the nodes of the coarsest grid, h = 1.5 dx halved twice.

    KDE: second-order kernel, bias O(h^2); sampling error removed by a deterministic
    weighted lattice of initial states (spacing 0.025, far below h) and the exact flow.
    Adjoint: first-order upwind, O(dx)."""
    L = 3.0
    ns = (31, 61, 121)
    T = np.log(1 / TOL_LIN) / KAPPA_LIN
    gc = Grid([-L, -L], [L, L], (ns[0], ns[0]))
    ref = _closed_form(gc.points().reshape(2, -1), T).reshape(gc.shape)
    r = 4.5 * np.sqrt(0.2)
    u = np.arange(-r, r + 1e-9, 0.025)
    x0 = SUP_LIN.mean[:, None] + np.stack(np.meshgrid(u, u, indexing="ij")).reshape(2, -1)
    w = SUP_LIN.pdf(x0)
    keep = w > 1e-10 * w.max()
    x0, w = x0[:, keep], w[keep]
    t_s = 0.01
    E = expm(A_LIN * t_s)

    def f(x):
        return A_LIN @ x

    err_kde, err_adj = [], []
    for n in ns:
        g = Grid([-L, -L], [L, L], (n, n))
        s = (n - 1) // (ns[0] - 1)
        rk = density_kde(g, None, None, SUP_LIN, KAPPA_LIN, x0=x0, x0_weights=w, t_s=t_s,
                         step=lambda x, dt: E @ x, horizon_tol=TOL_LIN)
        assert rk.mass_check.passed
        err_kde.append(np.abs(rk.density[::s, ::s] - ref).sum() / ref.sum())
        ra = density_adjoint(g, f, None, SUP_LIN, KAPPA_LIN)
        err_adj.append(np.abs(ra.density[::s, ::s] - ref).sum() / ref.sum())
    h = np.array([2 * L / (n - 1) for n in ns])
    order_kde = np.polyfit(np.log(h), np.log(err_kde), 1)[0]
    order_adj = np.polyfit(np.log(h), np.log(err_adj), 1)[0]
    assert order_kde == pytest.approx(2.0, abs=0.25), err_kde
    assert order_adj == pytest.approx(1.0, abs=0.2), err_adj
    assert err_kde[-1] < 0.01 and err_adj[-1] < 0.06
