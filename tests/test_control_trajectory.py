"""The seed's trajectory tracker (Appendix I, (83)-(104)) and its model rung."""

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.control.leader_follower import Gains
from vtrack.companion.control.trajectory_tracker import (TTState, control_inputs, errors,
                                                  truth_signals)
from vtrack.geometry.pantilt import R_F_C
from vtrack.geometry.so3 import exp_so3, log_so3, rot_z


def _poses(rng):
    x = rng.uniform(-5, 5, 3) + [0, 0, -10]
    xd = x + rng.uniform(-3, 3, 3)
    R = exp_so3(rng.normal(size=3) * 0.3)
    Rd = exp_so3(rng.normal(size=3) * 0.3)
    pan, tilt, pd, td = rng.uniform(-0.5, 0.5, 4)
    return x, R, pan, tilt, xd, Rd, pd, td


def test_e_p_from_vision_signals_84_equals_its_definition_83():
    """With DESIGN.md's reading of (78)-(81), (84) reproduces (83) exactly, and R_e of
    (85) is the desired camera's attitude seen from the current camera."""
    rng = np.random.default_rng(0)
    x_Cs, R_Cs, d_star = np.array([0.0, 25.0, -60.0]), rot_z(0.3), 60.0
    for _ in range(20):
        x, R, pan, tilt, xd, Rd, pd, td = _poses(rng)
        Rb, xh, Rbd, xdh = truth_signals(x, R, pan, tilt, xd, Rd, pd, td, x_Cs, R_Cs, d_star)
        s = TTState(Rb, xh, Rbd, xdh, np.zeros(3), np.zeros(3), pan, tilt)
        R_e, e_p, e_th = errors(s)
        assert np.allclose(e_p, R.T @ (x - xd) / d_star, atol=1e-12)  # (83), R_I^F = Rᵀ
        R_I_C, R_I_Cd = R @ R_F_C(pan, tilt), Rd @ R_F_C(pd, td)
        assert np.allclose(R_e, R_I_C.T @ R_I_Cd, atol=1e-12)
        assert np.allclose(e_th, log_so3(R_e))


def test_U_dot_n1_is_the_derivative_of_U_n_along_the_true_motion():
    """U̇_n1 of (104) against an independent derivative: fly the physics (1)-(7), (8)-(10)
    from states with v = 0 toward a static desired pose, with no gravity and no
    disturbances, u1 and θ̇_c as commanded.  The terms (104) leaves out (v/d* and the
    desired velocity in (90), ω_IC_d in (91), N1) vanish at t0, so the derivative of Ū_n
    along the truth (78)-(81), by Richardson-extrapolated forward differences, must equal
    U̇_n1 — all six components."""
    from vtrack.companion.control.trajectory_tracker import Un_dot_known
    from vtrack.vehicle.physics.gimbal import GimbalParams, GimbalState, gimbal_step
    from vtrack.vehicle.physics.quadrotor import QuadParams, QuadState, step

    g = Gains(kp=20, kr=2, k_eta=20, delta=(0.5, 0.0, 0.5))
    p = QuadParams(force_disturbance_gain=0, torque_disturbance_gain=0, thrust_max=1e6,
                   torque_max=1e6, gravity=0.0)
    gp = GimbalParams(rate_limit=1e6)
    x_Cs, R_Cs, d_star = np.array([0.0, 25.0, -60.0]), rot_z(0.3), 60.0
    rng = np.random.default_rng(1)
    tested = 0
    while tested < 10:
        x, R, pan, tilt, xd, Rd, pd, td = _poses(rng)
        q0 = QuadState(x=x, R=R, v=np.zeros(3), w=rng.normal(size=3) * 0.2)
        g0 = GimbalState(pan, tilt)

        def state(q, gim):
            Rb, xh, Rbd, xdh = truth_signals(q.x, q.R, gim.pan, gim.tilt, xd, Rd, pd, td,
                                             x_Cs, R_Cs, d_star)
            return TTState(Rb, xh, Rbd, xdh, q.v, q.w, gim.pan, gim.tilt, q.R)

        s0 = state(q0, g0)
        Un0, *_ = control_inputs(s0, g)
        if Un0[0] > -0.5:  # the physics applies u1 in [−u_max, 0] (§5): stay inside it
            continue
        tested += 1

        def Un_after(n, dt=2e-6):
            q, gim = q0.copy(), g0.copy()
            for _ in range(n):  # inputs held at their t0 values: the derivative at t0
                q = step(q, Un0[0], np.zeros(3), dt, p)
                gim = gimbal_step(gim, Un0[4], Un0[5], dt, gp)
            return control_inputs(state(q, gim), g)[0], n * dt

        (U1, h1), (U2, h2) = Un_after(5), Un_after(10)
        independent = 2 * (U1 - Un0) / h1 - (U2 - Un0) / h2  # Richardson: O(h²)
        known = Un_dot_known(s0, g)
        scale = max(1.0, float(np.abs(known).max()))
        np.testing.assert_allclose(known, independent, atol=2e-3 * scale)
        assert np.abs(known).max() > 0.05  # it really moves


