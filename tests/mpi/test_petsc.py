"""The PETSc backend against the serial code, on 1 or 2 ranks (``make test-mpi``).

Every rank computes the serial reference itself and compares it with the distributed
result; a failure on any rank fails the run.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from mpi_problems import chain4, planar, unicycle

from densafe.backends import petsc as bk
from densafe.density import stationary_density
from densafe.hjb import HJBSettings, LinearSolverSettings, solve_hjb
from densafe.hjb.improve import upwind_hamiltonian
from densafe.hjb.operator import forward_backward_differences, system_matrix
from densafe.policy import GridPolicy
from densafe.synthesis import synthesize

PROBLEMS = {"planar-2d": planar, "unicycle-3d-periodic": unicycle, "chain-4d-periodic": chain4}
LINEAR = HJBSettings(linear=LinearSolverSettings(rtol=1e-10))


def _comm():
    from mpi4py import MPI

    return MPI.COMM_WORLD


def _hjb_args(prob, grid, sigma=3.0):
    return dict(dynamics=prob.dynamics, cost=prob.cost, kappa=prob.kappa, u_lo=prob.u_lo,
                u_hi=prob.u_hi, sigma=sigma, danger=prob.danger_mask(grid))


def test_layout_covers_the_grid_once():
    prob, grid = chain4()
    lay = bk.GridLayout(grid)
    assert lay.nranks == _comm().Get_size()
    owned = lay.comm.allgather(lay.owned)
    count = np.zeros(grid.shape, int)
    for o in owned:
        count[tuple(o)] += 1
    assert np.all(count == 1)
    assert lay.comm.allreduce(lay.size) == grid.size
    # the PETSc numbers are contiguous per rank, in rank order
    starts = lay.comm.allgather((lay.start, lay.size))
    assert [s for s, _ in starts] == list(np.cumsum([0] + [n for _, n in starts[:-1]]))


@pytest.mark.parametrize("name", PROBLEMS)
def test_matrix_and_differences_equal_serial(name):
    prob, grid = PROBLEMS[name]()
    lay = bk.GridLayout(grid)
    rng = np.random.default_rng(1)
    drift = rng.normal(size=(grid.ndim,) + grid.shape)
    v = rng.normal(size=grid.shape)
    A = lay.matrix(lay.local(drift, 1), 0.7)
    M = system_matrix(grid, drift, 0.7)
    y = lay.vec()
    A.mult(lay.vec(lay.local(v)), y)
    ref = lay.local((M @ v.ravel()).reshape(grid.shape)).ravel()
    np.testing.assert_allclose(y.getArray(), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    A.multTranspose(lay.vec(lay.local(v)), y)
    ref = lay.local((M.T @ v.ravel()).reshape(grid.shape)).ravel()
    np.testing.assert_allclose(y.getArray(), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    # same number of stored entries as the serial CSR, less its explicit zeros at edges
    assert lay.comm.allreduce(int(lay.system_csr(lay.local(drift, 1), 0.7)[1].size)) == M.nnz
    Dp, Dm = forward_backward_differences(grid, v)
    dp, dm = lay.differences(lay.local(v))
    np.testing.assert_allclose(dp, lay.local(Dp, 1), atol=1e-12)
    np.testing.assert_allclose(dm, lay.local(Dm, 1), atol=1e-12)


@pytest.mark.parametrize("name", PROBLEMS)
def test_solve_hjb_matches_serial(name):
    prob, grid = PROBLEMS[name]()
    kw = _hjb_args(prob, grid)
    ser = solve_hjb(grid, **kw, settings=LINEAR)
    par = bk.solve_hjb_petsc(grid, **kw, settings=LINEAR)
    assert par.converged and ser.converged, par.message
    assert par.improvement == ser.improvement
    scale = np.abs(ser.value).max()
    assert np.abs(par.value - ser.value).max() <= 1e-4 * scale
    # the policy: equal to 1e-4 of the input range except at near-ties of the upwind
    # Hamiltonian (it is not convex in u: at a decision boundary, e.g. left or right of an
    # obstacle, two minima can differ by 1e-10 and the solver's last digits pick one), and
    # at every node a minimizer of the serial Hamiltonian to solver precision
    span = float(np.max(prob.u_hi - prob.u_lo))
    off = np.abs(par.policy - ser.policy).max(axis=0) > 1e-4 * span
    assert off.mean() <= 0.005, off.sum()
    x = grid.points()
    Dp, Dm = forward_backward_differences(grid, ser.value)
    h_ser = upwind_hamiltonian(prob.cost(x, ser.policy), prob.dynamics(x, ser.policy), Dp, Dm)
    h_par = upwind_hamiltonian(prob.cost(x, par.policy), prob.dynamics(x, par.policy), Dp, Dm)
    assert np.abs(h_par - h_ser).max() <= 1e-7 * np.abs(h_ser).max()
    assert par.linear_residual <= 1e-9


@pytest.mark.parametrize("name", PROBLEMS)
@pytest.mark.parametrize("improvement", ["auto", "search"])
def test_improvement_step_is_the_serial_one_bit_for_bit(name, improvement):
    # the same V: each rank's improved inputs are the serial step's, exactly (the serial
    # kernels, on the ghosted box); unicycle is plain callables (probed-exact on "auto")
    from densafe.hjb.improve import (
        AffineQuadraticModel,
        CompactModel,
        GridWalk,
        hamiltonian_from_value,
        improve_compact,
        input_lattice,
        probe_affine_quadratic,
        refine_inputs,
        search_inputs,
    )

    prob, grid = PROBLEMS[name]()
    st = HJBSettings(improvement=improvement)
    V = np.random.default_rng(3).normal(size=grid.shape) * 5.0
    lay = bk.GridLayout(grid)
    pi = bk.PolicyIteration(lay, dynamics=prob.dynamics, cost=prob.cost, kappa=prob.kappa,
                            u_lo=prob.u_lo, u_hi=prob.u_hi, settings=st)
    lo, hi = np.asarray(prob.u_lo, float), np.asarray(prob.u_hi, float)
    x, walk = grid.points(), GridWalk.of(grid)
    if pi.improver.name == "typed-exact":
        model = AffineQuadraticModel.from_typed(x, prob.dynamics, prob.cost, lo, hi)
        ref = improve_compact(CompactModel.of(model), V, walk, lo, hi)
    elif pi.improver.name == "probed-exact":
        model = probe_affine_quadratic(x, prob.dynamics, prob.cost, lo, hi, rtol=st.probe_rtol,
                                       samples=st.probe_samples).model
        ref = improve_compact(CompactModel.of(model), V, walk, lo, hi)
    else:
        H = hamiltonian_from_value(x, prob.dynamics, prob.cost, V, walk)
        tol = 0.01 * float(np.min(grid.spacing / (grid.hi - grid.lo)))
        u = search_inputs(H, grid.shape, input_lattice(lo, hi, st.n_candidates), None)
        ref = refine_inputs(H, u, lo, hi, (hi - lo) / (st.n_candidates - 1), tol * (hi - lo),
                      1 if lo.size == 1 else 2)
    np.testing.assert_array_equal(pi.improve(lay.local(V), None), lay.local(ref, 1))
    # with the present policy as a candidate (m > 1 and the search use it)
    bshape = (-1,) + (1,) * grid.ndim
    cur = np.clip(np.random.default_rng(4).normal(size=ref.shape), lo.reshape(bshape),
                  hi.reshape(bshape))
    if pi.improver.name.endswith("exact"):
        ref = improve_compact(CompactModel.of(model), V, walk, lo, hi, cur)
    else:
        u = search_inputs(H, grid.shape, input_lattice(lo, hi, st.n_candidates), cur)
        ref = refine_inputs(H, u, lo, hi, (hi - lo) / (st.n_candidates - 1), tol * (hi - lo),
                      1 if lo.size == 1 else 2)
    np.testing.assert_array_equal(pi.improve(lay.local(V), lay.local(cur, 1)),
                                  lay.local(ref, 1))


def test_solve_hjb_gathers_to_root_only_when_asked():
    prob, grid = planar()
    par = bk.solve_hjb_petsc(grid, **_hjb_args(prob, grid), root=0)
    if _comm().Get_rank() == 0:
        assert par is not None and par.value.shape == grid.shape
    else:
        assert par is None


@pytest.mark.parametrize("preset", ["asm-ilu", "hypre", "gmres-bjacobi-ilu"])
def test_other_preconditioners_give_the_same_value(preset):
    prob, grid = unicycle()
    kw = _hjb_args(prob, grid)
    a = bk.solve_hjb_petsc(grid, **kw, settings=LINEAR)
    b = bk.solve_hjb_petsc(grid, **kw, settings=LINEAR, ksp=bk.KSPSettings.preset(preset))
    assert b.converged, b.message
    assert np.abs(a.value - b.value).max() <= 1e-6 * np.abs(a.value).max()


@pytest.mark.parametrize("name", PROBLEMS)
def test_adjoint_density_matches_serial(name):
    prob, grid = PROBLEMS[name]()
    sol = solve_hjb(grid, **_hjb_args(prob, grid))
    ser = stationary_density(grid, prob.dynamics, GridPolicy(grid, sol.policy), prob.supply,
                             prob.kappa, method="adjoint", solver="direct")
    lay = bk.GridLayout(grid)
    drift = np.asarray(prob.dynamics(lay.points(), lay.local(sol.policy, 1)), dtype=float)
    rho, info = bk.density_adjoint_petsc(lay, drift, prob.kappa, lay.local(
        prob.supply.on_grid(grid)))
    ref = lay.local(ser.density)
    assert np.abs(rho - ref).max() <= 1e-6 * np.abs(ser.density).max()
    assert info["mass_check"].passed, info["mass_check"].message
    # the mass identity kappa sum(rho) = sum(phi), exactly on the grid (MATH.md)
    assert abs(info["mass_residual"]) < 1e-8


def test_kde_split_over_ranks_equals_serial():
    prob, grid = unicycle()
    sol = solve_hjb(grid, **_hjb_args(prob, grid))
    pol = GridPolicy(grid, sol.policy)
    opts = dict(n_trajectories=300, t_s=0.05, rng=7, danger=prob.danger)
    ser = stationary_density(grid, prob.dynamics, pol, prob.supply, prob.kappa, method="kde",
                             **opts)
    par = bk.density_kde_petsc(bk.GridLayout(grid), grid, prob.dynamics, pol, prob.supply,
                               prob.kappa, **opts)
    np.testing.assert_allclose(par.info["bandwidth"], ser.info["bandwidth"], rtol=1e-13)
    assert np.abs(par.density - ser.density).max() <= 1e-10 * ser.density.max()
    assert par.n_danger_trajectories == ser.n_danger_trajectories
    assert par.mass_check.passed, par.mass_check.message


def _history(res, key):
    return np.array([h[key] for h in res.history], dtype=float)


@pytest.mark.parametrize("name", ["planar-2d", "unicycle-3d-periodic"])
def test_algorithm1_adjoint_history_matches_serial(name):
    prob, grid = PROBLEMS[name]()
    # the PETSc backend runs without the nominal region (the serial engine's alone)
    kw = dict(density="adjoint", max_iter=8, check_trajectories=200, nominal_region=False)
    ser = synthesize(prob, grid, progress=False, hjb_settings=LINEAR, **kw)
    par = bk.synthesize_petsc(prob, grid, hjb_settings=LINEAR, root=None, **kw)
    assert len(par.history) == len(ser.history)
    assert par.converged == ser.converged, (par.message, ser.message)
    for key in ("danger_fraction", "primal_cost", "dual_cost", "sigma_max", "step"):
        a, b = _history(par, key), _history(ser, key)
        assert np.allclose(a, b, rtol=1e-4, atol=1e-9 * np.nanmax(np.abs(b)), equal_nan=True), \
            (key, a, b)
    assert [h["danger_trajectories"] for h in par.history] == \
        [h["danger_trajectories"] for h in ser.history]
    assert np.abs(par.value - ser.value).max() <= 1e-4 * np.abs(ser.value).max()
    # Lemma 2 on the grid: <phi, V> = <rho, C_u> + <rho, penalty> at every iteration
    for h in par.history:
        assert h["primal_cost"] == pytest.approx(h["dual_cost"] + h["penalty_cost"], rel=1e-6)


def test_algorithm1_kde_history_matches_serial():
    prob, grid = planar()
    kw = dict(density="kde", max_iter=4, nominal_region=False,
              density_options=dict(n_trajectories=400, t_s=0.05))
    ser = synthesize(prob, grid, progress=False, hjb_settings=LINEAR, **kw)
    par = bk.synthesize_petsc(prob, grid, hjb_settings=LINEAR, **kw)
    assert len(par.history) == len(ser.history)
    a, b = _history(par, "danger_fraction"), _history(ser, "danger_fraction")
    assert np.allclose(a, b, rtol=1e-4, atol=1e-12), (a, b)
    assert [h["danger_trajectories"] for h in par.history] == \
        [h["danger_trajectories"] for h in ser.history]
    if _comm().Get_rank() == 0:
        assert np.abs(par.density - ser.density).max() <= 1e-4 * ser.density.max()
    else:
        assert par.density.size == 0


def test_bad_input_is_refused_before_work():
    prob, grid = planar()
    with pytest.raises(ValueError, match="characteristics"):
        bk.synthesize_petsc(prob, grid, density="characteristics")
    with pytest.raises(TypeError, match="unexpected keyword"):
        bk.synthesize_petsc(prob, grid, max_iters=3)
    with pytest.raises(ValueError, match="`name`"):
        bk.KSPSettings.preset("lu-of-course")
    with pytest.raises(ValueError, match="asm_overlap"):
        bk.KSPSettings(asm_overlap=-1)
    with pytest.raises(TypeError, match="`ksp`"):
        bk.solve_hjb_petsc(grid, **_hjb_args(prob, grid), ksp="bcgs")
    with pytest.raises(TypeError, match="`grid`"):
        bk.GridLayout("grid")


def test_missing_petsc4py_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "petsc4py", None)
    with pytest.raises(ImportError, match=r"densafe\[mpi\].*make test-mpi"):
        bk.import_petsc()


def test_cli_run_backend_petsc_writes_the_serial_result(tmp_path_factory):
    """`densafe run SCENARIO --backend petsc` under mpiexec: rank 0 verifies and writes."""
    from mpi4py import MPI

    from densafe.app import run
    from densafe.io import read_result_file
    from densafe.scenario import load_scenario
    from densafe.synthesis import synthesize

    comm = MPI.COMM_WORLD
    out = comm.bcast(str(tmp_path_factory.mktemp("run")) if comm.rank == 0 else None, root=0)
    sets = ["grid.shape=[31,21]", "density.bandwidth=[0.3,0.3]", "density.n_trajectories=300",
            "verify.samples=200"]
    code = run("examples/planar.toml", out, overrides=sets, progress=False, figures=False,
               backend="petsc")
    assert code == 0
    if comm.rank == 0:
        sc = load_scenario("examples/planar.toml", sets)
        serial = synthesize(sc.problem(), sc.grid(), sc.synthesis,
                            density_options=sc.density_options(), progress=False,
                            nominal_region=False)  # as the PETSc backend runs
        _, _, grid, policy = read_result_file(out)
        assert grid == sc.grid()
        span = float(sc.problem().u_hi[0] - sc.problem().u_lo[0])
        close = np.abs(policy - serial.policy) <= 1e-4 * span
        assert close.mean() >= 0.995
    comm.Barrier()
