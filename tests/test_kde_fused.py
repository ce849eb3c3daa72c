"""The KDE fused into the compiled rollout kernel (``density_kde(danger_distance=...)``)
against the unfused path (rollout, then ``kde_scatter`` and the numpy danger test): the
same density and outflow to rounding, the same danger counts, times and starts, the same
cost and outside masses to rounding, the same refusal of a coarse ``t_s``; the result does
not depend on the thread count."""

import importlib

import numba
import numpy as np
import pytest
from pendulum_case import GRID, TABLE, F, P, rhs, slab, x0_of

from densafe.density import density_kde
from densafe.grid import Grid
from densafe.policy import GridPolicy
from densafe.supply import Gaussian

K = importlib.import_module("densafe.density.kde")
R = importlib.import_module("densafe.density.rollout")


@numba.njit(cache=True)
def slab_distance(x, p):
    """Signed distance to :func:`slab` (negative exactly where it is true)."""
    if x[1] > 1.1 and x[1] < 1.15:
        return -min(x[1] - 1.1, 1.15 - x[1])
    return max(1.1 - x[1], x[1] - 1.15)


def cost(x, u):
    return x[0] ** 2 + 0.1 * u[0] ** 2


def _pair(grid, **kw):
    pol = GridPolicy(grid, TABLE if grid is GRID else kw.pop("table"))
    sup = Gaussian([0.5, 0.0], 0.3)
    common = dict(danger=slab, compiled=(rhs, P), running_cost=cost, **kw)
    old = density_kde(grid, F, pol, sup, 1.0, **common)
    new = density_kde(grid, F, pol, sup, 1.0, danger_distance=slab_distance, **common)
    return old, new


def _same(old, new):
    assert old.info["fused"] == 0 and new.info["fused"] > 0
    scale = np.abs(old.density).max()
    np.testing.assert_allclose(new.density, old.density, rtol=1e-12, atol=1e-12 * scale)
    assert abs(new.info["outflow"] - old.info["outflow"]) <= 1e-12 * new.total_mass
    assert new.n_danger_trajectories == old.n_danger_trajectories
    assert new.info["danger_trajectories"] == old.info["danger_trajectories"]
    assert new.info["danger_starts"] == old.info["danger_starts"]
    assert new.info["cost"] == pytest.approx(old.info["cost"], rel=1e-12)
    assert len(new.info["outside"]) == len(old.info["outside"])
    for a, b in zip(old.info["outside"], new.info["outside"], strict=True):
        assert (a["axis"], a["side"], a["farthest"]) == (b["axis"], b["side"], b["farthest"])
        assert b["mass"] == pytest.approx(a["mass"], rel=1e-12)
    assert new.mass_check.passed and old.mass_check.passed


@pytest.mark.parametrize("substeps", [1, 3])
def test_fused_kde_equals_the_unfused_kde_on_a_periodic_grid(substeps):
    # several chunks (max_chunk_bytes), trajectories through the thin slab between samples
    x0 = x0_of(700, 5)
    old, new = _pair(GRID, x0=x0, t_s=0.02, n_steps=150, substeps=substeps,
                     bandwidth=[0.4, 0.45], max_chunk_bytes=2e5)
    assert old.n_danger_trajectories > 0
    _same(old, new)


def test_fused_kde_equals_the_unfused_kde_with_mass_leaving_a_bounded_box():
    # a small box: samples leave it on both bounded sides (outflow and outside masses)
    g = Grid([-np.pi, -1.2], [np.pi, 1.2], (30, 21), periodic=[True, False])
    table = (np.sin(g.points()[0]) * 0.8 - 0.5 * np.tanh(g.points()[1]))[None]
    old, new = _pair(g, table=table, x0=x0_of(300, 2), t_s=0.01, n_steps=200,
                     bandwidth=[0.3, 0.2])
    sides = {(o["axis"], o["side"]) for o in old.info["outside"]}
    assert sides == {(1, "lo"), (1, "hi")} and old.info["outflow"] > 0
    _same(old, new)


def test_fused_kde_refuses_a_coarse_sampling_interval_like_the_unfused_one():
    kw = dict(x0=x0_of(100, 1), t_s=0.3, n_steps=20, bandwidth=[0.3, 0.35])
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    for extra in ({}, {"danger_distance": slab_distance}):
        with pytest.raises(ValueError, match="`t_s` = 0.3 is too coarse") as err:
            density_kde(GRID, F, pol, sup, 1.0, danger=slab, compiled=(rhs, P), **kw, **extra)
        assert "trajectory" in str(err.value) and "t_s <=" in str(err.value)


