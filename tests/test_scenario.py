"""Loading and validating the Segway TOML scenario."""

import json
import tomllib

import numpy as np
import pytest

from densafe.scenario import (
    DangerConfig,
    SegwayScenario,
    default_scenario_path,
    load_scenario,
    tip_in_obstacle_probability,
)
from densafe.systems.segway import Obstacle, obstacle_signed_distance

JSON_KEYS = {
    "M", "m", "l", "r", "J_e", "g", "L", "theta0", "obstacle_center", "obstacle_radius",
    "theta_max", "s_des", "K", "eta", "u_lo", "u_hi", "X0_lo", "X0_hi", "mu", "Sigma",
    "kappa", "model", "horizon",
}


@pytest.fixture(scope="module")
def doc():
    return tomllib.loads(default_scenario_path().read_text())


def _bad(doc, section, key, value):
    d = {k: dict(v) for k, v in doc.items()}
    if value is KeyError:
        del d[section][key]
    else:
        d[section][key] = value
    return d


def test_default_scenario_loads():
    sc = load_scenario()
    assert sc.grid().size == 148176
    assert sc.model.model == "paper"
    j = sc.to_json_dict()
    assert JSON_KEYS <= set(j)
    json.dumps(j)
    assert len(j["K"]) == 4
    # round trip
    sc2 = SegwayScenario.from_dict(sc.to_toml_dict())
    assert sc2.to_json_dict() == {**j, "source": "<dict>"}


def test_builders():
    sc = load_scenario()
    g = sc.grid()
    mask = sc.danger_mask(g)
    assert mask.shape == g.shape and mask.dtype == bool
    assert 0 < mask.mean() < 0.5
    # the shipped margin is 0 (the KDE bandwidth is the margin); a margin only adds nodes
    raw = sc.in_danger(g.points())
    np.testing.assert_array_equal(mask, raw)
    wide = sc.in_danger(g.points(), margin=0.04)
    assert np.all(wide >= raw) and wide.sum() > raw.sum()
    x = g.points()[:, :3, 0, 0, 0]
    assert sc.dynamics()(x, np.zeros((1, 3))).shape == (4, 3)
    u0 = sc.legacy_controller()
    np.testing.assert_allclose(sc.cost()(x, u0(x)), 0.0)
    sup = sc.supply()
    assert 0 < sup.total < 1
    lo, hi = sc.input_box()
    assert lo[0] < 0 < hi[0]


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("synthesis", "kappa", -0.5, "synthesis.kappa"),
        ("synthesis", "bandwidth", -1.0, "synthesis.bandwidth"),
        ("synthesis", "kappa", KeyError, "synthesis.kappa"),
        ("synthesis", "colour", 3, "synthesis.colour"),
        ("model", "model", "newton", "model.model"),
        ("verify", "dt", 0.01, "verify.dt"),
        ("grid", "lo", [-1.0, -0.6, -0.4, -1.5], "grid.lo"),  # does not contain X0 in s
        ("grid", "hi", [2.1, 2.0, 0.4, 0.01], "grid.hi"),  # theta_dot range misses X0
        ("grid", "shape", [49, 14, 18], "grid.shape"),
        ("danger", "obstacle_center", [-1.5, 0.94], "danger.obstacle_center"),
        ("danger", "theta_max", 0.005, "danger.theta_max"),
        ("danger", "obstacle_radius", 0.0, "danger.obstacle_radius"),
        ("input", "u_lo", 50.0, "input.u_lo"),
        ("supply", "Sigma", [0.25, 0.01, -1e-4, 4e-4], "supply.Sigma"),
        ("legacy", "Q", [1, 2, 3], "legacy.Q"),
    ],
)
def test_validation_names_the_key(doc, section, key, value, match):
    with pytest.raises(ValueError, match=match.replace(".", r"\.")):
        SegwayScenario.from_dict(_bad(doc, section, key, value))


def test_unknown_and_missing_sections(doc):
    d = {k: dict(v) for k, v in doc.items()}
    d["extra"] = {}
    with pytest.raises(ValueError, match="extra"):
        SegwayScenario.from_dict(d)
    d = {k: dict(v) for k, v in doc.items() if k != "grid"}
    with pytest.raises(ValueError, match="grid"):
        SegwayScenario.from_dict(d)


def test_obstacle_over_X0_probability():
    sc = load_scenario()
    assert sc.x0_obstacle_probability() < 1e-4
    # centred on the tip of the mean initial state: covers most of phi_+
    z = (-1.85 + 0.298, 0.9378)
    bad = sc.to_toml_dict()
    bad["danger"]["obstacle_center"] = list(z)
    with pytest.raises(ValueError, match="obstacle"):
        SegwayScenario.from_dict(bad)
    # brute force: the probability matches sampling
    danger = DangerConfig.from_dict(
        {**sc.danger.to_dict(), "obstacle_center": [-1.0, 1.1], "obstacle_radius": 0.2}
    )
    p = tip_in_obstacle_probability(sc.supply_config, danger, sc.params)
    x = sc.supply().sample(200_000, np.random.default_rng(0))
    obs = Obstacle((-1.0, 1.1), 0.2)
    mc = np.mean(obstacle_signed_distance(x, obs, sc.params) < 0)
    assert p > 0 and abs(mc - p) < 5 * np.sqrt(p / 200_000) + 1e-4


def test_load_from_path(tmp_path):
    text = default_scenario_path().read_text().replace('model = "paper"', 'model = "lagrangian"')
    f = tmp_path / "s.toml"
    f.write_text(text)
    sc = load_scenario(f)
    assert sc.model.model == "lagrangian" and sc.to_json_dict()["model"] == "lagrangian"
    with pytest.raises(ValueError, match="path"):
        load_scenario(tmp_path / "missing.toml")
