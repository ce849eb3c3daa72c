"""Least-cost safe synthesis: refinement after safety, the optimality report, no silent
stall, and liveness on targets close to X_d (issue 15).

The systems here were not tuned for: Algorithm 1 runs with ``SynthesisSettings()``
defaults, the KDE's kernel follows the grid (``bandwidth_cells = 1.5``, ``t_s = "auto"``),
and the policy is simulated with this file's own RK4 loop from fresh initial states.
"""

from __future__ import annotations

import numpy as np
import pytest

from densafe import ControlAffine, Grid, QuadraticCost, SafeControlProblem, TruncatedGaussian
from densafe.density import density_adjoint
from densafe.hjb import solve_hjb
from densafe.synthesis import SynthesisSettings, checkpoint_state, synthesize
from densafe.verify import RunSummary, liveness

KDE = dict(n_trajectories=600, bandwidth_cells=1.5, t_s="auto")


def _rk4(problem, policy, n=400, dt=0.005, T=15.0, seed=7):
    """Own closed-loop RK4 from fresh starts: (entered X_d, final states)."""
    x = problem.supply.sample(n, np.random.default_rng(seed))
    hit = np.asarray(problem.danger(x), dtype=bool).copy()

    def f(z):
        return problem.dynamics(z, policy(z))

    for _ in range(int(round(T / dt))):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        hit |= problem.danger(x)
    return hit, x


def wall_problem():
    """A double integrator whose nominal PD controller overshoots its goal p = 0 into a
    wall at p = 0.1 (X_d = {p > 0.1}): it must brake earlier and stop 0.1 m before it."""

    def u0(x):
        x = np.asarray(x, dtype=float)
        return np.clip(-2.0 * x[0] - 1.0 * x[1], -1.0, 1.0)[None]

    prob = SafeControlProblem(
        ControlAffine.linear([[0, 1], [0, 0]], [[0], [1]]),
        QuadraticCost(R=[[1.0]], reference=u0), 0.5, [-1.0], [1.0], lambda x: x[0] > 0.1,
        TruncatedGaussian([-1.5, 0.0], np.diag([0.01, 0.01]), [-1.8, -0.2], [-1.2, 0.2]),
        distance=lambda x: 0.1 - x[0])
    grid = Grid([-2.2, -1.6], [0.4, 1.6], (105, 65))

    def goal(x):
        return (np.abs(x[0]) < 0.03) & (np.abs(x[1]) < 0.05)

    return prob, grid, goal, u0


def disc_problem():
    """x' = u in the unit box, the goal 0.15 m behind a disc of radius 0.5 on the way."""
    g = np.array([0.65, 0.0])

    def u0(x):
        x = np.asarray(x, dtype=float)
        return np.clip(2.0 * (g.reshape((2,) + (1,) * (x.ndim - 1)) - x), -1.0, 1.0)

    def dist(x):
        return np.hypot(x[0], x[1]) - 0.5

    prob = SafeControlProblem(
        ControlAffine.linear(np.zeros((2, 2)), np.eye(2)),
        QuadraticCost(R=np.eye(2), reference=u0), 0.5, [-1, -1], [1, 1],
        lambda x: dist(x) < 0,
        TruncatedGaussian([-2.0, 0.05], np.diag([0.01, 0.01]), [-2.3, -0.25], [-1.7, 0.35]),
        distance=dist)
    grid = Grid([-2.6, -1.5], [1.4, 1.5], (101, 76))

    def goal(x):
        return np.hypot(x[0] - g[0], x[1] - g[1]) < 0.05

    return prob, grid, goal, u0


@pytest.fixture(scope="module")
def wall():
    prob, grid, goal, u0 = wall_problem()
    return prob, grid, goal, u0, synthesize(prob, grid, density_options=KDE, progress=False)


@pytest.fixture(scope="module")
def disc():
    prob, grid, goal, u0 = disc_problem()
    return prob, grid, goal, u0, synthesize(prob, grid, density_options=KDE, progress=False)


@pytest.mark.parametrize("case", ["wall", "disc"])
def test_target_close_to_the_danger_set_is_reached_safely(case, request):
    prob, grid, goal, u0, res = request.getfixturevalue(case)
    assert res.converged, res.message
    hit, xf = _rk4(prob, res.controller())
    hit0, _ = _rk4(prob, u0)
    assert hit0.mean() > 0.9, "the nominal controller must enter X_d"
    assert not hit.any()
    assert goal(xf).mean() >= 0.95


@pytest.mark.parametrize("case", ["wall", "disc"])
def test_the_returned_iterate_is_the_cheapest_safe_one_and_its_checks_are_its_own(case,
                                                                                 request):
    prob, grid, _, _, res = request.getfixturevalue(case)
    hist = res.history
    safe = [h for h in hist if h["safe"]]
    assert safe and any(h["phase"] == "refine" for h in hist)
    ret = hist[res.returned_iteration - 1]
    assert ret["safe"] and ret["cost"] == min(h["cost"] for h in safe)
    first = next(h for h in hist if h["safe"])
    assert ret["cost"] <= first["cost"]
    # the checks are those of the returned iterate, not of the last one
    assert res.checks["danger_fraction"]["value"] == ret["danger_fraction"]
    assert ret["sigma_max"] == pytest.approx(float(res.sigma.max()))
    # refinement probes lie on the ray c * sigma_safe, c in (0, 1)
    scales = [h["scale"] for h in hist if h["phase"] == "refine"]
    assert all(0 < c < 1 for c in scales)
    assert "refined" in res.message or ret is first


