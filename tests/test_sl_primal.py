"""Policy iteration on the semi-Lagrangian chain (densafe.hjb.semilagrangian)."""

import math

import numba
import numpy as np
import pytest

from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.hjb.semilagrangian import _Chain, interpolate_values, solve_hjb_sl
from densafe.problem import ControlAffine, QuadraticCost
from densafe.verify import CompiledSystem


def _lqr_1d(n):
    g = Grid(lo=[-2.0], hi=[2.0], shape=[n])
    s = solve_hjb_sl(g, dynamics=ControlAffine.linear([[0.0]], [[1.0]]),
                     cost=QuadraticCost.lqr([[1.0]], [[1.0]]), kappa=0.5, u_lo=[-10],
                     u_hi=[10], solver="direct")
    return g, s


def test_lqr_value_and_convergence_order():
    """x' = u, C = x^2 + u^2, kappa = 0.5: V = p x^2 with p^2 + kappa p - 1 = 0 (the
    discounted Riccati equation; the box |u| <= 10 never binds for |x| <= 2)."""
    p = (-0.5 + math.sqrt(0.25 + 4.0)) / 2.0
    errs, hs = [], []
    for n in (41, 81, 161):
        g, s = _lqr_1d(n)
        assert s.converged, s.message
        assert s.mode == "constant"
        x = g.points()[0]
        inner = np.abs(x) <= 1.0
        errs.append(float(np.max(np.abs(s.value - p * x**2)[inner])))
        hs.append(float(g.spacing[0]))
        # the runtime table approaches the LQR gain u = -p x
        assert np.max(np.abs(s.policy[0] + p * x)[inner]) < 20 * hs[-1]
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert 0.8 < order < 1.3, (errs, order)  # first order at a fixed cfl (module doc)
    assert errs[-1] < 0.015


def test_value_zero_exactly_where_u0_is_clean():
    """x' = u, u0 = -x, |u| <= 1.5 on [-2, 2], danger x >= 1.8: from |x| <= 1.5 u0's
    loop runs unsaturated towards 0 and never meets the danger nodes, so V = 0 and
    u* = u0 exactly there; where u0 saturates, V > 0."""
    g = Grid(lo=[-2.0], hi=[2.0], shape=[81])
    x = g.points()[0]
    cost = QuadraticCost(R=[[1.0]], reference=lambda z: -z)
    danger = x >= 1.8 - 1e-9
    s = solve_hjb_sl(g, dynamics=ControlAffine.linear([[0.0]], [[1.0]]), cost=cost,
                     kappa=1.0, u_lo=[-1.5], u_hi=[1.5], sigma=50.0, danger=danger,
                     solver="direct")
    assert s.converged and s.mode == "deviation"
    clean = np.abs(x) <= 1.5 + 1e-9
    assert np.all(s.value[clean] == 0.0)
    assert np.all(s.policy[0][clean] == -x[clean])
    assert np.all(s.value[~clean] > 0)
    assert np.all(s.value[danger] > s.value[~clean & ~danger].max())


def _double_integrator(n=31):
    g = Grid(lo=[-1.0, -1.0], hi=[1.0, 1.0], shape=[n, n])
    X = g.points()
    danger = X[0] >= 0.6
    cost = QuadraticCost(R=[[1.0]], reference=lambda z: -1.0 * z[0] - 1.5 * z[1])
    dyn = ControlAffine.linear([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])
    return g, danger, cost, dyn


