"""controller.visibility.limiter = "project" (issue 15, roa9; not in the seed):
vtrack/companion/control/visibility.py project_rates / limit_rates.  The rates closest
to the law's ask for which no feature's predicted rotational image motion over the
horizon goes past the room it has to the margin line; docs/REACQUIRE.md."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from vtrack import config as scenario
from vtrack.companion.control.visibility import (image_velocity, limit_rates, project_rates,
                                                 rotation_jacobian, visibility_scale)
from vtrack.geometry.pantilt import J_c, R_F_C

F, C, SIZE, H, MARGIN = 500.0, (319.5, 239.5), (640, 480), 0.2, 10.0
# a pattern 400 px wide at 5 m (the line-with-stops start of docs/REACQUIRE.md)
PATTERN = np.array([[120, 40], [520, 40], [520, 440], [120, 440],
                    [220, 140], [420, 140], [420, 340], [220, 340]], float)


def M_of(pan, tilt):
    """ω_C = M u, u = (ω_n, θ̇_c): (8)-(9)."""
    return R_F_C(pan, tilt).T @ np.hstack((np.eye(3), J_c(pan)))


def slack(u, uv, Z, M, v_C=np.zeros(3)):
    """Per feature and axis: room to the margin line minus the predicted motion over H
    (≥ 0: inside), from the interaction matrix directly (not the limiter's rows)."""
    tr, rot = image_velocity(uv, Z, F, C, v_C, M @ u)
    hi = np.asarray(SIZE, float) - 1 - MARGIN
    p = uv + H * (tr + rot)
    return np.minimum(hi - p, p - MARGIN), uv + H * tr


def test_unconstrained_is_the_identity():
    """Every feature well inside and a small ask: the very same rates, s = 1."""
    uv = PATTERN[4:]  # 200 px square, centred
    Un = np.array([-6.0, 0.1, -0.2, 0.3, 0.05, -0.1])
    for pan, tilt in ((0.0, 0.0), (0.4, -0.3)):
        out, s = limit_rates(Un, uv, np.full(4, 10.0), F, C, SIZE, pan, tilt,
                             np.array([0.2, 0.0, 0.1]), H, MARGIN)
        assert s == 1.0
        np.testing.assert_array_equal(out, Un)
    u, active = project_rates(Un[1:], np.empty((0, 2)), [], F, C, SIZE, M_of(0, 0),
                              np.zeros(3), H, MARGIN)
    np.testing.assert_array_equal(u, Un[1:])
    assert active == 0


@pytest.mark.parametrize("seed", range(6))
def test_the_constraint_holds_and_the_rates_are_the_closest(seed):
    """Random gimbal angles, random large asks, the 400 px pattern shifted toward an edge
    (some corners in the margin band): after the projection no feature that had room
    crosses the margin line, none in the band moves further out, and u is the
    minimiser of ‖u − u₀‖ under those constraints (against scipy's SLSQP)."""
    rng = np.random.default_rng(seed)
    pan, tilt = rng.uniform(-0.5, 0.5, 2)
    uv = PATTERN + rng.uniform(-40, 40, 2)
    Z = np.full(len(uv), 5.0)
    v_C = rng.uniform(-0.5, 0.5, 3)
    u0 = rng.uniform(-2.0, 2.0, 5)
    M = M_of(pan, tilt)
    u, active = project_rates(u0, uv, Z, F, C, SIZE, M, v_C, H, MARGIN)
    assert active >= 1
    sl, base = slack(u, uv, Z, M, v_C)
    hi = np.asarray(SIZE, float) - 1 - MARGIN
    had_room = np.minimum(hi - base, base - MARGIN)
    # room left by the translation: the rotation stays inside it
    assert np.all(sl[had_room >= 0] >= -1e-6)
    # already in the band (or pushed there): the rotation moves it no further out
    _, rot = image_velocity(uv, Z, F, C, np.zeros(3), M @ u)
    out_hi, out_lo = base > hi, base < MARGIN
    assert np.all(rot[out_hi] <= 1e-6) and np.all(rot[out_lo] >= -1e-6)
    # the closest feasible point (a library solver on the same constraints)
    Jr = rotation_jacobian(uv, F, C).reshape(-1, 3)
    G = H * np.vstack((Jr, -Jr)) @ M
    b = np.maximum(np.concatenate(((hi - base).ravel(), (base - MARGIN).ravel())), 0.0)
    ref = minimize(lambda x: 0.5 * np.sum((x - u0) ** 2), np.zeros(5), jac=lambda x: x - u0,
                   constraints=[{"type": "ineq", "fun": lambda x: b - G @ x,
                                 "jac": lambda x: -G}], method="SLSQP",
                   options={"ftol": 1e-12, "maxiter": 500})
    assert ref.success
    assert np.linalg.norm(u - u0) <= np.linalg.norm(ref.x - u0) + 1e-6
    np.testing.assert_allclose(u, ref.x, atol=1e-4)


def test_the_re_centring_ask_passes():
    """A corner in the margin band at the right edge (632 px, the margin line at 629):
    a rotation that moves the pattern back toward the centre passes unchanged; one that
    adds an outward push loses only that push — where the single factor of roa8
    ("scale") cuts every rate to 0."""
    uv = np.array([[632.0, 240.0], [432.0, 240.0], [525.0, 140.0], [525.0, 340.0]])
    Z = np.full(4, 5.0)
    M = M_of(0.0, 0.0)  # C = F at pan = tilt = 0
    back = np.array([0.0, 0.3, 0.0, 0.0, 0.0])  # ω_y > 0: u̇ = −f(1 + x²) ω_y < 0
    u, active = project_rates(back, uv, Z, F, C, SIZE, M, np.zeros(3), H, MARGIN)
    np.testing.assert_array_equal(u, back)
    assert active == 0
    # the law's ask: turn about the optical axis (ω_z) and pan the pattern out (ω_y < 0)
    ask = np.array([-6.0, 0.0, -0.3, 0.5, 0.0, 0.0])
    assert visibility_scale(uv, Z, F, C, SIZE, np.zeros(3), M @ ask[1:], H, MARGIN) == 0.0
    out_s, s_scale = limit_rates(ask, uv, Z, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN,
                                 "scale")
    np.testing.assert_array_equal(out_s[1:], 0.0)
    out, s = limit_rates(ask, uv, Z, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN)
    assert out[0] == ask[0] and s > 0.5
    w = M @ out[1:]
    _, rot = image_velocity(uv, Z, F, C, np.zeros(3), w)
    assert rot[0, 0] <= 1e-6  # no further out
    # the turn about the optical axis passes (within what the corners at ±100 px in v
    # allow: they move along u only by x y ω_x-type terms, small here)
    assert w[2] == pytest.approx(0.5, rel=0.05)


def test_key_and_default():
    t, _ = scenario.load_table("leader-follow")
    assert scenario.parse(t).controller.visibility.limiter == "project"
    t["controller"]["visibility"] = {"limiter": "qp"}
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(t)
    assert e.value.key == "controller.visibility.limiter"


WAYPOINTS = [[0, 0, -10], [12, 0, -0.4], [16, 0, -0.4], [28, 9.6, -0.4], [32, 9.6, -0.4],
             [44, 9.6, 9.2]]  # bench/region_of_attraction.py "line stops"


def line_stops_yaw_pi(limiter):
    """leader-follow-ff, 5 m above the line-with-stops leader, yawed π from it
    (docs/REACQUIRE.md: roa8's scale froze this turn), controller.visibility on."""
    from vtrack.vehicle.world.leader import Leader

    sc = scenario.load("leader-follow-ff")
    lp = dataclasses.replace(sc.leader.path, kind="waypoints", waypoints=WAYPOINTS)
    sc = dataclasses.replace(sc, leader=dataclasses.replace(sc.leader, path=lp))
    L0 = Leader.from_scenario(sc).state(0.0)
    yaw = math.atan2(L0.R_I_L[1, 0], L0.R_I_L[0, 0]) + math.pi
    v = dataclasses.replace(sc.vehicle, initial_position_relative_to="leader",
                            initial_position_m=[float(x) for x in L0.R_I_L @ [0, 0, -5.0]],
                            initial_rpy_rad=[0.0, 0.0, yaw])
    c = sc.controller
    c = dataclasses.replace(c, visibility=dataclasses.replace(c.visibility, enabled=True,
                                                              limiter=limiter))
    return dataclasses.replace(sc, vehicle=v, controller=c)


@pytest.mark.slow  # 4 s of 1 kHz physics, twice (single process)
def test_model_rung_yaw_pi_turn_from_5_m():
    """The model rung with the companion's loss rules: with "project" the law turns the
    yaw error of π away in ≈3.5 s with the pattern in view from 0.5 s on (no search, no
    hold); with roa8's "scale" the turn is frozen (e_θ,z still ≈ 2.7 rad at 4 s)."""
    from vtrack.ladder.model_flight import _run_seed

    on = _run_seed(line_stops_yaw_pi("project"), 4.0, loss=True)
    # (a corner at 40 px from the top edge leaves for a few frames in the first 0.2 s: the
    # body's rates lag the command and the translation is not limited; the law goes on)
    assert np.all(on.in_view[on.t >= 0.5]) and np.all(on.mode == 0)
    assert abs(on.e_theta[0][2]) > 3.0 and np.linalg.norm(on.e_theta[-1]) < 0.1
    assert np.linalg.norm(on.xbar_h[-1]) < 0.1
    old = _run_seed(line_stops_yaw_pi("scale"), 4.0, loss=True)
    assert abs(old.e_theta[-1][2]) > 2.0


def _moved(uv, Z, v_L_C, w_C, h):
    """The features after h s, from the geometry (no interaction matrix): points on the
    leader at depth Z moving at v_L_C in C, the camera turning at ω_C (Ṗ = v_L − ω × P),
    projected through the pinhole."""
    from vtrack.geometry.so3 import exp_so3
    x = (uv[:, 0] - C[0]) / F
    y = (uv[:, 1] - C[1]) / F
    P = np.column_stack((x * Z, y * Z, np.full(len(uv), Z)))
    P = P @ exp_so3(-np.asarray(w_C) * h).T + np.asarray(v_L_C) * h
    return np.column_stack((F * P[:, 0] / P[:, 2] + C[0], F * P[:, 1] / P[:, 2] + C[1]))


def test_the_leaders_own_motion_is_budgeted_against_the_rotation():
    """roa10, controller.visibility.leader_motion: the 400 px pattern 19 px from the
    margin line at the right edge, the leader moving right at 0.8 m/s (16 px over the
    horizon at 5 m) and an ask that pans the features 10 px right.  Without the leader's
    motion the ask passes and the corners, moved by the true geometry, cross the line;
    with it the rotation is cut to the 3 px the leader leaves, the corners stay inside
    (to second order), and the part of the ask that moves nothing outward stays."""
    uv = PATTERN + np.array([90.0, 0.0])  # right corners at u = 610, line at 629
    Z = np.full(len(uv), 5.0)
    M = M_of(0.0, 0.0)
    w_C = np.array([0.0, -10.0 / (H * F * (1 + (290.5 / F) ** 2)), 0.0])  # +10 px at u=610
    u_ask = np.linalg.lstsq(M, w_C, rcond=None)[0]
    Un = np.concatenate(([-6.0], u_ask))
    v_L = np.array([0.8, 0.0, 0.0])
    hi = SIZE[0] - 1 - MARGIN
    out0, s0 = limit_rates(Un, uv, Z, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN)
    assert s0 == 1.0  # the roa9 limiter: the leader left out, the ask passes ...
    assert _moved(uv, Z, v_L, M @ out0[1:6], H)[:, 0].max() > hi + 5  # ... and crosses
    out1, s1 = limit_rates(Un, uv, Z, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN,
                           v_L_C=v_L)
    assert s1 < 1.0
    new = _moved(uv, Z, v_L, M @ out1[1:6], H)
    assert new[:, 0].max() <= hi + 0.5  # px: the first-order prediction's error
    assert out1[0] == Un[0]  # thrust untouched
    # the leader's motion toward the centre leaves more room, never less
    out2, s2 = limit_rates(Un, uv, Z, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN,
                           v_L_C=-v_L)
    assert s2 == 1.0
    # and the same limiter is the roa9 one with the relative velocity (v − v_L) for v
    R = R_F_C(0.3, -0.2)
    v_F = np.array([0.1, -0.2, 0.05])
    a, _ = limit_rates(Un, uv, Z, F, C, SIZE, 0.3, -0.2, v_F, H, MARGIN, v_L_C=v_L)
    b, _ = limit_rates(Un, uv, Z, F, C, SIZE, 0.3, -0.2, v_F - R @ v_L, H, MARGIN)
    np.testing.assert_allclose(a, b)


def test_the_unknown_leader_speed_is_a_reserve_that_shrinks_with_height():
    """roa10, controller.visibility.leader_speed_max_m_s: the margin line moves inward by
    f h V/Z — 20 px at 5 m for 1 m/s, 6.7 px at 15 m — the same limiter as a wider
    margin, and an outward ask that the 10 px margin passes is cut where the leader could
    move the corners past the line before the estimate knows it."""
    uv = PATTERN + np.array([90.0, 0.0])  # right corners 19 px from the 10 px line
    M = M_of(0.0, 0.0)
    w_C = np.array([0.0, -10.0 / (H * F * (1 + (290.5 / F) ** 2)), 0.0])  # +10 px
    Un = np.concatenate(([-6.0], np.linalg.lstsq(M, w_C, rcond=None)[0]))
    for Z, extra in ((5.0, 20.0), (15.0, 20.0 / 3)):
        Zs = np.full(len(uv), Z)
        a, sa = limit_rates(Un, uv, Zs, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN,
                            reserve_m_s=1.0)
        b, sb = limit_rates(Un, uv, Zs, F, C, SIZE, 0.0, 0.0, np.zeros(3), H, MARGIN + extra)
        np.testing.assert_allclose(a, b)
        assert sa == pytest.approx(sb)
    _, s_plain = limit_rates(Un, uv, np.full(len(uv), 5.0), F, C, SIZE, 0.0, 0.0,
                             np.zeros(3), H, MARGIN)
    out, s_res = limit_rates(Un, uv, np.full(len(uv), 5.0), F, C, SIZE, 0.0, 0.0,
                             np.zeros(3), H, MARGIN, reserve_m_s=1.0)
    assert s_plain == 1.0 and s_res < 0.5
    # whatever the leader does at ≤ 1 m/s over the horizon, the rotation takes the
    # corners no further out than the leader alone does (here they start inside the
    # reserve band: the rotation outward is cut to nothing)
    Z5 = np.full(len(uv), 5.0)
    for v_L in ([1.0, 0, 0], [0.7, 0.7, 0], [0, 0, -1.0]):
        alone = _moved(uv, Z5, v_L, np.zeros(3), H)[:, 0].max()
        assert _moved(uv, Z5, v_L, M @ out[1:6], H)[:, 0].max() <= alone + 0.5


def test_leader_motion_keys_default_off_and_validated():
    """roa10's keys: off in every scenario as shipped (the seed's and the -ff ones), and
    a bad value is a ScenarioError naming the key."""
    for name in ("leader-follow", "leader-follow-ff"):
        v = scenario.load(name).controller.visibility
        assert (v.leader_motion, v.leader_speed_max_m_s) == ("none", 0.0)
    t, _ = scenario.load_table("leader-follow-ff")
    t.setdefault("controller", {})["visibility"] = {"leader_motion": "estimate",
                                                    "leader_speed_max_m_s": 1.0}
    v = scenario.parse(t).controller.visibility
    assert (v.leader_motion, v.leader_speed_max_m_s) == ("estimate", 1.0)
    for bad in ({"leader_motion": "truth"}, {"leader_speed_max_m_s": -1.0}):
        t["controller"]["visibility"] = bad
        with pytest.raises(scenario.ScenarioError) as e:
            scenario.parse(t)
        assert e.value.key == "controller.visibility." + next(iter(bad))