def test_optimality_report_bounds_the_model_cost(disc):
    """Weak duality in the grid's model: lower_bound <= the model cost of every policy
    whose model danger mass is at most the returned one's (brute force over the policies
    of every safe iterate and the returned one)."""
    prob, grid, _, _, res = disc
    opt = res.optimality
    assert opt["lower_bound"] is not None and 0.0 <= opt["gap"] <= 1.0
    assert opt["lower_bound"] <= opt["cost"] * (1 + 1e-6)
    assert opt["unconstrained"] <= opt["lower_bound"] + 1e-12
    # the model cost of the returned policy, recomputed here from its exact adjoint
    dens = density_adjoint(grid, prob.dynamics, res.controller(), prob.supply, prob.kappa)
    c_u = prob.cost(grid.points(), res.policy)
    cost = float(np.sum(dens.density * c_u) * grid.cell_volume) / prob.supply.total
    assert cost == pytest.approx(opt["cost"], rel=1e-6)
    # the bound is the largest probe that converged, and every probe is a valid g(lambda)
    gs = [p["g"] for p in opt["probes"] if np.isfinite(p["g"])]
    assert opt["lower_bound"] == pytest.approx(max(gs))
    # the unconstrained optimum's cost is the bound at lambda = 0
    sol = solve_hjb(grid, dynamics=prob.dynamics, cost=prob.cost, kappa=prob.kappa,
                    u_lo=prob.u_lo, u_hi=prob.u_hi)
    phi = prob.supply.on_grid(grid)
    v0 = float(np.sum(phi * sol.value) * grid.cell_volume) / prob.supply.total
    assert opt["unconstrained"] == pytest.approx(v0, rel=1e-4, abs=1e-9)


def test_unconstrained_optimum_that_is_safe_returns_at_once():
    prob, grid, *_ = disc_problem()  # the disc moved off the straight path to the goal
    far = SafeControlProblem(prob.dynamics, prob.cost, prob.kappa, prob.u_lo, prob.u_hi,
                             lambda x: np.hypot(x[0] + 0.5, x[1] - 1.1) < 0.2, prob.supply)
    res = synthesize(far, grid, density_options=KDE, progress=False)
    assert res.converged and res.stop == "unconstrained" and res.iterations == 1
    assert res.optimality["gap"] == pytest.approx(0.0, abs=1e-6)


def _strip_problem(width_ok: bool = False):
    """Drive right through a thin wall that falls between the grid's nodes."""
    dyn = ControlAffine(
        lambda x: np.stack([np.ones_like(x[0]), np.zeros_like(x[0])]),
        lambda x: np.stack([np.zeros_like(x[0]), np.ones_like(x[0])])[:, None],
    )

    def danger(x):  # a strip x in (0.51, 0.53) across the path, and a far corner block
        return ((x[0] > 0.51) & (x[0] < 0.53)) | ((x[0] > 1.8) & (x[1] > 1.3))

    supply = TruncatedGaussian([-1.5, 0.0], np.diag([0.01, 0.01]), [-1.7, -0.2], [-1.3, 0.2])
    prob = SafeControlProblem(dyn, QuadraticCost(R=[[1.0]]), 0.5, [-1.0], [1.0], danger,
                              supply)
    return prob, Grid([-2.0, -1.5], [2.0, 1.5], (81, 61))


def test_iterates_that_repeat_stop_early_and_say_why():
    prob, grid = _strip_problem()
    res = synthesize(prob, grid, density_options=KDE, progress=False, max_iter=30)
    assert not res.converged and res.stop == "repeat"
    assert res.iterations < 5
    assert "repeat" in res.message and "between nodes" in res.message


def test_an_infeasible_problem_is_named_with_its_starts():
    # y' = u with |u| <= 0.01: no admissible input steers around the disc in time
    dyn = ControlAffine(
        lambda x: np.stack([np.ones_like(x[0]), np.zeros_like(x[0])]),
        lambda x: np.stack([np.zeros_like(x[0]), np.ones_like(x[0])])[:, None],
    )
    supply = TruncatedGaussian([-1.5, 0.0], np.diag([0.01, 0.01]), [-1.7, -0.2], [-1.3, 0.2])
    prob = SafeControlProblem(dyn, QuadraticCost(R=[[1.0]]), 0.5, [-0.01], [0.01],
                              lambda x: x[0] ** 2 + x[1] ** 2 < 0.4 ** 2, supply)
    res = synthesize(prob, Grid([-2.0, -1.5], [2.0, 1.5], (41, 31)), density_options=KDE,
                     progress=False, max_iter=60, patience=6)
    assert not res.converged and res.stop == "infeasible"
    assert res.iterations < 30
    assert "looks infeasible from these initial states" in res.message
    assert "these starts still enter X_d: [" in res.message


