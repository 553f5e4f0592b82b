"""Leader paths, the leader's pattern, and the ground-marker field design."""

import math

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.geometry.camera import Intrinsics, project
from vtrack.geometry.so3 import rot_z
from vtrack.vehicle.world.ground import layout_markers, marker_corners_I
from vtrack.vehicle.world.leader import Leader, LeaderPattern
from vtrack.vehicle.world.paths import Circle, FigureEight, Line, Waypoints


@pytest.mark.parametrize("path", [
    Circle((1.0, 2.0), 10.0, 0.5, 0.3, False), Circle(clockwise=True),
    Line((0.0, 0.0), 0.7, 1.2), FigureEight((0.0, 0.0), 8.0, 60.0),
    Waypoints(((0, 0, 0), (10, 5, 0), (20, 5, 5))),
])
def test_path_velocity_and_heading_rate_match_finite_differences(path):
    h = 1e-5
    for t in np.linspace(0.5, 19.5, 12):  # (avoid the waypoint corners)
        s, sp, sm = path(t), path(t + h), path(t - h)
        np.testing.assert_allclose((sp.xy - sm.xy) / (2 * h), s.vxy, atol=1e-5)
        dpsi = math.remainder(sp.heading - sm.heading, 2 * math.pi) / (2 * h)
        assert dpsi == pytest.approx(s.heading_rate, abs=1e-4)
        if np.linalg.norm(s.vxy) > 1e-9:
            assert math.atan2(s.vxy[1], s.vxy[0]) == pytest.approx(s.heading)


def test_default_circle_has_the_seed_defaults():
    c = Circle()
    for t in (0.0, 10.0, 33.0):
        s = c(t)
        assert np.linalg.norm(s.xy) == pytest.approx(10.0)
        assert np.linalg.norm(s.vxy) == pytest.approx(0.5)
    # clockwise seen from above in NED: north-bound on the west side
    s = Circle(start_angle=-math.pi / 2, clockwise=True)(0.0)
    np.testing.assert_allclose(s.xy, [0, -10], atol=1e-12)
    assert s.heading == pytest.approx(0.0)


def test_leader_pattern_is_two_concentric_squares_with_an_asymmetric_cue():
    p = LeaderPattern(4.0, 2.0, 0.4, 0.5)
    f = p.features_L()
    assert f.shape == (8, 3) and np.all(f[:, 2] == 0)
    np.testing.assert_allclose(np.abs(f[:4, :2]), 2.0)
    np.testing.assert_allclose(np.abs(f[4:, :2]), 1.0)
    np.testing.assert_allclose(f.mean(axis=0), 0.0)
    # the cue sits in the ring, off the pattern's 90° symmetry: rotating it by 90°, 180°,
    # 270° never lands it on itself
    c = p.cue_center_L
    assert 1.0 + p.cue_radius < c[0] < 2.0 - p.cue_radius
    for k in (1, 2, 3):
        assert np.linalg.norm(rot_z(k * math.pi / 2) @ c - c) > 2 * p.cue_radius


def test_leader_state_follows_its_path_at_plate_height():
    sc = scenario.load("leader-follow")
    L = Leader.from_scenario(sc)
    s = L.state(12.0)
    assert s.x_IL_I[2] == pytest.approx(-sc.leader.height_m)
    np.testing.assert_allclose(s.R_I_L[:, 0][:2], s.v_IL_I[:2] / np.linalg.norm(s.v_IL_I))
    # the seed's 10 m target: outer square spans ≥ 200 px from 10 m; whole at the 5 m start
    K = Intrinsics(640, 480, sc.camera.focal_px, sc.camera.focal_px, 319.5, 239.5)
    s0 = L.state(0.0)
    for h, span_min in ((10.0, 199.0), (5.0, 399.0)):
        from vtrack.geometry.so3 import rpy_to_R
        R = rpy_to_R([0.01, 0.01, 1.57]) if h == 5.0 else s0.R_I_L
        uv, z = project(K, s0.x_IL_I + [0, 0, -h], R, s0.features_I(L.pattern))
        assert np.all(z > 0)
        span = min(np.ptp(uv[:4, 0]), np.ptp(uv[:4, 1]))
        assert span >= span_min
        assert uv.min() > 20 and uv[:, 0].max() < 620 and uv[:, 1].max() < 460


def _whole_markers(K, x, R, markers, min_px):
    """Ids of markers whose four corners are in view, in front and ≥ min_px apart."""
    ids = set()
    for m in markers:
        uv, z = project(K, x, R, marker_corners_I(m))
        if np.all(z > 0.05) and np.all(uv >= 0) and np.all(uv[:, 0] < K.width) and \
                np.all(uv[:, 1] < K.height) and np.linalg.norm(uv[0] - uv[1]) >= min_px:
            ids.add(m.id)
    return ids


