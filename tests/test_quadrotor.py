"""Rigid-body dynamics (1)-(4), saturation and the rotor map (7)."""

import numpy as np
import pytest

from vtrack.geometry.so3 import orthonormality_error, rpy_to_R
from vtrack.vehicle.physics.quadrotor import (QuadParams, QuadState, _rhs, derivatives,
                                         inputs_to_rotor_speeds, kinetic_energy_rot,
                                         rotor_speeds_to_inputs, saturate, step)

QUIET = QuadParams(force_disturbance_gain=0.0, torque_disturbance_gain=0.0)


def fly(s, u1, tau, T, dt, p):
    for _ in range(int(round(T / dt))):
        s = step(s, u1, tau, dt, p)
    return s


def test_hover_equilibrium_holds_position_for_10_s():
    p = QUIET
    s0 = QuadState(x=np.array([1.0, -2.0, -10.0]))
    s = fly(s0.copy(), -p.mass * p.gravity, np.zeros(3), 10.0, 1e-3, p)
    assert np.max(np.abs(s.x - s0.x)) < 1e-6
    assert np.max(np.abs(s.v)) < 1e-6


def test_hover_holds_with_disturbance_because_tanh_of_zero_is_zero():
    p = QuadParams()
    s = fly(QuadState(), -p.mass * p.gravity, np.zeros(3), 5.0, 1e-3, p)
    assert np.max(np.abs(s.x)) < 1e-6


def test_free_fall_matches_half_g_t_squared():
    p = QUIET
    T = 2.0
    s = fly(QuadState(), 0.0, np.zeros(3), T, 1e-3, p)
    assert s.x[2] == pytest.approx(0.5 * p.gravity * T * T, rel=1e-9)
    assert abs(s.x[0]) < 1e-12 and abs(s.x[1]) < 1e-12
    assert (s.R @ s.v)[2] == pytest.approx(p.gravity * T, rel=1e-9)


def test_free_fall_while_spinning_is_still_free_fall_in_I():
    """Exercises the −S(ω)v term of (2): in I, a tumbling body falls straight down."""
    p = QUIET
    s = QuadState(R=rpy_to_R([0.3, -0.2, 1.0]), w=np.array([2.0, -1.0, 3.0]))
    T = 1.5
    s = fly(s, 0.0, np.zeros(3), T, 1e-3, p)
    assert s.x[2] == pytest.approx(0.5 * p.gravity * T * T, rel=1e-7)
    assert np.max(np.abs(s.x[:2])) < 1e-7


def test_R_stays_orthonormal_and_energy_and_momentum_are_conserved():
    p = QUIET
    s = QuadState(R=rpy_to_R([0.1, 0.2, 0.3]), w=np.array([6.0, -4.0, 9.0]))
    E0 = kinetic_energy_rot(s.w, p)
    h0 = s.R @ (np.asarray(p.inertia) * s.w)  # angular momentum in I
    worst = 0.0
    for k in range(100_000):
        s = step(s, 0.0, np.zeros(3), 1e-3, p)
        if k % 1000 == 0:
            worst = max(worst, orthonormality_error(s.R))
    worst = max(worst, orthonormality_error(s.R))
    assert worst < 1e-9
    assert abs(np.linalg.det(s.R) - 1.0) < 1e-9
    assert kinetic_energy_rot(s.w, p) == pytest.approx(E0, rel=1e-6)
    np.testing.assert_allclose(s.R @ (np.asarray(p.inertia) * s.w), h0, rtol=1e-6, atol=1e-9)


def test_float_core_matches_numpy_reference_form():
    p = QuadParams()
    rng = np.random.default_rng(3)
    for _ in range(20):
        v, w = rng.normal(size=3), rng.normal(size=3) * 2
        R = rpy_to_R(rng.uniform(-1, 1, 3))
        u1, tau = -rng.uniform(0, 20), rng.uniform(-5, 5, 3)
        xd, vd, Rd, wd = derivatives(v, R, w, u1, tau, p)
        J = p.inertia
        c = (p.mass, p.gravity, p.force_disturbance_gain, p.torque_disturbance_gain, *J)
        f = _rhs(*v, R.ravel().tolist(), *w, u1, *tau, c)
        np.testing.assert_allclose(f[0], xd, atol=1e-12)
        np.testing.assert_allclose(f[1], vd, atol=1e-12)
        np.testing.assert_allclose(np.reshape(f[2], (3, 3)), Rd, atol=1e-12)
        np.testing.assert_allclose(f[3], wd, atol=1e-12)


def test_disturbance_drags_velocity_and_rates_down():
    p = QuadParams(gravity=0.0)
    s = fly(QuadState(v=np.array([1.0, 0, 0]), w=np.array([0, 0, 1.0])), 0.0, np.zeros(3),
            1.0, 1e-3, p)
    assert 0.0 < s.v[0] < 1.0 and 0.0 < s.w[2] < 1.0


def test_saturation_as_in_section_5():
    p = QuadParams()
    assert saturate(-50.0, [0, 0, 0], p)[0] == -20.0
    assert saturate(3.0, [0, 0, 0], p)[0] == 0.0  # rotors cannot push down
    np.testing.assert_array_equal(saturate(-1.0, [9.0, -9.0, 1.0], p)[1], [5.0, -5.0, 1.0])
    # and the integrator applies it
    s = step(QuadState(), -100.0, np.zeros(3), 0.01, QUIET)
    assert s.v[2] == pytest.approx((-20.0 / 0.6 + 9.81) * 0.01, rel=1e-9)


def test_rotor_map_both_ways():
    p = QuadParams()
    w = np.array([400.0, 410.0, 395.0, 405.0])
    u = rotor_speeds_to_inputs(w, p)
    assert u[0] == pytest.approx(-p.rotor_b * np.sum(w ** 2))
    back, ok = inputs_to_rotor_speeds(u, p)
    assert ok
    np.testing.assert_allclose(back, w, rtol=1e-9)
    hover, ok = inputs_to_rotor_speeds([-p.mass * p.gravity, 0, 0, 0], p)
    assert ok and np.allclose(hover, hover[0])
    _, ok = inputs_to_rotor_speeds([-1.0, 5.0, 0, 0], p)  # more roll torque than thrust allows
    assert not ok
