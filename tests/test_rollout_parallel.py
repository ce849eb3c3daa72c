"""The compiled rollout engine on threads equals the serial engine bit for bit, whatever
the thread count, errors included."""

import importlib

import numba
import numpy as np
import pytest
from pendulum_case import GRID, TABLE, F, P, rhs, slab, x0_of

from densafe.density import RolloutError, closed_loop, rollout
from densafe.grid import Grid
from densafe.policy import GridPolicy

R = importlib.import_module("densafe.density.rollout")  # the module (the package exports
# the function `rollout` under the same name)


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_parallel_rollout_equals_the_serial_rollout_bit_for_bit(method, monkeypatch, threads):
    f = closed_loop(F, GridPolicy(GRID, TABLE), compiled=(rhs, P))
    N = 5 * R.TASK_TRAJECTORIES + 5  # up to five threads, ranges of unequal length
    x0 = x0_of(N)
    kw = dict(t_s=0.05, n_steps=70, substeps=3, method=method, record_every=4,
              wrap=GRID.wrap, engine="compiled")
    monkeypatch.setattr(R, "PARALLEL", None)
    threads(1)
    ref = rollout(f, x0, **kw)
    ref_d = rollout(f, x0, danger=slab, **kw)  # the danger test's blocked path
    assert ref_d.entered_danger.any() and not ref_d.entered_danger.all()
    gen = rollout(f, x0, **{**kw, "engine": "generic"})
    np.testing.assert_array_equal(ref.states, gen.states)
    used = []
    real = R.run_tasks

    def spy(task, ntask, T):
        used.append(T)
        real(task, ntask, T)

    monkeypatch.setattr(R, "run_tasks", spy)
    for t in (2, 3, 5):
        threads(t)
        used.clear()
        r = rollout(f, x0, **kw)
        assert used and set(used) == {t}  # the kernel ran on that many threads
        np.testing.assert_array_equal(r.states, ref.states)
        rd = rollout(f, x0, danger=slab, **kw)
        np.testing.assert_array_equal(rd.states, ref_d.states)
        np.testing.assert_array_equal(rd.entered_danger, ref_d.entered_danger)
        np.testing.assert_array_equal(rd.first_danger_time, ref_d.first_danger_time)
    # the default follows the thread count; PARALLEL overrides it
    monkeypatch.setattr(R, "PARALLEL", None)
    threads(1)
    assert R._threads(N) == 1 and R._threads(10**6) == 1
    threads(4)
    assert R._threads(100) == 3 and R._threads(10**6) == 4  # 32 trajectories a thread at least
    monkeypatch.setattr(R, "PARALLEL", True)
    threads(1)
    assert R._threads(N) == 2
    np.testing.assert_array_equal(rollout(f, x0, **kw).states, ref.states)


@numba.njit(cache=True)
def drift(x, u, p, out):
    out[0] = x[1]  # x1 moves at the constant speed x2
    out[1] = 0.0


def _drift_F(x, u):
    return np.stack([x[1], np.zeros_like(x[1])])


@pytest.mark.parametrize("parallel", [False, True])
def test_parallel_rollout_reports_the_errors_of_the_serial_one(parallel, monkeypatch):
    """Several trajectories fail in one block: the serial loop meets the lowest index first,
    so the message names it even when a later trajectory failed earlier in time."""
    monkeypatch.setattr(R, "PARALLEL", parallel)
    g = Grid([-1.0, -2.0], [1.0, 2.0], (5, 9))
    N = 100
    x0 = np.zeros((2, N))
    x0[:, 10] = [0.9, 0.1]  # leaves the box at t = 1.0 (step 10)
    x0[:, 70] = [0.9, 1.0]  # leaves at t = 0.1 (step 1)
    pr = GridPolicy(g, np.zeros((1, 5, 9)), outside="raise")
    with pytest.raises(ValueError, match="outside the grid") as ei:
        rollout(closed_loop(_drift_F, pr, compiled=(drift, P)), x0, t_s=0.1, n_steps=30)
    # trajectory 10's stage state (trajectory 70's would be [1.05 1.])
    assert "the state [1.005 0.1" in str(ei.value)
    monkeypatch.setattr(R, "PARALLEL", not parallel)
    with pytest.raises(ValueError, match="outside the grid") as ej:
        rollout(closed_loop(_drift_F, pr, compiled=(drift, P)), x0, t_s=0.1, n_steps=30)
    assert str(ei.value) == str(ej.value)

    @numba.njit(cache=True)
    def blow(x, u, p, out):
        out[0] = 0.0
        out[1] = x[1] * x[1] if x[0] > 0 else 0.0  # x2' = x2^2 blows up at t = 1 / x2(0)

    def Fb(x, u):
        return np.stack([np.zeros_like(x[0]), np.where(x[0] > 0, x[1] ** 2, 0.0)])

    pol = GridPolicy(GRID, TABLE)
    x0 = np.zeros((2, N))
    x0[0, [12, 50, 90]] = 1.0
    x0[1, [12, 50, 90]] = [0.5, 1.0, 1.0]  # 50 and 90 blow up first, at t = 1
    errs = []
    for eng, par in (("generic", False), ("compiled", parallel)):
        monkeypatch.setattr(R, "PARALLEL", par)
        with pytest.raises(RolloutError) as ek, np.errstate(all="ignore"):
            rollout(closed_loop(Fb, pol, compiled=(blow, P)), x0, t_s=0.01, n_steps=500,
                    engine=eng, index_offset=5)
        errs.append((ek.value.trajectory, ek.value.time))
    assert errs[0] == errs[1] and errs[0][0] == 55 and 0.95 < errs[0][1] < 1.05
