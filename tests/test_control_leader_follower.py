"""The seed's leader-follower control laws (23)-(58), and the model rung's closed loop."""

import math

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.control.leader_follower import (B2_matrix, Gains, LFState, L_omega, L_omega_inv,
                                               Un_dot_known, check_remark6, control_inputs,
                                               lyapunov, torque)
from vtrack.geometry.so3 import exp_so3, log_so3
from vtrack.ladder.model_flight import run_model_flight


def test_L_omega_maps_the_rotation_rate_to_the_rate_of_e_theta():
    """ė_θ = L_ω ω_CL^C when Ṙ̄ = S(ω_CL^C) R̄ — (25), (27) — by finite differences."""
    rng = np.random.default_rng(0)
    h = 1e-6
    for ang in list(rng.uniform(0, 3.0, 30)) + [1e-8, 1e-4, 2e-3, 2.9]:
        ax = rng.normal(size=3)
        R = exp_so3(ax / np.linalg.norm(ax) * ang)
        w = rng.normal(size=3)
        e0, e1 = log_so3(exp_so3(-h * w) @ R), log_so3(exp_so3(h * w) @ R)
        np.testing.assert_allclose((e1 - e0) / (2 * h), L_omega(log_so3(R)) @ w, atol=2e-6)


def test_det_L_omega_and_its_inverse():
    rng = np.random.default_rng(1)
    for phi in [0.0, 1e-6, 1e-3, 0.3, 1.0, 2.0, 3.0]:
        ax = rng.normal(size=3)
        e = ax / np.linalg.norm(ax) * phi
        sinc = 1.0 if phi == 0 else math.sin(phi / 2) / (phi / 2)
        assert np.linalg.det(L_omega(e)) == pytest.approx(1.0 / sinc ** 2, rel=1e-9)  # (29)
        np.testing.assert_allclose(L_omega(e) @ L_omega_inv(e), np.eye(3), atol=1e-10)


def test_B2_is_singular_exactly_where_its_determinant_says():
    """det B2 = δ3 α1 / m, α1 = cos θ_p δ3 − sin θ_p δ2 (121): singular iff δ3 = 0 or
    α1 = 0.  (Remark 6's extra "δ1 or δ2 ≠ 0" is not needed: δ1 does not enter.)"""
    rng = np.random.default_rng(5)
    for _ in range(200):
        d = rng.normal(size=3)
        p = rng.uniform(-1.5, 1.5)
        a1 = math.cos(p) * d[2] - math.sin(p) * d[1]
        assert np.linalg.det(B2_matrix(d, p, 0.6)) == pytest.approx(d[2] * a1 / 0.6, abs=1e-9)
    for pan in np.linspace(-1.4, 1.4, 15):
        assert abs(np.linalg.det(B2_matrix([0.1, 0.0, 0.5], pan, 0.6))) > 1e-2  # the seed's δ
        assert abs(np.linalg.det(B2_matrix([0.1, 0.3, 0.0], pan, 0.6))) < 1e-12
        assert abs(np.linalg.det(B2_matrix([0.0, 0.0, 0.5], pan, 0.6))) > 1e-2
    p_sing = math.atan(0.5 / 0.2)
    assert abs(np.linalg.det(B2_matrix([0.0, 0.2, 0.5], p_sing, 0.6))) < 1e-12
    with pytest.raises(ValueError, match="δ3 = 0"):
        check_remark6([0.1, 0.3, 0.0])
    with pytest.raises(ValueError, match="singular at pan"):
        check_remark6([0.0, 0.2, 0.5], pan_limit=1.45)
    check_remark6([0.1, 0.0, 0.5], pan_limit=1.45)
    check_remark6([0.0, 0.0, 0.5], pan_limit=1.45)


def _random_state(rng, big=False):
    s = 0.6 if big else 0.1
    return LFState(exp_so3(rng.normal(size=3) * s), rng.normal(size=3) * s,
                   rng.normal(size=3) * s, rng.normal(size=3) * s, rng.uniform(-0.5, 0.5),
                   rng.uniform(-0.5, 0.5))