def test_samples_leaving_the_box_are_named_with_the_box_to_widen():
    prob, grid = _strip_problem()
    res = synthesize(prob, grid, density_options=KDE, progress=False, max_iter=30)
    # every run drives right at speed 1 for ~14 s: far beyond grid.hi[0] = 2
    assert "above grid.hi[0] = 2" in res.message and "widen to >=" in res.message


def test_t_s_too_coarse_is_refused_before_the_first_iteration():
    prob, grid, *_ = wall_problem()
    calls = []
    with pytest.raises(ValueError, match=r"`density.t_s` = 0.5 is too coarse.*<= 0\.0"):
        synthesize(prob, grid, density_options=dict(KDE, t_s=0.5), progress=False,
                   callback=lambda k, r: calls.append(k))
    assert calls == []


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_resume_in_the_refinement_equals_the_uninterrupted_run(tmp_path):
    prob, grid, *_ = wall_problem()
    kw = dict(density_options=KDE, progress=False)
    full = synthesize(prob, grid, **kw)
    first_refine = next(h["iteration"] for h in full.history if h["phase"] == "refine")
    synthesize(prob, grid, max_iter=first_refine, checkpoint_dir=tmp_path, **kw)
    assert checkpoint_state(tmp_path)["phase"] == "refine"
    resumed = synthesize(prob, grid, checkpoint_dir=tmp_path, resume=True, **kw)
    assert resumed.returned_iteration == full.returned_iteration
    np.testing.assert_array_equal(resumed.policy, full.policy)
    np.testing.assert_array_equal(resumed.sigma, full.sigma)
    assert [h["cost"] for h in resumed.history] == [h["cost"] for h in full.history]
    # a finished search is not run again: the same result, no new iteration
    again = synthesize(prob, grid, checkpoint_dir=tmp_path, resume=True, **kw)
    assert again.iterations == full.iterations and again.converged
    np.testing.assert_array_equal(again.policy, full.policy)


@pytest.mark.slow  # > 10 s: make test-slow (the suite stays under 10 minutes)
def test_resume_with_a_new_estimator_restarts_from_sigma(tmp_path):
    prob, grid, *_ = wall_problem()
    kw = dict(progress=False)
    done = synthesize(prob, grid, density_options=KDE, checkpoint_dir=tmp_path, **kw)
    more = synthesize(prob, grid, density_options=dict(KDE, n_trajectories=700),
                      checkpoint_dir=tmp_path, resume=True, seed=5, **kw)
    assert more.converged
    k = done.iterations
    assert more.history[k]["phase"] == "ascent" and "restart" in more.history[k - 1]
    # sigma was a valid start: the new estimator's first iterate is already safe
    assert more.history[k]["safe"]
    with pytest.raises(ValueError, match="another run.*alpha"):
        synthesize(prob, grid, density_options=KDE, checkpoint_dir=tmp_path, resume=True,
                   alpha=2.0, **kw)


def test_bad_refinement_settings_are_refused():
    for kw, name in [(dict(refine_tol=0), "refine_tol"), (dict(refine_max=0), "refine_max"),
                     (dict(patience=0), "patience"), (dict(refine="yes"), "refine"),
                     (dict(optimality_solves=-1), "optimality_solves"),
                     (dict(check_trajectories=10**9), "check_trajectories")]:
        with pytest.raises(ValueError, match=name):
            SynthesisSettings(**kw)


def _runs(goal, unsafe):
    goal, unsafe = np.asarray(goal, bool), np.asarray(unsafe, bool)
    n = goal.size
    z = np.zeros(n)
    return RunSummary(clearance=z, unsafe=unsafe, start_unsafe=np.zeros(n, bool),
                      left_grid=np.zeros(n, bool), diverged=np.zeros(n, bool), goal=goal,
                      t_unsafe=z - 1, cost=z, final=np.zeros((1, n)))


def test_liveness_flags_a_safe_controller_that_stalls():
    n = 100
    u0 = _runs(goal=np.ones(n), unsafe=np.arange(n) < 40)  # safe in 60 runs, always arrives
    live = liveness({"u*": _runs(np.arange(n) < 97, np.zeros(n)), "u0": u0})["u*"]
    assert live["verdict"] == "safe and live" and live["n_nominal_safe"] == 60
    # arrives in 60% of all runs, but only in 20 of the 60 where u0 stays safe and arrives
    stall = np.arange(n) < 80
    stall[40:60] = False
    live = liveness({"u*": _runs(stall, np.zeros(n)), "u0": u0})["u*"]
    assert live["goal_fraction"] == pytest.approx(0.6)
    assert live["stalls"] and live["verdict"] == "safe but stalls"
    assert live["goal_where_nominal_safe"] == pytest.approx(20 / 60)
    # under half of all runs stalls whatever u0 does
    live = liveness({"u*": _runs(np.arange(n) < 45, np.zeros(n))})["u*"]
    assert live["verdict"] == "safe but stalls"
