"""The dual at scale: fused rollout engines equal the generic one, the streamed KDE equals
the in-memory one, memory does not grow with the horizon, absurd sizes are refused."""

import time
import tracemalloc

import numba
import numpy as np
import pytest
from pendulum_case import GRID, TABLE, F, P, rhs, slab, x0_of

from densafe.density import (
    RolloutError,
    closed_loop,
    default_bandwidth,
    density_kde,
    kde_sample_weights,
    kde_scatter,
    rollout,
)
from densafe.grid import Grid
from densafe.policy import GridPolicy
from densafe.problem import ControlAffine
from densafe.supply import Gaussian


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_fused_engines_equal_the_generic_engine_bit_for_bit(method):
    pol = GridPolicy(GRID, TABLE)
    f = closed_loop(F, pol, compiled=(rhs, P))
    x0 = x0_of(37)
    kw = dict(t_s=0.05, n_steps=40, substeps=3, method=method, record_every=4, wrap=GRID.wrap,
              danger=slab)
    ref = rollout(f, x0, engine="generic", **kw)
    assert ref.entered_danger.any() and not ref.entered_danger.all()
    for eng in ("buffered", "compiled"):
        r = rollout(f, x0, engine=eng, **kw)
        assert r.engine == eng
        np.testing.assert_array_equal(r.states, ref.states)
        np.testing.assert_array_equal(r.entered_danger, ref.entered_danger)
        np.testing.assert_array_equal(r.first_danger_time, ref.first_danger_time)
    assert rollout(f, x0, **kw).engine == "compiled"  # auto picks it
    assert rollout(closed_loop(F, pol), x0, **kw).engine == "buffered"
    assert rollout(lambda x: F(x, pol(x)), x0, **kw).engine == "generic"


def test_compiled_engine_refusals_and_errors_match_the_generic_engine():
    pol = GridPolicy(GRID, TABLE)
    f = closed_loop(F, pol, compiled=(rhs, P))
    with pytest.raises(ValueError, match="engine"):
        rollout(closed_loop(F, pol), x0_of(3), t_s=0.1, n_steps=2, engine="compiled")
    with pytest.raises(ValueError, match="engine"):
        rollout(f, x0_of(3), t_s=0.1, n_steps=2, wrap=lambda x: x, engine="compiled")
    with pytest.raises(TypeError, match="compiled"):
        closed_loop(F, pol, compiled=(lambda x, u, p, o: None, P))

    @numba.njit(cache=True)
    def blow(x, u, p, out):
        out[0] = 0.0
        out[1] = x[1] * x[1] if x[0] > 0 else 0.0  # x2' = x2^2 blows up at t = 1 / x2(0)

    def Fb(x, u):
        return np.stack([np.zeros_like(x[0]), np.where(x[0] > 0, x[1] ** 2, 0.0)])

    x0 = np.array([[-1.0, 1.0, 1.0], [1.0, 0.5, 1.0]])
    errs = []
    for eng in ("generic", "compiled"):
        with pytest.raises(RolloutError) as ei, np.errstate(all="ignore"):
            rollout(closed_loop(Fb, pol, compiled=(blow, P)), x0, t_s=0.01, n_steps=500,
                    engine=eng, index_offset=5)
        errs.append((ei.value.trajectory, ei.value.time))
    assert errs[0] == errs[1] and errs[0][0] == 7 and 0.95 < errs[0][1] < 1.05
    # a state leaving the box under outside="raise" raises the policy's own error
    g = Grid([-1.0, -1.0], [1.0, 1.0], (5, 5))
    pr = GridPolicy(g, np.zeros((1, 5, 5)), outside="raise")
    fr = closed_loop(F, pr, compiled=(rhs, P))
    with pytest.raises(ValueError, match="outside the grid"):
        rollout(fr, np.array([[0.95], [0.9]]), t_s=0.1, n_steps=20)
    fn = closed_loop(F, pr.with_outside("nan"), compiled=(rhs, P))
    with pytest.raises(RolloutError, match="trajectory 0"):
        rollout(fn, np.array([[0.95], [0.9]]), t_s=0.1, n_steps=20)


def _in_memory_kde(f, x0, h, M, t_s, kappa, total, wrap):
    """The pre-streaming method: record every state, then scatter all samples at once."""
    ro = rollout(f, x0, t_s=t_s, n_steps=M, wrap=wrap, engine="generic")
    samples = np.ascontiguousarray(ro.states.transpose(1, 2, 0).reshape(GRID.ndim, -1))
    weights = np.outer(np.ones(x0.shape[1]), kde_sample_weights(kappa, t_s, M, total,
                                                                x0.shape[1])).ravel()
    if h is None:
        h = default_bandwidth(GRID, samples, weights)
    rho = np.zeros(GRID.shape)
    out = kde_scatter(GRID, samples, weights, h, out=rho)
    return rho, out, h


@pytest.mark.parametrize("bandwidth", [None, 0.4])
def test_streamed_kde_equals_the_in_memory_kde(bandwidth):
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    x0 = x0_of(300, 1)
    M, t_s, kappa = 150, 0.02, 1.0  # several blocks of 32 steps
    rho0, out0, h0 = _in_memory_kde(closed_loop(F, pol), x0, bandwidth, M, t_s, kappa,
                                    sup.total, GRID.wrap)
    # several chunks, each engine
    for compiled in (None, (rhs, P)):
        r = density_kde(GRID, F, pol, sup, kappa, x0=x0, t_s=t_s, n_steps=M,
                        bandwidth=bandwidth, compiled=compiled, max_chunk_bytes=2e5)
        assert r.info["chunk"] < 300 and r.info["block"] == 32
        assert r.info["engine"] == ("buffered" if compiled is None else "compiled")
        np.testing.assert_array_equal(r.info["bandwidth"], h0)
        np.testing.assert_allclose(r.density, rho0, rtol=1e-12, atol=1e-12 * rho0.max())
        assert r.info["outflow"] == pytest.approx(out0, rel=1e-9, abs=1e-15)
        assert r.mass_check.passed