def test_the_closed_loop_makes_V_of_106_decrease_outside_the_ultimate_bound():
    """Theorem 2: from random states with large errors toward a static desired pose (no
    gravity, no disturbances, exact (104), no saturation), V of (106) decreases along the
    closed loop (a 0.1 ms step keeps the discretisation out of it)."""
    from vtrack.companion.control.trajectory_tracker import lyapunov, tracking_torque
    from vtrack.vehicle.physics.gimbal import GimbalParams, GimbalState, gimbal_step
    from vtrack.vehicle.physics.quadrotor import QuadParams, QuadState, step

    g = Gains(kp=20, kr=2, k_eta=20, delta=(0.5, 0.0, 0.5))
    p = QuadParams(force_disturbance_gain=0, torque_disturbance_gain=0, thrust_max=1e6,
                   torque_max=1e6, gravity=0.0)
    gp = GimbalParams(rate_limit=1e6)
    x_Cs, R_Cs, d_star = np.array([0.0, 0.0, -10.0]), np.eye(3), 10.0
    rng = np.random.default_rng(4)
    for _ in range(6):
        xd, Rd = np.array([0.0, 0.0, -10.0]), np.eye(3)
        q = QuadState(x=xd + rng.normal(size=3) * 0.5, R=exp_so3(rng.normal(size=3) * 0.1),
                      v=rng.normal(size=3) * 0.2, w=rng.normal(size=3) * 0.1)
        gim = GimbalState(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1))

        def state(q, gim):
            Rb, xh, Rbd, xdh = truth_signals(q.x, q.R, gim.pan, gim.tilt, xd, Rd, 0.0, 0.0,
                                             x_Cs, R_Cs, d_star)
            return TTState(Rb, xh, Rbd, xdh, q.v, q.w, gim.pan, gim.tilt, q.R)

        V0 = lyapunov(state(q, gim), g, d_star)
        for _ in range(200):
            s = state(q, gim)
            Un, U, r, B = control_inputs(s, g)
            Ft, _ = tracking_torque(s, g, Un, B, r)
            q = step(q, Un[0], Ft, 1e-4, p)
            gim = gimbal_step(gim, Un[4], Un[5], 1e-4, gp)
        V1 = lyapunov(state(q, gim), g, d_star)
        assert V1 < V0, (V0, V1)


def _steady_lag(sc):
    """UUB of the seed's law for a circle at constant speed (its equilibrium of (93),
    (103) with v = the path velocity in F and gravity fed forward):
    d* e_p = −d* k_r (v_d + δ) / (k_r k_p + 1)."""
    c = sc.controller
    d_star = -sc.reference.position_m[2]
    v = np.array([sc.trajectory.speed_m_s, 0.0, 0.0])
    return d_star * c.kr * np.linalg.norm(v + c.delta) / (c.kr * c.kp + 1.0)


@pytest.fixture(scope="module")
def model_14s():
    """The model rung of track-circle for 14 s, flown once for this file's tests: its
    first 6 s are those of a 6 s flight, sample for sample (nothing in it depends on the
    duration; test_vision_rung_tracks_like_the_model_rung checks the times)."""
    from vtrack.ladder.model_tracking import run_track_model

    return run_track_model(scenario.load("track-circle"), 14.0)


@pytest.mark.slow
def test_model_rung_converges_to_the_laws_ultimate_bound(model_14s):
    sc = scenario.load("track-circle")
    log = model_14s
    err = np.linalg.norm(log.x_F - log.x_d, axis=1)
    bound = _steady_lag(sc)  # 4.6 m for d* = 60 m
    assert err[0] > 9.0
    late = log.t >= 12.0
    assert np.all(np.abs(err[late] - bound) < 0.3 * bound), (err[late].min(), bound)
    assert np.linalg.norm(log.e_theta[late], axis=1).max() < 0.05
    assert np.all(np.isfinite(log.u1))


@pytest.mark.slow
@pytest.mark.parametrize("ff,expect_below_m", [(False, 12.0)])
def test_without_gravity_feedforward_the_seeds_tracker_settles_far_below_the_path(
        ff, expect_below_m):
    """The seed's law as printed: gravity is part of N1, so the tracker settles where
    (k_r k_p + 1) e_p,z = g − k_r δ3 — 12.9 m below the path for d* = 60 m."""
    import dataclasses

    from vtrack.ladder.model_tracking import run_track_model

    sc = scenario.load("track-circle")
    sc = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller,
                                                                gravity_feedforward=ff))
    log = run_track_model(sc, 9.0)  # past 12 m from 6.5 s on (12.35 m at 9 s, 12.53 at 12)
    assert log.x_F[-1, 2] - log.x_d[-1, 2] > expect_below_m


@pytest.mark.slow
def test_vision_rung_tracks_like_the_model_rung(model_14s):
    """R̄, x̄_h from rendered frames through GroundVision at 30 Hz (estimator between
    frames) and R̄_d, x̄_dh from rendered desired frames: the flight matches the model's
    (its first 6 s: the module's 14 s model flight)."""
    from vtrack.ladder.model_tracking import run_track_model

    sc = scenario.load("track-circle")
    v = run_track_model(sc, 6.0, vision=True)
    n = len(v.t)
    assert np.array_equal(model_14s.t[:n], v.t)
    m = model_14s
    em = np.linalg.norm(m.x_F[:n] - m.x_d[:n], axis=1)
    ev = np.linalg.norm(v.x_F - v.x_d, axis=1)
    assert ev[0] > 9.0 and ev[-1] < 5.0
    assert np.max(np.abs(ev - em)) < 0.3, np.max(np.abs(ev - em))
