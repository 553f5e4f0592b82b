"""Scenario files: both shipped ones load with the seed's values; bad files name the key."""

import math

import pytest

from vtrack import config as scenario
from vtrack.config import ScenarioError, parse


def test_shipped_scenarios_carry_the_seeds_values():
    lf = scenario.load("leader-follow")
    assert lf.vehicle.mass_kg == 0.6 and lf.vehicle.inertia_kg_m2 == [0.4, 0.4, 0.6]
    c = lf.controller
    assert (c.kp, c.kr, c.k_eta, c.eps1, c.eps2, c.delta) == (20, 10, 100, 1, 0.1, [0.1, 0, 0.5])
    assert lf.vehicle.initial_rpy_rad == [0.01, 0.01, 1.57]
    assert lf.vehicle.initial_position_m == [0, 0, -5] and \
        lf.vehicle.initial_position_relative_to == "leader"
    assert lf.follow.desired_height_m == 10
    assert lf.vehicle.thrust_max_n == 20 and lf.vehicle.torque_max_n_m == 5
    assert lf.leader.path.kind == "circle" and lf.leader.path.radius_m == 10
    tc = scenario.load("track-circle")
    c = tc.controller
    assert (c.kp, c.kr, c.k_eta, c.delta) == (20, 2, 20, [0.5, 0, 0.5])
    assert tc.vehicle.initial_position_m == [-1, 1, -1]
    assert tc.trajectory.radius_m == 25 and tc.trajectory.altitude_m == 10


def test_load_by_path_and_unknown_name(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('name = "x"\n')
    assert scenario.load(p).name == "x"
    with pytest.raises(ScenarioError, match="no scenario named 'nope'.*leader-follow"):
        scenario.load("nope")
    with pytest.raises(ScenarioError, match="not found"):
        scenario.load(tmp_path / "missing.toml")


@pytest.mark.parametrize("table, key, words", [
    ({"vehicle": {"mass": 1.0}}, "vehicle.mass", "unknown key"),
    ({"vehicel": {}}, "vehicel", "unknown key"),
    ({"vehicle": {"mass_kg": "heavy"}}, "vehicle.mass_kg", "must be a number"),
    ({"vehicle": {"mass_kg": -1.0}}, "vehicle.mass_kg", "must be > 0"),
    ({"vehicle": {"physics_rate_hz": 100.0}}, "vehicle.physics_rate_hz", "must be >= 250"),
    ({"vehicle": {"inertia_kg_m2": [0.4, 0.4]}}, "vehicle.inertia_kg_m2", "3 elements"),
    ({"vehicle": {"inertia_kg_m2": [0.4, 0.0, 0.6]}}, "vehicle.inertia_kg_m2[1]", "> 0"),
    ({"camera": {"width_px": 640.5}}, "camera.width_px", "must be an integer"),
    ({"camera": {"color": 1}}, "camera.color", "true or false"),
    ({"gimbal": {"pan_limit_rad": 1.6}}, "gimbal.pan_limit_rad", "must be <"),
    ({"leader": {"path": {"kind": "spiral"}}}, "leader.path.kind", "must be one of"),
    ({"leader": {"pattern_inner_m": 5.0}}, "leader.pattern_inner_m", "smaller than"),
    ({"controller": {"delta": [0.1, 0.0, 0.0]}}, "controller.delta", "Remark 6"),
    ({"leader": {"path": {"kind": "waypoints", "waypoints": [[0, 0, 0], [0, 1, 1]]}}},
     "leader.path.waypoints[1][0]", "increase"),
    ({"leader": {"path": {"waypoints": [[0, 0]]}}}, "leader.path.waypoints[0]", "3 elements"),
    ({"ground": {"rings": [{"radius": 3}]}}, "ground.rings[0].radius", "unknown key"),
    ({"duration_s": math.inf}, "duration_s", "finite"),
])
def test_bad_values_are_errors_naming_the_key(table, key, words):
    with pytest.raises(ScenarioError) as ei:
        parse(table, "bad.toml")
    assert ei.value.key == key
    assert words in str(ei.value)
    assert str(ei.value).startswith(f"bad.toml: {key}: ")


def test_invalid_toml_is_a_clear_error(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenario.load(p)
