"""The disk cache of the kernels that take compiled functions as arguments (densafe._jitcache)."""

import json
import subprocess
import sys
import textwrap

import numba
import numpy as np

from densafe._jitcache import _stable, cached

_CHILD = textwrap.dedent("""
    import json, sys
    import numpy as np
    from densafe import Grid, GridPolicy
    from densafe.density.rollout import closed_loop, rollout
    from densafe.systems import segway
    import densafe.verify as V

    par = segway.Params()
    prob, comp = segway.problem(par), segway.compiled(par)
    g = Grid([-2.1, -0.6, -0.4, -1.5], [2.1, 2.0, 0.4, 1.5], (9, 6, 7, 5))
    pol = GridPolicy(g, np.clip(segway.u0(par)(g.points().reshape(4, -1)), -40, 40)
                     .reshape((1,) + g.shape))
    x0 = prob.supply.sample(40, np.random.default_rng(1))
    r = rollout(closed_loop(prob.dynamics, pol, compiled=comp), x0, t_s=0.01, n_steps=20,
                engine="compiled")
    s = V.simulate(prob, pol, x0, dt=1e-3, horizon=0.05, grid=g, compiled=comp,
                   engine="compiled")
    R = sys.modules["densafe.density.rollout"]
    stats = {}
    for name, k in [("rollout", R._KERNELS[(4, False)]), ("verify", V._MC_KERNELS[(4, True)])]:
        stats[name] = [sum(k.stats.cache_hits.values()), sum(k.stats.cache_misses.values())]
    json.dump({"stats": stats, "x": r.states.ravel().tolist(), "final": s.final.ravel().tolist(),
               "cost": s.cost.tolist()}, sys.stdout)
""")


def _child() -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                         check=True, timeout=600)
    return json.loads(out.stdout)


def test_a_new_process_loads_the_kernels_and_gets_the_same_bits():
    """The kernels called with a system's compiled rhs (a dispatcher argument) are found
    on disk by the next process (numba's own key, the dispatcher object, never matched),
    and run the same machine code: the states are bit-equal."""
    first = _child()
    second = _child()
    for name in ("rollout", "verify"):
        hits, misses = second["stats"][name]
        assert hits >= 1 and misses == 0, (name, second["stats"])
    assert first["x"] == second["x"] and first["final"] == second["final"]
    assert first["cost"] == second["cost"]


def test_the_key_names_the_function_not_the_object():
    @numba.njit
    def f(x):
        return x + 1.0

    @numba.njit
    def g(x):
        return x + 2.0

    tf, tg = numba.typeof(f), numba.typeof(g)
    assert _stable(tf) == _stable(numba.typeof(f)) and _stable(tf) != _stable(tg)
    assert _stable(tf)[2].endswith(".f") and _stable(numba.float64) == numba.float64

    @numba.njit
    def call(h, x):
        return h(x)

    k = cached(call)
    assert k(f, 1.0) == 2.0 and k(g, 1.0) == 3.0  # one overload per function, each its own
    assert np.isfinite(k(f, 0.5))


_FACTORY = textwrap.dedent("""
    import sys
    import numba
    from densafe._jitcache import cached

    def make(c):
        @numba.njit
        def f(x):
            return x + c
        return f

    @numba.njit
    def call(h, x):
        return h(x)

    kernel = cached(call)
    print(kernel(make(float(sys.argv[1])), 0.0))
""")


def test_a_closure_over_other_values_is_not_served_the_cached_code(tmp_path):
    """A factory's closures share bytecode and file; numba freezes the captured value into
    the machine code, so the key must carry it: the second process, with another value,
    must compute with its own (the first run's code would return 1.0)."""
    mod = tmp_path / "factory.py"
    mod.write_text(_FACTORY)
    env_cache = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    import os

    env = dict(os.environ) | env_cache
    outs = [subprocess.run([sys.executable, str(mod), c], capture_output=True, text=True,
                           check=True, timeout=300, env=env).stdout.strip()
            for c in ("1.0", "2.0", "1.0")]
    assert outs == ["1.0", "2.0", "1.0"]


def test_constants_that_cannot_be_named_turn_the_cache_off():
    from densafe._jitcache import _nameable, _Uncacheable

    def make(c):
        @numba.njit
        def f(x):
            return x + c
        return f

    f1, f2, f1b = make(1.0), make(2.0), make(1.0)  # the types hold weak references
    assert _stable(numba.typeof(f1)) != _stable(numba.typeof(f2))
    assert _stable(numba.typeof(f1)) == _stable(numba.typeof(f1b))
    arr = np.arange(3.0)

    @numba.njit
    def g(x):
        return x + arr[0]

    assert _stable(numba.typeof(g))[-1]  # the array global is part of the key

    class Box:
        pass

    fb = make(Box())
    try:
        _stable(numba.typeof(fb))
    except _Uncacheable:
        pass
    else:  # pragma: no cover - numba may refuse such a closure first
        raise AssertionError("an object in a closure must not be keyed")
    assert _nameable((numba.float64,))
