"""Monte Carlo verification: Clopper-Pearson, compiled loop vs the rollout engine."""

import json

import numpy as np
import pytest

from densafe.policy import GridPolicy
from densafe.scenario import load_scenario
from densafe.verify import clopper_pearson, simulate, verify


@pytest.fixture(scope="module")
def sc():
    return load_scenario()


def test_clopper_pearson_known_values():
    lo, hi = clopper_pearson(0, 10_000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.05 ** (1 / 10_000), rel=1e-10)
    assert hi == pytest.approx(2.9955e-4, rel=1e-3)
    lo, hi = clopper_pearson(5, 100, two_sided=True)  # standard table values
    assert lo == pytest.approx(0.01643, abs=2e-5) and hi == pytest.approx(0.11284, abs=2e-5)
    assert clopper_pearson(10, 10)[1] == 1.0
    assert clopper_pearson(10, 10)[0] == pytest.approx(0.05 ** (1 / 10))
    with pytest.raises(ValueError, match="`k`"):
        clopper_pearson(11, 10)


def test_compiled_matches_rollout_engine(sc):
    g = sc.grid()
    rng = np.random.default_rng(0)
    pol = GridPolicy(g, 30 * rng.standard_normal((1,) + g.shape))  # exercises clipping too
    x0 = sc.supply().sample(30, 1)
    a = simulate(sc, pol, x0, horizon=0.2, engine="compiled")
    b = simulate(sc, pol, x0, horizon=0.2, engine="rollout")
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    # a plain callable (not a GridPolicy) takes the rollout path and agrees too
    c = simulate(sc, lambda x: pol(x), x0, horizon=0.2)
    np.testing.assert_allclose(a, c, rtol=1e-9, atol=1e-12)
    u0 = sc.legacy_controller()
    a = simulate(sc, u0, x0, horizon=0.5, engine="compiled")
    b = simulate(sc, lambda x: u0(x), x0, horizon=0.5)
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert np.all(a[:, 2] == 0)  # u0 costs nothing


def test_verify_report(sc):
    g = sc.grid()
    grid_u0 = GridPolicy(g, sc.legacy_controller()(g.points()))
    rep = verify(sc, {"grid_u0": grid_u0}, samples=300, seed=1, horizon=10.0)
    d = rep.to_dict()
    json.dumps(d)
    r0 = rep["u0"]
    assert r0.n_runs == 300 and r0.frac_unsafe >= 0.5 and r0.n_tilt == 0
    assert r0.closest_approach < -0.02 and r0.mean_cost == 0.0
    assert r0.frac_reached == 1.0
    assert 0.5 <= r0.unsafe_upper95 <= 1.0
    rg = rep["grid_u0"]
    assert rg.frac_unsafe >= 0.5 and rg.mean_cost > 0  # interpolated u0 differs slightly


def test_verify_validation(sc):
    with pytest.raises(ValueError, match="dt"):
        verify(sc, sc.legacy_controller(), samples=10, dt=0.01)
    with pytest.raises(ValueError, match="samples"):
        verify(sc, sc.legacy_controller(), samples=0)
    with pytest.raises(TypeError, match="policy"):
        verify(sc, 3, samples=10)


@pytest.mark.slow
def test_verify_full_size_is_fast(sc):
    import time

    t = time.perf_counter()
    rep = verify(sc, {}, samples=10_000)
    assert time.perf_counter() - t < 60
    assert rep["u0"].frac_unsafe > 0.9