def test_policy_iteration_is_monotone_and_greedy():
    """V never increases across the iterations (node by node), and the returned action
    is the minimizer of the Q-value, checked against a brute-force lattice."""
    g, danger, cost, dyn = _double_integrator()
    values = []
    s = solve_hjb_sl(g, dynamics=dyn, cost=cost, kappa=1.0, u_lo=[-1.0], u_hi=[1.0],
                     sigma=20.0, danger=danger, solver="direct",
                     callback=lambda i, V, u: values.append(V.copy()))
    assert s.converged, s.message
    assert s.iterations >= 3
    for a, b in zip(values, values[1:], strict=False):
        assert np.all(b <= a + 1e-10 * (1 + np.abs(a)))
    assert s.increase <= 1e-10 * max(s.value_max)
    assert values[-1].min() >= 0 and values[-1].max() < values[0].max()
    # brute force: Q(a) on 401 actions per node over the node's range
    lo, hi = np.array([-1.0]), np.array([1.0])
    pen = np.where(danger, 20.0, 0.0)
    ch = _Chain(g, dyn, cost, lo, hi, cost.ref, pen, 1.0, s.dt, s.substeps)
    X = g.points().reshape(2, -1)
    c0 = np.clip(cost.ref(X), -1.0, 1.0)
    V = s.value.ravel()
    q_star = ch.q(s.action.reshape(1, -1), V)
    brute = np.full(g.size, np.inf)
    for t in np.linspace(0.0, 1.0, 401):
        a = (lo[:, None] - c0) + t * (hi - lo)[:, None]
        brute = np.minimum(brute, ch.q(a, V))
    # the golden section stops at 1e-3 of the range: the Q-value is within a hair of the
    # lattice's best (a lattice of 401 is not exact either: allow the two to differ by
    # what a 1/400 step changes)
    assert np.all(q_star <= brute + 1e-3 * (1 + np.abs(brute)))
    np.testing.assert_allclose(q_star, V, rtol=1e-9, atol=1e-12)  # V is its own Q-value


def test_exact_dual_of_the_returned_policy():
    g, danger, cost, dyn = _double_integrator(25)
    s = solve_hjb_sl(g, dynamics=dyn, cost=cost, kappa=1.0, u_lo=[-1.0], u_hi=[1.0],
                     sigma=20.0, danger=danger, solver="direct")
    rng = np.random.default_rng(0)
    phi = rng.random(g.shape)
    rho, Y = s.density(phi, solver="direct")
    pen = np.where(danger, 20.0, 0.0).ravel()
    primal = float(np.sum(phi * s.value))
    dual = float(np.dot(Y.ravel(), s.running) + np.dot(rho.ravel(), pen))
    assert abs(primal - dual) <= 1e-10 * abs(primal)
    assert abs(1.0 * rho.sum() / phi.sum() - 1) < 1e-10  # kappa sum(rho) = sum(phi)
    assert rho.min() >= 0
    # the iterative dual agrees with the direct one
    rho_it, _ = s.density(phi, rtol=1e-12)
    np.testing.assert_allclose(rho_it, rho, rtol=1e-8, atol=1e-12)


def test_interpolate_values_matches_the_grid():
    g = Grid(lo=[-1.0, 0.0], hi=[1.0, 2 * math.pi], shape=[9, 12], periodic=[False, True])
    rng = np.random.default_rng(1)
    table = rng.random(g.shape)
    y = np.stack([rng.uniform(-1.5, 1.5, 50), rng.uniform(-7, 14, 50)])
    np.testing.assert_allclose(interpolate_values(g, table, y), g.interpolate(table, y),
                               rtol=1e-12, atol=1e-14)


def test_bad_input_names_the_argument():
    g, danger, cost, dyn = _double_integrator(9)
    kw = dict(dynamics=dyn, kappa=1.0, u_lo=[-1.0], u_hi=[1.0])
    with pytest.raises(InvalidInput, match="`mode`"):
        solve_hjb_sl(g, cost=QuadraticCost(R=[[1.0]]), mode="deviation", **kw)
    with pytest.raises(InvalidInput, match="`kappa`"):
        solve_hjb_sl(g, cost=cost, **{**kw, "kappa": -1.0})
    with pytest.raises(InvalidInput, match="`n_candidates`"):
        solve_hjb_sl(g, cost=cost, n_candidates=2, **kw)
    with pytest.raises(InvalidInput, match="`sigma`"):
        solve_hjb_sl(g, cost=cost, sigma=-1.0, **kw)


