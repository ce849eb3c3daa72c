"""Shipped systems (dubins, acc) against their formulas; the loader; the import graph."""

import ast
import math
import pathlib

import numpy as np
import pytest

from densafe.systems import SHIPPED_SYSTEMS, acc, dubins, load_system

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "densafe"


def test_dubins_nominal_and_danger():
    p = dubins.Params(heading_gain=2.0, goal=(2.0, 0.0),
                      obstacles=[{"center": [0.0, 0.0], "radius": 0.5},
                                 {"center": [1.0, 1.0], "radius": 0.25}])
    x = np.array([[0.0, -2.0, 2.0, 1.0], [-1.0, 0.0, 1.0, 1.1], [0.0, 3.0, -3.0, 0.0]])
    u = dubins.u0(p)(x)[0]
    brute = []
    for px, py, h in x.T:
        e = math.atan2(0.0 - py, 2.0 - px) - h
        e = (e + math.pi) % (2 * math.pi) - math.pi
        brute.append(min(max(2.0 * e, -1.5), 1.5))
    np.testing.assert_allclose(u, brute, atol=1e-12)
    d = dubins.distance(p)(x)
    np.testing.assert_allclose(d, [0.5, 1.5, min(math.hypot(2, 1) - 0.5, 1 - 0.25),
                                   min(math.hypot(1, 1.1) - 0.5, 0.1 - 0.25)])
    np.testing.assert_array_equal(dubins.danger(p)(x), d < 0)
    np.testing.assert_array_equal(dubins.goal(p)(np.array([[1.9, 2.5], [0.1, 0.0], [0, 0]])),
                                  [True, False])
    prob = dubins.problem(p)
    f = prob.dynamics(x, np.full((1, 4), 0.7))
    np.testing.assert_allclose(f, [np.cos(x[2]), np.sin(x[2]), np.full(4, 0.7)])
    for bad in ({"speed": 0.0}, {"goal": [1.0]}, {"obstacles": []},
                {"obstacles": [{"center": [0, 0], "radius": 1, "colour": 2}]}):
        with pytest.raises(ValueError):
            dubins.Params(**bad)


def test_acc_model_matches_the_paper_form():
    p = acc.Params()
    prob = acc.problem(p)
    assert prob.u_lo[0] == -p.c_d and prob.u_hi[0] == p.c_a  # force / (m g)
    v, z = np.array([10.0, 20.0, 30.0]), np.array([50.0, 20.0, 40.0])
    x = np.stack([v, z])
    F = np.array([1000.0, -2000.0, 0.0])
    f = prob.dynamics(x, (F / (p.mass * p.g))[None])
    Fr = p.f0 + p.f1 * v + p.f2 * v**2
    np.testing.assert_allclose(f, [(F - Fr) / p.mass, p.v_lead - v], rtol=1e-12)
    u0 = acc.u0(p)(x)[0]
    F0 = Fr - p.mass * p.cruise_gain * (v - p.v_des)
    np.testing.assert_allclose(u0, np.clip(F0 / (p.mass * p.g), -p.c_d, p.c_a))
    np.testing.assert_array_equal(acc.danger(p)(x), z < p.headway * v)
    np.testing.assert_allclose(acc.distance(p)(x), z - p.headway * v)
    # the compiled parts agree with the vectorized ones
    c = acc.compiled(p)
    out, uo = np.empty(2), np.empty(1)
    for k in range(3):
        c.rhs(x[:, k].copy(), np.array([F[k] / (p.mass * p.g)]), c.p, out)
        np.testing.assert_allclose(out, f[:, k], rtol=1e-12)
        c.nominal(x[:, k].copy(), c.p, uo)
        assert uo[0] == pytest.approx(u0[k])
        assert c.distance(x[:, k].copy(), c.p) == pytest.approx(z[k] - p.headway * v[k])


def test_loader():
    for name in SHIPPED_SYSTEMS:
        s = load_system(name=name)
        assert s.name == name and s.params() is not None
    with pytest.raises(ValueError, match="system.name"):
        load_system(name="unicycle")
    with pytest.raises(ValueError, match="exactly one"):
        load_system()
    with pytest.raises(ValueError, match="system.params.nope"):
        load_system(name="acc").params({"nope": 1})
    with pytest.raises(ValueError, match="mass"):
        load_system(name="acc").params({"mass": -1.0})


def _imports(path: pathlib.Path) -> set[str]:
    mod = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    if mod.endswith(".__init__"):
        mod = mod[: -len(".__init__")]
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("densafe")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.rsplit(".", node.level - 1)[0] if node.level > 1 else pkg
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            if name.startswith("densafe"):
                out.add(name)
                for a in node.names:  # `from densafe import plots` imports a module
                    if (PKG.parent / (name.replace(".", "/") + f"/{a.name}.py")).exists():
                        out.add(f"{name}.{a.name}")
    return out


def _graph() -> dict[str, set[str]]:
    g = {}
    for p in PKG.rglob("*.py"):
        mod = ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        g[mod] = {m for m in _imports(p) if m != mod}
    return g


def test_no_import_circles():
    """Every import, lazy ones included, read from the source: the graph has no cycle."""
    g = _graph()

    def parents(m):  # importing a.b.c runs a/__init__ and a/b/__init__ first
        parts = m.split(".")
        return {".".join(parts[:k]) for k in range(1, len(parts))}

    edges = {m: {t for t in ts if t in g} for m, ts in g.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(edges[m]):
            if t == "densafe" or t in parents(m):
                continue  # a package's own __init__ re-exports its children
            if state.get(t) == 1:
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_library_never_imports_the_app_layer():
    app_layer = {"densafe.cli", "densafe.app", "densafe.rundir", "densafe.report",
                 "densafe.figures", "densafe.toy", "densafe.plots", "densafe.__main__"}
    for mod, targets in _graph().items():
        if mod in app_layer:
            continue
        assert not (targets & app_layer), f"{mod} imports {targets & app_layer}"


def test_segway_name_only_in_its_own_files():
    """The generic layer and the other systems never name the Segway (the CLI's
    `densafe segway` alias is the one exception the issue asks for)."""
    generic = [PKG / f for f in ("app.py", "rundir.py", "report.py", "figures.py", "toy.py",
                                 "scenario.py", "verify.py", "plots.py",
                                 "systems/__init__.py", "systems/dubins.py", "systems/acc.py",
                                 "scenarios/dubins.toml",
                                 "scenarios/acc.toml")]
    for p in generic:
        assert "segway" not in p.read_text().lower(), f"{p.relative_to(ROOT)} names the Segway"


def test_hjb_modules_import_downwards():
    """Inside the primal, each module imports only the layers below it (the linear
    algebra: the sweeps, the stencil system, multigrid on it, the solvers using both)."""
    layers = ["densafe.hjb._sweeps", "densafe.hjb.operator", "densafe.hjb.stencil",
              "densafe.hjb.multigrid",
              "densafe.hjb.linsolve", "densafe.hjb.compact", "densafe.hjb.improve",
              "densafe.hjb.solver", "densafe.hjb.sl_kernel", "densafe.hjb.semilagrangian"]
    g = _graph()
    for mod in layers:
        assert mod in g, f"{mod} is missing"
        hjb = {t for t in g[mod] if t.startswith("densafe.hjb.")}
        above = set(layers[layers.index(mod) + 1:])
        assert not (hjb & above), f"{mod} imports {hjb & above}, a layer above it"