def test_marker_layout_is_unique_and_non_overlapping():
    sc = scenario.load("track-circle")
    ms = layout_markers(sc.ground)
    assert len({m.id for m in ms}) == len(ms) <= 250
    for i, a in enumerate(ms):
        qa = a.quiet_size(sc.ground.aruco_dictionary)
        for b in ms[i + 1:]:
            qb = b.quiet_size(sc.ground.aruco_dictionary)
            lim = (qa + qb) / 2 - 1e-9
            assert abs(a.center[0] - b.center[0]) >= lim or abs(a.center[1] - b.center[1]) >= lim


@pytest.mark.slow
def test_current_desired_and_reference_share_four_coplanar_features_along_the_flight():
    """The Appendix I design requirement, checked geometrically along the nominal flight:
    the climb from the seed's 1 m start to the circle's start, then the whole circle
    (both yaw held at 0 and yaw along the path)."""
    sc = scenario.load("track-circle")
    ms = layout_markers(sc.ground)
    K = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    ref = sc.reference
    Kr = Intrinsics(ref.width_px, ref.height_px, ref.focal_px, ref.focal_px,
                    (ref.width_px - 1) / 2, (ref.height_px - 1) / 2)
    in_ref = _whole_markers(Kr, np.array(ref.position_m), rot_z(ref.yaw_rad), ms, 18.0)
    assert len(in_ref) == len(ms)  # F* resolves every marker
    tr = sc.trajectory
    poses = []
    start = np.array(sc.vehicle.initial_position_m)
    c0 = np.array([tr.center_m[0] + tr.radius_m * math.cos(tr.start_angle_rad),
                   tr.center_m[1] + tr.radius_m * math.sin(tr.start_angle_rad), -tr.altitude_m])
    for f in np.linspace(0, 1, 60):
        poses.append((start + f * (c0 - start), 1.57 * (1 - f)))
    for a in np.linspace(0, 2 * math.pi, 200):
        ang = tr.start_angle_rad + a
        p = np.array([tr.center_m[0] + tr.radius_m * math.cos(ang),
                      tr.center_m[1] + tr.radius_m * math.sin(ang), -tr.altitude_m])
        poses += [(p, 0.0), (p, ang + math.pi / 2)]
    worst = 99
    for x, yaw in poses:
        shared = _whole_markers(K, x, rot_z(yaw), ms, 18.0) & in_ref
        worst = min(worst, len(shared))
    assert worst >= 2, f"a pose along the flight shares only {worst} whole markers with F*"


STAIRCASE = ((0, 0, -10), (12, 0, -0.4), (16, 0, -0.4), (28, 9.6, -0.4), (32, 9.6, -0.4),
             (44, 9.6, 9.2))  # bench/region_of_attraction.py "line stops": east, north, east


def test_a_stopped_waypoint_leader_holds_its_heading_or_turns_in_place():
    """roa11: standing between legs, the leader keeps the heading it stopped with (it was
    0, north, whatever the leg: a 90° jump at the stop); with turn_rate it turns in place
    toward the next leg at that rate, by the shorter way, the rate reported in ψ̇."""
    east, north = math.pi / 2, 0.0
    w = Waypoints(STAIRCASE)
    for t, psi in ((-1.0, east), (6.0, east), (12.0, east), (15.9, east), (16.0, north),
                   (30.0, north), (33.0, east), (50.0, east)):
        s = w(t)
        assert s.heading == pytest.approx(psi) and s.heading_rate == 0.0
    assert not w(14.0).vxy.any() and np.allclose(w(14.0).xy, [0.0, -0.4])
    turn = Waypoints(STAIRCASE, turn_rate=0.6)
    hs = [turn(t).heading for t in np.arange(12.0, 16.0, 0.01)]
    assert hs[0] == pytest.approx(east) and hs[-1] == pytest.approx(north)
    assert np.max(np.abs(np.diff(hs))) <= 0.6 * 0.01 + 1e-12  # never faster than 0.6 rad/s
    h = 1e-5
    for t in (12.5, 13.5, 14.5, 28.5, 30.0):  # ψ̇ while turning / once turned
        s = turn(t)
        assert (turn(t + h).heading - turn(t - h).heading) / (2 * h) == \
            pytest.approx(s.heading_rate, abs=1e-6)
    assert turn(13.0).heading_rate == pytest.approx(-0.6)  # east → north: left, ψ̇ < 0
    assert turn(29.0).heading_rate == pytest.approx(0.6)  # north → east: right
    # the key reaches the path; a shipped scenario's leader path is not waypoints
    t, _ = scenario.load_table("leader-follow-ff")
    t["leader"]["path"] = {"kind": "waypoints", "waypoints": [list(p) for p in STAIRCASE],
                           "turn_rate_rad_s": 0.6}
    L = Leader.from_scenario(scenario.parse(t))
    assert L.state(13.0).w_IL_L[2] == pytest.approx(-0.6)
    t["leader"]["path"]["turn_rate_rad_s"] = -1.0
    with pytest.raises(scenario.ScenarioError, match="turn_rate_rad_s"):
        scenario.parse(t)
