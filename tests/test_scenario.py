"""Generic scenario files: shipped names, validation that names the key, base merge, --set."""

import json

import numpy as np
import pytest

from densafe.scenario import (
    list_scenarios,
    load_scenario,
    merge,
    parse_override,
    scenario_from_dict,
)


@pytest.mark.parametrize("name", ["segway", "dubins", "acc"])
def test_shipped_scenarios_load_and_round_trip(name, tmp_path):
    sc = load_scenario(name)
    doc = sc.to_dict()
    json.dumps(doc)
    assert set(doc) == {"system", "grid", "supply", "synthesis", "density", "verify"}
    assert doc["system"]["name"] == name and doc["system"]["kappa"] == sc.kappa
    # defaults are filled in: every field of every settings object is present
    assert {"tol", "eps", "step", "alpha", "max_iter", "seed"} <= set(doc["synthesis"])
    assert {"samples", "seed", "dt", "horizon", "chunk", "clip_input"} <= set(doc["verify"])
    again = scenario_from_dict(json.loads(json.dumps(doc)))
    assert again.to_dict() == doc
    p = tmp_path / "scenario.json"
    p.write_text(json.dumps(doc))
    assert load_scenario(p).to_dict() == doc
    prob = sc.problem()
    g = sc.grid()
    assert prob.kappa == sc.kappa and prob.supply.ndim == g.ndim
    assert 0 < prob.danger_mask(g).mean() < 0.5


def test_list():
    assert {"segway", "dubins", "acc"} <= set(list_scenarios())


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('base = "dubins"\n[colour]\nx = 1\n', "colour"),
        ('base = "dubins"\n[grid]\nspacing = 1\n', "grid.spacing"),
        ('base = "dubins"\n[system.params]\nwheels = 3\n', "system.params.wheels"),
        ('base = "dubins"\n[density]\nbandwith = [0.2, 0.2, 0.3]\n', "density.bandwith"),
        ('base = "dubins"\n[synthesis]\nstepsize = 3\n', "synthesis.stepsize"),
        ('base = "dubins"\n[synthesis]\nprimal = "lagrangian"\n', "synthesis.primal"),
        ('base = "dubins"\n[synthesis]\nprimal_cfl = 0\n', "synthesis.primal_cfl"),
        ('base = "dubins"\n[synthesis]\nprimal_cfl = "4"\n', "synthesis.primal_cfl"),
        ('base = "dubins"\n[verify]\nsamples = 0\n', "verify.samples"),
        ('base = "dubins"\n[system]\nkappa = -1\n', "system.kappa"),
        ('base = "dubins"\n[grid]\nshape = [10, 10]\n', "grid.shape"),
        ('base = "dubins"\n[grid]\nperiodic = [false, true]\n', "grid.periodic"),
        ('base = "dubins"\n[supply]\nmean = [-5.0, 0.0, 0.0]\n', "supply.mean"),
        ('base = "dubins"\n[supply]\ncov = [0.01, -0.01, 0.01]\n', "supply.cov"),
        ('base = "dubins"\n[grid]\nlo = [-1.0, -2.0, -3.14159]\n', "grid.lo"),
        ('base = "nosuch"\n', "nosuch"),
        ('base = "dubins"\n[system]\nname = "unicycle"\n', "system.name"),
        ('base = "segway"\n[system.params]\nobstacle_center = [-1.55, 0.94]\n',
         "obstacle_center"),
        ('base = "segway"\n[system.params]\nmodel = "newton"\n', "model"),
        ("this is = not toml [", "s.toml"),
    ],
)
def test_validation_names_the_key(tmp_path, text, needle):
    with pytest.raises(ValueError, match=needle.replace(".", r"\.").replace("[", r"\[")):
        load_scenario(_write(tmp_path, text))


def test_not_utf8_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes(b"[grid]\nlo = \xff\n")
    with pytest.raises(ValueError, match="bad.toml"):
        load_scenario(p)


def test_base_dubins_moves_obstacles_and_start(tmp_path):
    p = _write(tmp_path, """base = "dubins"
[[system.params.obstacles]]
center = [0.5, 0.3]
radius = 0.4
[[system.params.obstacles]]
center = [1.0, -0.8]
radius = 0.3
[supply]
mean = [-2.0, 0.5, 0.0]
lo = [-2.3, 0.2, -0.3]
hi = [-1.7, 0.8, 0.3]
""")
    sc = load_scenario(p)
    ref = load_scenario("dubins")
    d = sc.to_dict()
    assert d["system"]["params"]["obstacles"] == [
        {"center": [0.5, 0.3], "radius": 0.4}, {"center": [1.0, -0.8], "radius": 0.3}]
    assert d["supply"]["mean"] == [-2.0, 0.5, 0.0]
    # everything else is the base's
    assert d["grid"] == ref.to_dict()["grid"] and d["synthesis"] == ref.to_dict()["synthesis"]
    assert d["supply"]["cov"] == ref.to_dict()["supply"]["cov"]
    dist = sc.problem().distance
    np.testing.assert_allclose(dist(np.array([[0.5], [0.3], [0.0]])), [-0.4])


