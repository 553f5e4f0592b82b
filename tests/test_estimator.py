"""Estimator: propagation of R̄, x̄_h between frames, and latency replay."""

import numpy as np

from vtrack.companion.estimator.relative_pose import RelativePoseEstimator, Telemetry, propagate
from vtrack.geometry.pantilt import R_F_C
from vtrack.geometry.so3 import exp_so3, log_so3
from vtrack.vehicle.physics.gimbal import GimbalParams, GimbalState, gimbal_step
from vtrack.vehicle.physics.quadrotor import QuadParams, QuadState, step

D = 10.0


def truth(q, g):
    """R̄, x̄_h of a follower over a leader at rest at the origin (L = I frame)."""
    R_IC = q.R @ R_F_C(g.pan, g.tilt)
    x_CL, R_LC = R_IC.T @ (np.zeros(3) - q.x), R_IC.T
    return R_LC, (x_CL - R_LC @ np.array([0, 0, D])) / D


def fly(T, rng, rate=250.0):
    """A manoeuvring follower (random torques, gimbal moving): true states at ``rate``."""
    p = QuadParams()
    q = QuadState(x=np.array([0.5, -0.3, -9.5]), R=exp_so3([0.05, -0.04, 0.3]),
                  v=np.array([0.4, -0.2, 0.1]), w=np.array([0.2, -0.3, 0.4]))
    g, gp = GimbalState(0.1, -0.05), GimbalParams()
    dt = 1e-3
    out = []
    tau = rng.normal(size=3) * 0.3
    for k in range(int(T / dt) + 1):
        if k % int(1 / (rate * dt)) == 0:
            out.append((k * dt, q.copy(), g.copy()))
        q = step(q, -6.5, tau, dt, p)
        g = gimbal_step(g, 0.3, -0.2, dt, gp)
    return out


def tel_of(t, q, g):
    return Telemetry(t, q.v.copy(), q.w.copy(), g.pan, g.tilt, g.pan_rate, g.tilt_rate)


def test_propagation_matches_the_true_relative_pose_over_a_frame_interval():
    rng = np.random.default_rng(0)
    states = fly(0.2, rng)
    R0, x0 = truth(states[0][1], states[0][2])
    est = RelativePoseEstimator(D)
    est.on_telemetry(tel_of(*states[0]))
    est.on_measurement(0.0, R0, x0)
    # telemetry falls on a 4 ms grid: check at the first sample after one 30 Hz frame
    # interval (t = 0.036 s) and at the end (0.2 s, six intervals)
    one_frame = next(t for t, _, _ in states if t >= 1 / 30)
    checked = []
    for t, q, g in states[1:]:
        est.on_telemetry(tel_of(t, q, g))
        if t == one_frame or t == states[-1][0]:
            Rt, xt = truth(q, g)
            R, x = est.estimate(t)
            # one 30 Hz frame interval (and six) of dead reckoning at 250 Hz telemetry
            assert np.linalg.norm(log_so3(R @ Rt.T)) < (2e-3 if t < 0.1 else 1e-2)
            assert np.linalg.norm(x - xt) < (2e-3 if t < 0.1 else 1e-2)
            checked.append(t)
    assert checked == [one_frame, states[-1][0]] and one_frame < 0.04
    # and it really moved: the truth changed far more than the error
    assert np.linalg.norm(log_so3(truth(*states[-1][1:])[0] @ R0.T)) > 0.05


def test_latency_replay_gives_the_same_estimate_as_an_undelayed_frame():
    rng = np.random.default_rng(1)
    states = fly(0.3, rng)
    R0, x0 = truth(states[10][1], states[10][2])  # a frame exposed at t = 0.04
    t_exp = states[10][0]
    a, b = RelativePoseEstimator(D), RelativePoseEstimator(D)
    for i, (t, q, g) in enumerate(states):
        a.on_telemetry(tel_of(t, q, g))
        b.on_telemetry(tel_of(t, q, g))
        if i == 10:
            a.on_measurement(t_exp, R0, x0)  # undelayed
        if i == 22:
            b.on_measurement(t_exp, R0, x0)  # the same frame, 48 ms late
    t_end = states[-1][0]
    Ra, xa = a.estimate(t_end)
    Rb, xb = b.estimate(t_end)
    np.testing.assert_allclose(Ra, Rb, atol=1e-12)
    np.testing.assert_allclose(xa, xb, atol=1e-12)
    assert a.age(t_end) == b.age(t_end) == t_end - t_exp


def test_propagate_is_exact_for_held_inputs():
    """Splitting a held-input step into pieces changes nothing (closed forms)."""
    tel = Telemetry(0.0, np.array([1.0, -0.5, 0.2]), np.array([0.3, 0.1, -0.6]), 0.2, -0.1,
                    0.4, -0.3)
    R, x = exp_so3([0.1, 0.2, -0.1]), np.array([0.05, -0.02, 0.1])
    R1, x1 = propagate(R, x, tel, 0.1, D)
    R2, x2 = R, x
    for _ in range(10):
        R2, x2 = propagate(R2, x2, tel, 0.01, D)
    np.testing.assert_allclose(R1, R2, atol=1e-12)
    np.testing.assert_allclose(x1, x2, atol=1e-12)


def test_propagate_on_floats_is_the_matrix_form():
    """The float form of (25)/(27)/(34) (the companion's hot path) against the matrix form
    as written, over random states, tiny and large steps."""
    from vtrack.companion.estimator.relative_pose import propagate_reference
    from vtrack.geometry.so3 import exp_so3

    rng = np.random.default_rng(3)
    for i in range(300):
        R, x = exp_so3(rng.normal(size=3)), rng.normal(size=3)
        tel = Telemetry(0.0, rng.normal(size=3), rng.normal(size=3) * (1e-7 if i % 4 == 0
                                                                        else 1.0),
                        *rng.uniform(-1.4, 1.4, size=4))
        dt = (0.004, 1e-9, 0.05)[i % 3]
        (R1, x1), (R2, x2) = propagate(R, x, tel, dt, 10.0), propagate_reference(R, x, tel,
                                                                                  dt, 10.0)
        assert np.allclose(R1, R2, atol=1e-13) and np.allclose(x1, x2, atol=1e-13)