def _planar():
    # x' = 1, y' = u: steer around a disc at the origin, cost u^2 + y^2 (test_synthesis)
    from densafe import SafeControlProblem
    from densafe.supply import TruncatedGaussian

    dyn = ControlAffine(
        lambda x: np.stack([np.ones_like(x[0]), np.zeros_like(x[0])]),
        lambda x: np.stack([np.zeros_like(x[0]), np.ones_like(x[0])])[:, None],
    )
    cost = QuadraticCost(R=[[1.0]], state_cost=lambda x: x[1] ** 2)
    supply = TruncatedGaussian([-1.6, 0.0], np.diag([0.01, 0.04]), [-1.9, -0.5], [-1.3, 0.5])
    return SafeControlProblem(dyn, cost, 0.5, [-2.0], [2.0],
                              lambda x: x[0] ** 2 + x[1] ** 2 < 0.4**2, supply,
                              {"name": "planar disc", "radius": 0.4})


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_algorithm_1_with_the_semi_lagrangian_engine_is_safe_in_simulation():
    from densafe.density import rollout
    from densafe.density.rollout import closed_loop
    from densafe.sl_engine import SemiLagrangianEngine
    from densafe.synthesis import synthesize

    prob = _planar()
    grid = Grid([-2, -1.5], [2, 1.5], (81, 61))
    eng = SemiLagrangianEngine(prob, grid)
    res = synthesize(prob, grid, max_iter=30, density_options=dict(n_trajectories=1500,
                     t_s=0.05), progress=False, engine=eng)
    assert res.converged, res.message
    assert all(c["passed"] for c in res.checks.values()), res.checks
    assert res.history[0]["danger_trajectories"] > 0  # the free optimum hits the disc
    x0 = prob.supply.sample(2000, np.random.default_rng(123))
    traj = rollout(closed_loop(prob.dynamics, res.controller()), x0, t_s=0.01,
                   n_steps=400).states
    assert np.min(np.hypot(traj[:, 0], traj[:, 1])) > 0.4
    # the engine's adjoint is the exact dual of the chain of a policy it returned
    dens = eng.adjoint(res.policy, {})
    assert dens.mass_check is not None and dens.mass_check.passed
    with pytest.raises(InvalidInput, match="returned"):
        eng.adjoint(res.policy + 0.1, {})
    with pytest.raises(InvalidInput, match="unknown option"):
        SemiLagrangianEngine(prob, grid, cfll=2.0)


def test_periodic_transport_against_the_closed_form():
    """theta' = 1 on a circle, C = 1 + sin(theta) + u^2: u* = 0 and
    V = 1/kappa + (kappa sin + cos) / (kappa^2 + 1). dt = 4 cells lands on nodes (past the
    seam), so what is left is the hat-function quadrature of the path cost: second order
    (measured 2.9e-3, 7.2e-4, 1.8e-4)."""
    kappa = 0.5
    errs = []
    for n in (32, 64, 128):
        g = Grid([0.0], [2 * math.pi], [n], periodic=[True])
        s = solve_hjb_sl(g, dynamics=lambda x, u: np.ones_like(x) + 0.0 * u,
                         cost=QuadraticCost(R=[[1.0]], state_cost=lambda x: 1 + np.sin(x[0])),
                         kappa=kappa, u_lo=[-1.0], u_hi=[1.0], solver="direct")
        assert s.converged and s.mode == "constant"
        assert np.all(s.policy == 0.0)
        th = g.points()[0]
        exact = 1 / kappa + (kappa * np.sin(th) + np.cos(th)) / (kappa**2 + 1)
        errs.append(float(np.max(np.abs(s.value - exact))))
    order = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(order > 1.8), (errs, order)
    assert errs[-1] < 3e-4, errs


# ------------------------------------------------------------ the compiled path kernel
@numba.njit(cache=True)
def _pend_rhs(x, u, p, out):
    out[0] = x[1] + p[2] * u[1]
    out[1] = -np.sin(x[0]) - p[3] * x[1] + u[0]


