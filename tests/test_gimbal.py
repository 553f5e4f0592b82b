"""Pan-tilt kinematics (8)-(10) and the actuator model."""

import math

import numpy as np
import pytest

from vtrack.geometry.pantilt import J_c, R_F_C, omega_FC_F
from vtrack.geometry.so3 import orthonormality_error, rot_x, rot_y, vee
from vtrack.vehicle.physics.gimbal import GimbalParams, GimbalState, gimbal_step


def test_R_F_C_is_pan_about_x_then_tilt_about_y_and_identity_at_zero():
    np.testing.assert_allclose(R_F_C(0.0, 0.0), np.eye(3))
    for p, t in [(0.3, -0.7), (-1.2, 0.4), (1.0, 1.4)]:
        np.testing.assert_allclose(R_F_C(p, t), rot_x(p) @ rot_y(t), atol=1e-15)
        assert orthonormality_error(R_F_C(p, t)) < 1e-15
    # optical axis (camera z) along body z at zero; tilting moves it towards body x
    assert R_F_C(0.0, 0.5)[:, 2] @ np.array([1.0, 0, 0]) == pytest.approx(math.sin(0.5))


def test_omega_FC_of_eq_9_matches_finite_difference_of_eq_8():
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(50):
        p, t = rng.uniform(-1.4, 1.4, 2)
        pd, td = rng.uniform(-2, 2, 2)
        Rp = R_F_C(p + h * pd, t + h * td)
        Rm = R_F_C(p - h * pd, t - h * td)
        Rdot = (Rp - Rm) / (2 * h)
        S = Rdot @ R_F_C(p, t).T  # (10): Ṙ = S(ω) R
        np.testing.assert_allclose(S, -S.T, atol=1e-7)
        np.testing.assert_allclose(vee(S), omega_FC_F(p, pd, td), atol=1e-7)
        np.testing.assert_allclose(J_c(p) @ [pd, td], omega_FC_F(p, pd, td), atol=1e-15)


def test_gimbal_rates_and_limits():
    gp = GimbalParams(pan_limit=1.0, tilt_limit=0.5, rate_limit=2.0)
    s = GimbalState()
    s = gimbal_step(s, 10.0, -1.0, 0.1, gp)  # pan rate clipped to 2
    assert s.pan == pytest.approx(0.2) and s.pan_rate == pytest.approx(2.0)
    assert s.tilt == pytest.approx(-0.1)
    for _ in range(100):
        s = gimbal_step(s, 2.0, -2.0, 0.01, gp)
    assert s.pan == pytest.approx(1.0) and s.pan_rate == 0.0  # at the limit: no rate
    assert s.tilt == pytest.approx(-0.5) and s.tilt_rate == 0.0
    s2 = gimbal_step(s, float("nan"), float("inf"), 0.01, gp)
    assert (s2.pan, s2.tilt) == (s.pan, s.tilt)


def test_pan_limit_must_respect_assumption_4():
    with pytest.raises(ValueError, match="Assumption 4"):
        GimbalParams(pan_limit=math.pi / 2)
