"""The threaded KDE scatter (axis-0 slabs on threads) equals the serial scatter bit for bit,
field and outflow, whatever the slabs and the thread count."""

import importlib

import numpy as np
import pytest

from densafe.density import kde_on_grid, kde_scatter
from densafe.grid import Grid

K = importlib.import_module("densafe.density.kde")


def _case(ndim, periodic0, seed=0, S=3000):
    rng = np.random.default_rng(seed)
    shape = (11, 7, 6, 5)[:ndim]
    g = Grid(-np.ones(ndim), np.ones(ndim), shape, periodic=[periodic0] + [False] * (ndim - 1))
    s = rng.uniform(-1.4, 1.4, (ndim, S))  # some outside the box, some across the seam
    w = rng.random(S)
    w[::17] = 0.0  # skipped samples
    h = g.spacing * rng.uniform(1.0, 2.4, ndim)
    return g, s, w, h


def _serial(g, s, w, h, normalize):
    lo, dx, shape, strides, per = g.kernel_constants()
    out = np.zeros(g.size)
    of = K._scatter(s, w, lo, dx, shape, strides, per, h, normalize, out, 0, int(shape[0]),
                    0, s.shape[1], K._NO_TERMS)
    return out, of


@pytest.mark.parametrize("ndim", [1, 2, 3, 4])
@pytest.mark.parametrize("periodic0", [False, True])
@pytest.mark.parametrize("normalize", [True, False])
def test_slab_scatter_equals_the_serial_scatter_bit_for_bit(ndim, periodic0, normalize):
    g, s, w, h = _case(ndim, periodic0, seed=ndim)
    ref, of_ref = _serial(g, s, w, h, normalize)
    lo, dx, shape, strides, per = g.kernel_constants()
    n0 = int(shape[0])
    for cuts in ([0, n0], [0, 5, n0], [0, 1, 2, 9, n0], list(range(n0 + 1))):
        for piece in (1 << 20, 7):  # one pass, and many passes of 7 samples
            out = np.zeros(g.size)
            of = K._scatter_slabs(s, w, lo, dx, shape, strides, per, h, normalize, out,
                                  np.array(cuts, dtype=np.int64), piece, 3)
            np.testing.assert_array_equal(out, ref)
            assert of == of_ref


@pytest.mark.parametrize("periodic0", [False, True])
def test_threaded_kde_scatter_equals_the_serial_one_at_any_thread_count(periodic0, monkeypatch,
                                                                        threads):
    g, s, w, h = _case(4, periodic0, seed=5, S=40000)
    threads(1)
    ref = np.full(g.shape, 0.25)  # added to, not overwritten
    of_ref = kde_scatter(g, s, w, h, out=ref)
    used = []
    real = K.run_tasks

    def spy(task, ntask, T):
        used.append((ntask, T))
        real(task, ntask, T)

    monkeypatch.setattr(K, "run_tasks", spy)
    for t in (2, 3, 5, 11):
        threads(t)
        assert K._threads(s.shape[1]) == t and K._threads(100) == 1
        out = np.full(g.shape, 0.25)
        used.clear()
        of = kde_scatter(g, s, w, h, out=out)
        assert used and all(T == t and 1 < ntask <= t for ntask, T in used)  # slabs, threads
        np.testing.assert_array_equal(out, ref)
        assert of == of_ref
        # the mass identity of the module docstring, to rounding
        assert (out - 0.25).sum() * g.cell_volume + of == pytest.approx(w.sum(), rel=1e-12)
    monkeypatch.setattr(K, "PARALLEL", True)
    rho = kde_on_grid(g, s, w, h)
    monkeypatch.setattr(K, "PARALLEL", False)
    np.testing.assert_array_equal(rho, kde_on_grid(g, s, w, h))


def test_slab_cuts_cover_the_rows_and_balance_the_samples():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0.3, 0.05, 90000), rng.uniform(-1, 1, 10000)])
    n0 = 41
    for nslab in (1, 2, 3, 8, 41, 100):
        cuts = K._slab_cuts(x, -1.0, 0.05, n0, False, nslab)
        assert cuts[0] == 0 and cuts[-1] == n0 and np.all(np.diff(cuts) > 0)
        assert len(cuts) - 1 <= min(nslab, n0)
    cuts = K._slab_cuts(x, -1.0, 0.05, n0, False, 2)
    rows = np.clip(np.rint((x + 1.0) / 0.05), 0, n0 - 1)
    share = np.mean(rows < cuts[1])
    assert 0.3 < share < 0.7  # about half each (by whole rows: 90% sit in three rows)
    # a periodic axis wraps the samples first
    c = K._slab_cuts(np.array([5.0, 5.1, -3.0]), 0.0, 1.0, 4, True, 2)
    assert c[0] == 0 and c[-1] == 4