@numba.njit(cache=True)
def _pend_u0(x, p, out):
    out[0] = -p[0] * x[1] - 0.2 * np.sin(x[0])
    out[1] = -p[1] * np.sin(x[0])


@numba.njit(cache=True)
def _pend_dist(x, p):
    return 1.2 - x[1]


def _pendulum():
    """A damped pendulum on a periodic angle with two inputs (torque, a drift on the
    angle), its compiled parts, and eq. (26)'s cost with u0; danger: omega >= 1.2."""
    p = np.array([0.5, 0.3, 0.2, 0.1])
    cs = CompiledSystem(rhs=_pend_rhs, nominal=_pend_u0, distance=_pend_dist, p=p)
    g = Grid(lo=[-math.pi, -2.0], hi=[math.pi, 2.0], shape=[24, 17], periodic=[True, False])

    def dyn(x, u):
        return np.stack([x[1] + p[2] * u[1], -np.sin(x[0]) - p[3] * x[1] + u[0]])

    def u0(x):
        return np.stack([-p[0] * x[1] - 0.2 * np.sin(x[0]), -p[1] * np.sin(x[0])])

    danger = g.points()[1] >= 1.2
    kw = dict(dynamics=dyn, kappa=0.7, u_lo=[-1.0, -0.5], u_hi=[1.0, 0.5], danger=danger,
              sigma=30.0, solver="direct", n_candidates=5)
    return g, cs, QuadraticCost(R=[[1.0, 0.2], [0.2, 2.0]], reference=u0), kw


@pytest.mark.parametrize("mode", ["deviation", "constant"])
def test_compiled_kernel_agrees_with_numpy(mode):
    """The same chain through the compiled kernel and through numpy (a periodic axis, two
    inputs, a coupled R, the penalty interpolated along the paths, both action modes):
    the same policy iterations, V, policy, step costs and paths to 1e-10, and the policy
    iteration stays monotone."""
    g, cs, cost, kw = _pendulum()
    runs = {}
    for engine in ("numpy", "compiled"):
        vals = []
        runs[engine] = (solve_hjb_sl(g, cost=cost, mode=mode, compiled=cs, engine=engine,
                                     callback=lambda i, V, u, vals=vals: vals.append(V.copy()),
                                     **kw),
                        vals)
    a, b = runs["numpy"][0], runs["compiled"][0]
    assert a.engine == "numpy" and b.engine == "compiled" and b.engine_note == ""
    assert a.converged and b.converged, (a.message, b.message)
    assert a.iterations == b.iterations >= 3
    scale = 1.0 + float(np.max(np.abs(a.value)))
    assert float(np.max(np.abs(a.value - b.value))) <= 1e-10 * scale
    assert float(np.max(np.abs(a.policy - b.policy))) <= 1e-10
    assert float(np.max(np.abs(a.action - b.action))) <= 1e-10
    assert float(np.max(np.abs(a.running - b.running))) <= 1e-10 * scale
    assert float(np.max(np.abs(a.penalty - b.penalty))) <= 1e-10 * scale
    assert float(np.max(np.abs(a.penalty))) > 0  # the penalty reached the paths
    for pa, pb in zip(a.path, b.path, strict=True):
        assert float(np.max(np.abs(pa - pb))) <= 1e-12
    for va, vb in zip(runs["numpy"][1], runs["compiled"][1], strict=True):
        assert float(np.max(np.abs(va - vb))) <= 1e-10 * scale
    vals = runs["compiled"][1]
    for v0, v1 in zip(vals, vals[1:], strict=False):  # Howard: V_{k+1} <= V_k node by node
        assert np.all(v1 <= v0 + 1e-9 * scale)
    assert b.increase <= 1e-9 * scale