def test_U_dot_n1_is_the_derivative_of_U_n_along_the_true_motion():
    """U̇_n1 (Appendix II, (117)) against an independent derivative: fly the physics
    (quadrotor (1)-(7), PTCU (8)-(10)) from states with v = 0 over a leader at rest, with
    no gravity, no disturbances, u1 and θ̇_c as commanded.  Every term Appendix II calls
    unmeasurable (leader motion, N1, R_F^C v/d* of (34)) then vanishes at t0, so the time
    derivative of Ū_n(t) along the truth, by Richardson-extrapolated forward differences
    of the true relative pose (14), (30), must equal U̇_n1 — all six components."""
    from vtrack.geometry.pantilt import R_F_C
    from vtrack.vehicle.physics.gimbal import GimbalParams, GimbalState, gimbal_step
    from vtrack.vehicle.physics.quadrotor import QuadParams, QuadState, step

    g = Gains()
    p = QuadParams(force_disturbance_gain=0, torque_disturbance_gain=0, thrust_max=1e6,
                   torque_max=1e6, gravity=0.0)
    gp = GimbalParams(rate_limit=1e6)
    d_star = 10.0
    rng = np.random.default_rng(2)

    def truth(q, gim):  # (14) with R_{L*}^C = I, (15), (30); leader frame = I at the origin
        R_IC = q.R @ R_F_C(gim.pan, gim.tilt)
        x_CL, Rb = R_IC.T @ (-q.x), R_IC.T
        return LFState(Rb, (x_CL - Rb @ np.array([0, 0, d_star])) / d_star, q.v, q.w,
                       gim.pan, gim.tilt)

    tested = 0
    while tested < 10:
        q0 = QuadState(x=np.array([0, 0, -d_star]) + rng.normal(size=3) * 0.5,
                       R=exp_so3(rng.normal(size=3) * 0.1), v=np.zeros(3),
                       w=rng.normal(size=3) * 0.2)
        g0 = GimbalState(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2))
        s0 = truth(q0, g0)
        Un0, *_ = control_inputs(s0, g)
        if Un0[0] > -0.5:  # the physics applies u1 in [−u_max, 0] (§5): stay inside it
            continue
        tested += 1

        def Un_after(n, dt=2e-6):
            q, gim = q0.copy(), g0.copy()
            for _ in range(n):  # inputs held at their t0 values: the derivative at t0
                q = step(q, Un0[0], np.zeros(3), dt, p)
                gim = gimbal_step(gim, Un0[4], Un0[5], dt, gp)
            return control_inputs(truth(q, gim), g)[0], n * dt

        (U1, h1), (U2, h2) = Un_after(5), Un_after(10)
        d1, d2 = (U1 - Un0) / h1, (U2 - Un0) / h2
        independent = 2 * d1 - d2  # Richardson: O(h²)
        known = Un_dot_known(s0, g)
        scale = max(1.0, float(np.abs(known).max()))
        np.testing.assert_allclose(known, independent, atol=2e-3 * scale)
        assert np.abs(known).max() > 0.05  # it really moves