def test_pilot_too_large_to_hold_uses_streamed_moments_for_the_bandwidth():
    """With few samples the sparsity guard of the bandwidth rule wins over the floor; the
    two-pass pilot gives the same bandwidth from streamed moments (to rounding)."""
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    x0 = x0_of(6, 2)
    M, t_s, kappa = 100, 0.02, 1.0
    rho0, _, h0 = _in_memory_kde(closed_loop(F, pol), x0, None, M, t_s, kappa, sup.total,
                                 GRID.wrap)
    assert np.any(h0 > 1.5 * GRID.spacing * 1.01)  # the guard, not the floor
    r = density_kde(GRID, F, pol, sup, kappa, x0=x0, t_s=t_s, n_steps=M,
                    max_chunk_bytes=1e4)
    assert r.info["streaming"].startswith("pilot simulated twice")
    np.testing.assert_allclose(r.info["bandwidth"], h0, rtol=1e-10)
    np.testing.assert_allclose(r.density, rho0, rtol=1e-8, atol=1e-8 * rho0.max())


def test_streamed_kde_counts_danger_like_the_rollout():
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    x0 = x0_of(200, 3)
    ro = rollout(closed_loop(F, pol), x0, t_s=0.02, n_steps=120, substeps=2, wrap=GRID.wrap,
                 danger=slab, engine="generic")
    r = density_kde(GRID, F, pol, sup, 1.0, x0=x0, t_s=0.02, n_steps=120, substeps=2,
                    bandwidth=0.4, danger=slab, compiled=(rhs, P), max_chunk_bytes=3e5)
    assert r.n_danger_trajectories == ro.n_danger > 0
    hit = np.flatnonzero(ro.entered_danger)[:10]
    assert r.info["danger_trajectories"] == [(int(i), float(ro.first_danger_time[i]))
                                             for i in hit]


def _peak(fn):
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def test_kde_and_rollout_memory_do_not_grow_with_the_horizon():
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    x0 = x0_of(2000, 4)
    f = closed_loop(F, pol, compiled=(rhs, P))
    peaks = {}
    for M in (100, 1600):
        peaks[M] = _peak(lambda M=M: density_kde(GRID, F, pol, sup, 0.1, x0=x0, t_s=0.01,
                                                  n_steps=M, bandwidth=0.4,
                                                  compiled=(rhs, P)))
    held = 8 * 2 * 2000 * 1601  # the samples of the long horizon, had they been held
    assert peaks[1600] < 1.2 * peaks[100] and peaks[1600] < held / 3
    rp = {M: _peak(lambda M=M: rollout(f, x0, t_s=0.01, n_steps=M, record_every=M))
          for M in (100, 1600)}
    assert rp[1600] < 1.2 * rp[100] and rp[1600] < 8 * 2 * 2000 * 1601 / 10


def test_absurd_sizes_are_refused_at_once_with_the_estimate():
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    t0 = time.perf_counter()
    with pytest.raises(MemoryError, match=r"`n_trajectories` = 1e\+09.*needs about"):
        density_kde(GRID, F, pol, sup, 1.0, n_trajectories=10**9, t_s=0.01)
    with pytest.raises(ValueError, match=r"`n_steps` = 1e\+09.*time steps"):
        density_kde(GRID, F, pol, sup, 1.0, n_trajectories=10, t_s=0.01, n_steps=10**9)
    with pytest.raises(ValueError, match=r"`t_s` = 1e-12.*time steps"):
        density_kde(GRID, F, pol, sup, 1.0, n_trajectories=10, t_s=1e-12)
    f = closed_loop(F, pol)
    with pytest.raises(ValueError, match=r"`n_steps` = 1000000000.*time steps"):
        rollout(f, x0_of(3), t_s=0.01, n_steps=10**9, record_every=10**9)
    with pytest.raises(MemoryError, match=r"rollout: recording 40000001 states.*needs about"):
        rollout(f, x0_of(1000), t_s=0.01, n_steps=4 * 10**7)
    assert time.perf_counter() - t0 < 2.0  # refused, not attempted


def test_compiled_rhs_must_be_callable_as_documented():
    @numba.njit(cache=True)
    def wrong(x, p):
        return x

    f = closed_loop(F, GridPolicy(GRID, TABLE), compiled=(wrong, P))
    with pytest.raises(TypeError, match="rhs"):
        rollout(f, x0_of(2), t_s=0.1, n_steps=2)


def test_control_affine_dynamics_take_the_buffered_engine():
    dyn = ControlAffine.linear([[0.0, 1.0], [-1.0, -0.3]], [[0.0], [1.0]])
    g = Grid([-2, -2], [2, 2], (9, 9))
    pol = GridPolicy(g, -(np.array([0.0, 0.7])[:, None, None] * g.points()).sum(axis=0)[None])
    x0 = x0_of(5)[:, :5] * 0.5
    r = rollout(closed_loop(dyn, pol), x0, t_s=0.05, n_steps=30)
    ref = rollout(closed_loop(dyn, pol), x0, t_s=0.05, n_steps=30, engine="generic")
    assert r.engine == "buffered"
    np.testing.assert_array_equal(r.states, ref.states)