def test_compiled_kernel_falls_back_where_it_does_not_fit():
    """A state cost, a reference other than the compiled nominal or a compiled rhs other
    than the dynamics: "auto" runs numpy and says why, "compiled" refuses."""
    g, cs, cost, kw = _pendulum()
    kw = kw | {"max_iter": 1}
    with_state = QuadraticCost(R=cost.R, reference=cost.reference,
                               state_cost=lambda x: x[1] ** 2)
    other_ref = QuadraticCost(R=cost.R, reference=lambda x: 0.9 * cost.reference(x))
    wrong_rhs = CompiledSystem(rhs=_pend_rhs, nominal=_pend_u0, distance=_pend_dist,
                               p=cs.p * np.array([1.0, 1.0, 2.0, 1.0]))
    for c, comp, needle in ((with_state, cs, "state cost"), (other_ref, cs, "reference"),
                            (cost, wrong_rhs, "rhs")):
        s = solve_hjb_sl(g, cost=c, compiled=comp, **kw)
        assert s.engine == "numpy" and needle in s.engine_note, s.engine_note
        with pytest.raises(InvalidInput, match=needle):
            solve_hjb_sl(g, cost=c, compiled=comp, engine="compiled", **kw)
    assert solve_hjb_sl(g, cost=cost, **kw).engine_note == "no compiled parts"
    with pytest.raises(InvalidInput, match="engine"):
        solve_hjb_sl(g, cost=cost, compiled=cs, engine="fast", **kw)
    with pytest.raises(InvalidInput, match="compiled"):
        solve_hjb_sl(g, cost=cost, engine="compiled", **kw)


def test_compiled_kernel_names_non_finite_paths():
    g, cs, cost, kw = _pendulum()
    bad = CompiledSystem(rhs=_inf_rhs, nominal=_pend_u0, distance=_pend_dist, p=cs.p)

    def dyn(x, u):
        out = kw["dynamics"](x, u)
        out[1] = np.where(x[1] > 1.5, np.inf, out[1])
        return out

    for engine in ("numpy", "compiled"):
        with pytest.raises(InvalidInput, match="not finite after 1 substeps"):
            solve_hjb_sl(g, cost=cost, compiled=bad, engine=engine,
                         **(kw | {"dynamics": dyn, "dt": 0.2, "substeps": 2}))


@numba.njit(cache=True)
def _inf_rhs(x, u, p, out):
    _pend_rhs(x, u, p, out)
    if x[1] > 1.5:
        out[1] = np.inf


def test_synthesis_primal_setting_builds_the_semi_lagrangian_engine():
    """`primal = "semi-lagrangian"` runs Algorithm 1 on SemiLagrangianEngine(cfl =
    primal_cfl): the same iterates as that engine passed by hand, and the result's
    settings say so; the upwind primal's `hjb_settings` are refused with it."""
    from densafe.hjb import HJBSettings
    from densafe.sl_engine import SemiLagrangianEngine
    from densafe.synthesis import synthesize

    prob = _planar()
    grid = Grid([-2, -1.5], [2, 1.5], (33, 25))
    kw = dict(max_iter=2, optimality_solves=0, progress=False,
              density_options=dict(n_trajectories=300, t_s=0.05))
    res = synthesize(prob, grid, primal="semi-lagrangian", primal_cfl=3.0, **kw)
    ref = synthesize(prob, grid, engine=SemiLagrangianEngine(prob, grid, cfl=3.0), **kw)
    assert res.settings["primal"] == "semi-lagrangian" and res.settings["primal_cfl"] == 3.0
    assert res.settings["primal_options"]["cfl"] == 3.0
    assert res.settings["primal_engine"] == "numpy"  # plain callables: no compiled parts
    assert np.array_equal(res.value, ref.value) and np.array_equal(res.policy, ref.policy)
    up = synthesize(prob, grid, **kw)
    assert up.settings["primal"] == "upwind" and "primal_options" not in up.settings
    assert not np.array_equal(up.value, res.value)
    with pytest.raises(InvalidInput, match="hjb_settings"):
        synthesize(prob, grid, primal="semi-lagrangian", hjb_settings=HJBSettings(), **kw)
    with pytest.raises(InvalidInput, match="primal"):
        synthesize(prob, grid, primal="sl", **kw)