def test_the_model_closed_loop_makes_V_of_61_decrease_outside_the_ultimate_bound():
    """From random states with large errors (no leader motion, no disturbance, exact
    (58), no saturation), V of (61) decreases along the closed loop."""
    from vtrack.vehicle.physics.quadrotor import QuadParams, QuadState, step
    from vtrack.vehicle.physics.gimbal import GimbalParams, GimbalState, gimbal_step
    from vtrack.geometry.pantilt import R_F_C

    g = Gains()
    p = QuadParams(force_disturbance_gain=0, torque_disturbance_gain=0, thrust_max=1e6,
                   torque_max=1e6, gravity=0.0)  # the seed's N1 without its unknown parts
    gp = GimbalParams(rate_limit=1e6)
    rng = np.random.default_rng(3)
    d_star = 10.0
    for _ in range(8):
        # a leader at rest; the follower off the desired pose (the claim is about the
        # continuous loop: a 0.1 ms step keeps the discretisation out of it)
        R_IL = np.eye(3)
        x_IL = np.zeros(3)
        q = QuadState(x=np.array([0, 0, -d_star]) + rng.normal(size=3) * 0.5,
                      R=exp_so3(rng.normal(size=3) * 0.1), v=rng.normal(size=3) * 0.2,
                      w=rng.normal(size=3) * 0.1)
        gim = GimbalState(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1))

        def lf(q, gim):
            R_IC = q.R @ R_F_C(gim.pan, gim.tilt)
            x_CL, R_LC = R_IC.T @ (x_IL - q.x), R_IC.T @ R_IL
            Rb = R_LC
            xh = (x_CL - Rb @ np.array([0, 0, d_star])) / d_star
            return LFState(Rb, xh, q.v, q.w, gim.pan, gim.tilt)

        V0 = lyapunov(lf(q, gim), g, d_star)
        dt = 1e-4
        for _ in range(200):
            s = lf(q, gim)
            Un, U, r, B = control_inputs(s, g)
            Ft, _ = torque(s, g, Un, B, r)
            q = step(q, Un[0], Ft, dt, p)
            gim = gimbal_step(gim, Un[4], Un[5], dt, gp)
        V1 = lyapunov(lf(q, gim), g, d_star)
        assert V1 < V0, (V0, V1)


@pytest.mark.slow
def test_the_model_rung_converges_within_seconds():
    sc = scenario.load("leader-follow")
    log = run_model_flight(sc, duration=8.0, controller="seed")
    late = log.t > 5.0
    assert np.max(np.linalg.norm(log.xbar_h[late], axis=1)) < 0.1
    assert np.max(np.linalg.norm(log.e_theta[late], axis=1)) < 0.02
    assert np.all(log.in_view[log.t > 2.0])  # the leader stays in view


@pytest.mark.slow
def test_the_vision_rung_converges_through_rendered_frames():
    """Rung 2: rendered JPEG frames at 30 Hz through the companion's vision, the
    estimator between frames, from the seed's start (which even on ideal features sweeps
    the pattern partly out of view for ~0.4 s)."""
    sc = scenario.load("leader-follow")
    log = run_model_flight(sc, duration=8.0, controller="seed-vision")
    late = log.t > 5.0
    assert log.vision_ok.mean() > 0.9
    assert np.max(np.linalg.norm(log.xbar_h[late], axis=1)) < 0.12
    assert np.sqrt(np.mean(np.sum(log.e_theta[late] ** 2, axis=1))) < 0.03


def test_the_closed_form_of_B_bar_inverse_is_the_6x6_solve():
    """(50) by elimination (solve_B2, L_ω⁻¹ of (122)) against np.linalg.solve on B̄ of (41),
    for the leader law and the tracker's B̄ of (96)."""
    import dataclasses

    from vtrack.companion.control import trajectory_tracker as tt
    from vtrack.geometry.so3 import exp_so3

    g = dataclasses.replace(Gains(), body_rate_limit=0.0, gimbal_rate_limit=0.0)
    rng = np.random.default_rng(5)
    for _ in range(200):
        s = LFState(exp_so3(rng.normal(size=3) * 0.8), rng.normal(size=3) * 0.2,
                    rng.normal(size=3), rng.normal(size=3), rng.uniform(-1.4, 1.4),
                    rng.uniform(-1.4, 1.4))
        Un, U, _r, B = control_inputs(s, g)
        assert np.allclose(Un, np.linalg.solve(B, U), rtol=1e-12, atol=1e-12)
        ts = tt.TTState(s.R_bar, s.xbar_h, exp_so3(rng.normal(size=3) * 0.3),
                        rng.normal(size=3) * 0.2, s.v, s.w, s.pan, s.tilt)
        Un, U, _r, B = tt.control_inputs(ts, g)
        assert np.allclose(Un, np.linalg.solve(B, U), rtol=1e-12, atol=1e-12)