def test_base_acc_changes_v_lead_and_gap(tmp_path):
    p = _write(tmp_path, """base = "acc"
[system.params]
v_lead = 10.0
[supply]
mean = [20.0, 90.0]
lo = [18.0, 80.0]
hi = [22.0, 100.0]
""")
    d = load_scenario(p).to_dict()
    assert d["system"]["params"]["v_lead"] == 10.0
    assert d["system"]["params"]["mass"] == 1650.0
    assert d["supply"]["lo"] == [18.0, 80.0]


def test_overrides():
    assert parse_override("grid.shape=[21, 15, 12]") == (["grid", "shape"], [21, 15, 12])
    assert parse_override("synthesis.density=adjoint") == (["synthesis", "density"], "adjoint")
    assert parse_override("system.params.speed=2") == (["system", "params", "speed"], 2)
    assert parse_override("verify.clip_input=false")[1] is False
    with pytest.raises(ValueError, match="section"):
        parse_override("nosuch.key=1")
    with pytest.raises(ValueError, match="section.key=value"):
        parse_override("grid.shape")
    sc = load_scenario("dubins", ["grid.shape=[21,15,12]", "system.params.speed=2.0"])
    assert sc.grid().shape == (21, 15, 12) and sc.params.speed == 2.0
    with pytest.raises(ValueError, match="system.params.sped"):
        load_scenario("dubins", ["system.params.sped=2.0"])


def test_merge_is_deep_and_replaces_lists():
    a = {"s": {"x": 1, "t": {"y": 2, "z": [1, 2]}}}
    b = {"s": {"t": {"z": [3]}}}
    assert merge(a, b) == {"s": {"x": 1, "t": {"y": 2, "z": [3]}}}
    assert a["s"]["t"]["z"] == [1, 2]  # inputs untouched


def test_user_file_relative_to_the_toml(tmp_path):
    sc = load_scenario("examples/planar.toml")
    assert sc.name == "planar" and sc.to_dict()["system"]["file"].endswith("planar.py")
    (tmp_path / "bad.py").write_text("x = 1\n")
    p = _write(tmp_path, '[system]\nfile = "bad.py"\n[grid]\nlo=[0.0]\nhi=[1.0]\nshape=[5]\n'
               '[supply]\nmean=[0.5]\ncov=[0.1]\nlo=[0.0]\nhi=[1.0]\n')
    with pytest.raises(ValueError, match="Params"):
        load_scenario(p)
    p = _write(tmp_path, '[system]\nfile = "missing.py"\n[grid]\nlo=[0.0]\nhi=[1.0]\n'
               'shape=[5]\n[supply]\nmean=[0.5]\ncov=[0.1]\nlo=[0.0]\nhi=[1.0]\n')
    with pytest.raises(ValueError, match="system.file"):
        load_scenario(p)


def test_errors_name_the_scenario_keys():
    with pytest.raises(ValueError, match=r"`synthesis\.seed`"):
        load_scenario("acc", overrides=["synthesis.seed=-1"])
    with pytest.raises(ValueError, match=r"`supply\.mean` must lie in \[supply\.lo"):
        load_scenario("acc", overrides=["supply.mean=[25.0, 70.0]"])
    with pytest.raises(ValueError, match=r"`verify\.dt` = 1e-12 s gives 4e\+13 steps"):
        load_scenario("acc", overrides=["verify.dt=1e-12"])
    with pytest.raises(ValueError, match=r"`verify\.samples`"):
        load_scenario("acc", overrides=["verify.samples=1000000000"])
    with pytest.raises(ValueError, match=r"`grid\.hi` must contain X0.*% of the supply"):
        load_scenario("acc", overrides=["grid.hi=[21.0, 120.0]"])


def test_scenario_json_with_its_run_id_loads(tmp_path):
    sc = load_scenario("acc")
    p = tmp_path / "scenario.json"
    p.write_text(json.dumps({"run_id": "x"} | sc.to_dict()))
    assert load_scenario(p).to_dict() == sc.to_dict()
    q = tmp_path / "s.toml"
    q.write_text('run_id = "x"\nbase = "acc"\n')  # only scenario.json may carry one
    with pytest.raises(ValueError, match="run_id"):
        load_scenario(q)


def test_primal_key_default_and_override(tmp_path):
    """`[synthesis] primal` is "upwind" by default and left out of the checkpoint's
    fingerprint then (a checkpoint from before the key still matches); `--set
    synthesis.primal=semi-lagrangian` selects the chain; `--backend petsc` refuses it
    before anything is written."""
    from densafe import app
    from densafe.synthesis import _described, density_method

    sc = load_scenario("dubins")
    assert sc.synthesis.primal == "upwind" and sc.synthesis.primal_cfl == 4.0
    assert sc.to_dict()["synthesis"]["primal"] == "upwind"
    method = density_method("kde", {})
    assert "primal" not in _described(sc.synthesis, method)["settings"]
    sl = load_scenario("dubins", ["synthesis.primal=semi-lagrangian", "synthesis.primal_cfl=8"])
    assert sl.synthesis.primal == "semi-lagrangian" and sl.synthesis.primal_cfl == 8.0
    assert _described(sl.synthesis, method)["settings"]["primal"] == "semi-lagrangian"
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="synthesis.primal"):
        app.run(sl, out, progress=False, backend="petsc")
    assert not out.exists()
