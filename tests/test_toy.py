import numpy as np
import pytest

from densafe.app import run_toy
from densafe.systems.toy import KAPPA_TOY


def test_toy_small(tmp_path):
    r = run_toy(tmp_path, samples=4000, seed=1, grid_n=81, progress=False)
    with np.load(tmp_path / "toy.npz") as z:
        assert set(z.files) == {"axis_0", "axis_1", "rho_kde", "rho_ode", "rho_adjoint"}
        assert z["rho_kde"].shape == (81, 81)
        np.testing.assert_allclose(z["axis_0"], np.linspace(-4, 4, 81))
        np.testing.assert_array_equal(z["rho_ode"], r.rho_ode)
    assert (tmp_path / "toy.png").stat().st_size > 10_000
    expected = 1.0 / KAPPA_TOY
    for res in r.results.values():
        assert res.total_mass == pytest.approx(expected, rel=0.01)
    l1, _ = r.differences[("kde", "characteristics")]
    assert l1 < 0.08
    # the density peaks on the spiral just past the supply mean (-2, 2), near (-1.5, 2.4)
    i, j = np.unravel_index(np.argmax(r.rho_ode), r.rho_ode.shape)
    assert np.hypot(r.grid.axes[0][i] + 1.5, r.grid.axes[1][j] - 2.4) < 1.0
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.slow
def test_toy_defaults_meet_targets(tmp_path):
    r = run_toy(tmp_path, progress=False)
    assert r.differences[("kde", "characteristics")][0] <= 0.03
    for res in r.results.values():
        assert abs(res.mass_error) <= 0.01
    assert r.seconds <= 30