@pytest.mark.parametrize("threads", [False, True])
def test_fused_kde_is_the_same_bit_for_bit_at_any_thread_count(threads, monkeypatch):
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    kw = dict(x0=x0_of(600, 9), t_s=0.02, n_steps=80, bandwidth=0.4, danger=slab,
              compiled=(rhs, P), danger_distance=slab_distance, running_cost=cost)
    monkeypatch.setattr(R, "PARALLEL", False)
    ref = density_kde(GRID, F, pol, sup, 1.0, **kw)
    monkeypatch.setattr(R, "PARALLEL", threads)
    r = density_kde(GRID, F, pol, sup, 1.0, **kw)
    assert np.array_equal(r.density, ref.density)
    assert r.info["outflow"] == ref.info["outflow"] and r.info["cost"] == ref.info["cost"]
    assert r.info["danger_trajectories"] == ref.info["danger_trajectories"]


def test_deposit_is_kde_scatter_for_one_sample():
    g = Grid([-1.0, 0.0, -2.0], [1.0, 1.0, 2.0], (9, 7, 11), periodic=[False, False, True])
    rng = np.random.default_rng(3)
    h = np.array([0.4, 0.3, 0.9])
    lo, dx, shape, strides, per = g.kernel_constants()
    L = K.support_length(h, dx)
    for _ in range(20):
        x = rng.uniform([-1.3, -0.2, -5.0], [1.3, 1.2, 5.0])
        w = float(rng.uniform(0.1, 2.0))
        ref = np.zeros(g.shape)
        out_ref = K.kde_scatter(g, x[:, None], np.array([w]), h, out=ref)
        got = np.zeros(g.size)
        out = _deposit_one(x, w, lo, dx, shape, strides, per, h, got, L)
        assert np.array_equal(got.reshape(g.shape), ref) and out == out_ref


@numba.njit
def _deposit_one(x, w, lo, dx, shape, strides, per, h, out, L):
    n = x.shape[0]  # as the fused rollout calls it: one sample, the whole grid
    return K.deposit(x.reshape((n, 1)), np.full(1, w), 0, 1, lo, dx, shape, strides, per, h,
                     True, out, 0, shape[0], np.empty(0), np.zeros((n, L)),
                     np.zeros((n, L), np.int64), np.zeros(n, np.int64),
                     np.zeros(max(n - 2, 0) + 1, np.int64), np.empty(max(n - 2, 0) + 1),
                     np.empty(max(n - 2, 0) + 1, np.int64))


def test_danger_distance_is_checked():
    pol = GridPolicy(GRID, TABLE)
    sup = Gaussian([0.5, 0.0], 0.3)
    with pytest.raises(TypeError, match="danger_distance"):
        density_kde(GRID, F, pol, sup, 1.0, x0=x0_of(10), n_steps=5,
                    danger_distance=slab_distance, compiled=(rhs, P))
    with pytest.raises(TypeError, match="danger_distance"):
        density_kde(GRID, F, pol, sup, 1.0, x0=x0_of(10), n_steps=5, danger=slab,
                    danger_distance=lambda x, p: 1.0, compiled=(rhs, P))


def test_fused_chunks_after_a_held_pilot_equal_the_unfused_kde():
    # no bandwidth: the pilot (1024 trajectories) is held and scattered unfused, the rest
    # runs fused onto the same field
    old, new = _pair(GRID, x0=x0_of(1300, 4), t_s=0.02, n_steps=40, max_chunk_bytes=4e6)
    assert new.info["streaming"].startswith("held pilot")
    _same(old, new)


@pytest.mark.parametrize("margin", [0.0, 0.04])
def test_algorithm_1_fuses_the_danger_test_only_where_it_is_distance_below_zero(margin):
    """With a grid margin the Segway's danger set reaches beyond ``distance < 0`` (the
    problem then has no distance), so the compiled distance must not stand in for it."""
    from densafe.engine import KdeMethod
    from densafe.systems import segway

    par = segway.Params(margin=margin)
    prob = segway.problem(par)
    grid = Grid([-2.1, -0.6, -0.4, -1.5], [2.1, 2.0, 0.4, 1.5], (13, 6, 8, 6))
    m = KdeMethod({"bandwidth_cells": 1.5, "t_s": 0.01, "compiled": segway.compiled(par)})
    m.prepare(prob, grid, seed=0)
    assert ("danger_distance" in m.options) == (margin == 0.0)
    assert (prob.distance is None) == (margin > 0.0)
