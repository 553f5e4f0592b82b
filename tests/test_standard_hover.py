"""The standard link's hover-thrust estimator (vtrack/companion/standard.py
HoverThrustEstimator, PX4's mc_hover_thrust_estimator): pure, on the SITL airframe's own
thrust model (linear 0..thrust_max, so T_h = m g / thrust_max) with IMU noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vtrack import config as scn
from vtrack.companion.standard import HoverThrustEstimator, px4_thrust

G = 9.81


def _airframe():
    v = scn.load("leader-follow").vehicle
    return v.mass_kg, v.thrust_max_n


def _fly(est, true_hover, n, rng, dt=0.02, noise=0.4, outliers=0.0, t0=0):
    """n IMU samples at 1/dt Hz: commands around hover (a climb, a descent, the law's
    wiggle), the specific force g T / T_h + noise; returns the estimates."""
    xs = []
    for k in range(t0, t0 + n):
        T = true_hover * (1.0 + 0.3 * math.sin(0.7 * k * dt) + 0.05 * rng.standard_normal())
        f = G * T / true_hover + noise * rng.standard_normal()
        if outliers and rng.random() < outliers:
            f += rng.choice([-1, 1]) * 40.0  # a bump, a landing-gear knock
        est.update(T, f, dt)
        xs.append(est.x)
    return np.array(xs)


def test_converges_to_the_airframe_hover_from_a_wrong_start():
    m, tmax = _airframe()
    true = m * G / tmax  # 0.294 for the seed's 0.6 kg and 20 N
    est = HoverThrustEstimator(hover0=0.5, std0=0.1, gravity=G)
    assert not est.valid
    xs = _fly(est, true, 1000, np.random.default_rng(1))  # 20 s at 50 Hz
    assert abs(est.x - true) < 0.003, (est.x, true)
    assert est.valid and est.std < 0.01
    assert abs(xs[-250:] - true).max() < 0.006  # settled over the last 5 s
    # what the thrust map then gives: the force the law asked for
    u1 = -m * G * 1.2
    assert px4_thrust(u1, m, G, est.x) * tmax == pytest.approx(-u1, rel=0.01)


def test_outliers_are_gated_not_fused():
    m, tmax = _airframe()
    true = m * G / tmax
    est = HoverThrustEstimator(hover0=0.35, std0=0.1, gravity=G)
    _fly(est, true, 1500, np.random.default_rng(2), outliers=0.05)
    assert est.rejected > 30  # most of the 75 knocks never reach the state
    assert abs(est.x - true) < 0.005, est.x


def test_follows_a_change_of_hover_thrust():
    """A heavier payload (hover 0.294 → 0.35): the signed innovations stay one-sided, the
    variance is bumped, and the estimate moves to the new hover within seconds."""
    est = HoverThrustEstimator(hover0=0.294, std0=0.1, gravity=G)
    rng = np.random.default_rng(3)
    _fly(est, 0.294, 1000, rng)
    assert abs(est.x - 0.294) < 0.004 and est.std < 0.01
    xs = _fly(est, 0.35, 1000, rng, t0=1000)
    assert est.bumps > 0
    assert abs(xs[-250:] - 0.35).max() < 0.008, xs[-250:].min()


def test_saturated_or_nonfinite_samples_are_skipped():
    est = HoverThrustEstimator(hover0=0.3)
    x0, P0 = est.x, est.P
    assert not est.update(1.0, 30.0, 0.02)  # a saturated command says nothing of T_h
    assert not est.update(0.0, 0.0, 0.02)
    assert not est.update(0.3, float("nan"), 0.02)
    assert est.x == x0 and est.skipped == 3 and est.P >= P0
    with pytest.raises(ValueError):
        HoverThrustEstimator(hover0=1.5)
