"""controller.feedforward (issue 15): the known terms, their fade, the sources.

The estimator runs for real (RelativePoseEstimator fed telemetry at 250 Hz and frames at
30 Hz of a leader seen from a hovering follower); no mocks.
"""

import dataclasses
import math

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.control import feedforward as ffm
from vtrack.companion.control.ff_sources import LeaderFeedForward, TrackFeedForward
from vtrack.companion.control.leader_follower import Gains, LFState, auxiliary, control_inputs
from vtrack.companion.control import trajectory_tracker as tt
from vtrack.companion.estimator.desired_rates import DesiredRates, desired_rates
from vtrack.companion.estimator.relative_pose import RelativePoseEstimator, Telemetry
from vtrack.geometry.pantilt import R_F_C
from vtrack.geometry.so3 import exp_so3, rot_z


# ------------------------------------------------------------------ pure pieces

def test_ramp_and_confidence_fade_on_age_first_frames_and_mismatch():
    lim = ffm.FadeLimits()
    assert ffm.confidence(0.0, 100, 0.0, lim) == 1.0
    assert ffm.confidence(lim.age_zero_s, 100, 0.0, lim) == 0.0  # pattern lost
    assert ffm.confidence(0.0, lim.frames_zero, 0.0, lim) == 0.0  # first frames
    assert ffm.confidence(0.0, 100, lim.mismatch_zero_m_s, lim) == 0.0  # stop / sharp turn
    assert ffm.confidence(0.0, 100, math.inf, lim) == 0.0  # nothing compared yet
    mid = ffm.confidence(0.5 * (lim.age_full_s + lim.age_zero_s), 100, 0.0, lim)
    assert 0.4 < mid < 0.6
    ages = np.linspace(0, 1, 50)
    c = [ffm.confidence(a, 100, 0.0, lim) for a in ages]
    assert all(b <= a for a, b in zip(c, c[1:]))  # monotone in the age


def test_none_mode_is_the_law_as_printed():
    g = Gains()
    rng = np.random.default_rng(3)
    s = LFState(exp_so3(rng.normal(0, 0.1, 3)), rng.normal(0, 0.05, 3), rng.normal(0, 0.3, 3),
                rng.normal(0, 0.1, 3), 0.1, -0.05)
    ff = ffm.leader_follow_terms("none", [1.0, 0, 0], [0, 0, 0.1], 1.0, np.eye(3),
                                 [0.1, 0, 0.5])
    assert not ff.a.any() and not ff.w.any()
    Un0 = control_inputs(s, g)[0]
    Un1 = control_inputs(dataclasses.replace(s, ff=ff), g)[0]
    assert np.array_equal(Un0, Un1)


def test_velocity_term_enters_r_p_and_the_rotation_term_U():
    g = Gains(feedforward="velocity")
    s = LFState(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0, 0.0)
    R_I_C = R_F_C(0.0, 0.0)  # level body, gimbal at zero
    v_L, w_L = np.array([0.5, 0.2, 0.0]), np.array([0.0, 0.0, 0.05])
    ff = ffm.leader_follow_terms("velocity", v_L, w_L, 1.0, R_I_C, None)
    r_p0 = auxiliary(s, g)[3]
    r_p1 = auxiliary(dataclasses.replace(s, ff=ff), g)[3]
    assert np.allclose(r_p1 - r_p0, R_I_C.T @ v_L)  # (36'): the leader velocity in C
    U0 = control_inputs(s, g)[1]
    U1 = control_inputs(dataclasses.replace(s, ff=ff), g)[1]
    # (57'): U's rotational block loses L_ω ω_IL^C (L_ω = I at e_θ = 0), the velocity
    # term moves it through −k_r r
    assert np.allclose(U1[3:] - U0[3:], -R_I_C.T @ w_L)
    assert np.allclose(U1[:3] - U0[:3], -g.kr * R_I_C.T @ v_L)
    half = ffm.leader_follow_terms("velocity", v_L, w_L, 0.5, R_I_C, None)
    assert np.allclose(half.a, 0.5 * ff.a) and np.allclose(half.w, 0.5 * ff.w)


def test_delta_offset_cancels_at_rest_and_is_an_inertial_vector():
    """At rest δ̄_I settles on R_F^I δ, and a = −R_I^C δ̄_I cancels R_F^C δ of (36): the
    equilibrium r_p = 0 then has x̄_h = 0 instead of −R_F^C δ/k_p (ERRATA E4)."""
    g = Gains(feedforward="velocity+delta")
    R_I_F = rot_z(0.7) @ exp_so3(np.array([0.05, -0.03, 0.0]))
    pan, tilt = 0.2, -0.1
    src = LeaderFeedForward()
    for k in range(3000):  # 30 s at 100 Hz, no estimator: only δ̄ acts
        ff = src.step(g, 0.01 * k, None, R_I_F, pan, tilt)
    s = LFState(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), pan, tilt, ff)
    r_p = auxiliary(s, g)[3]
    assert np.allclose(r_p, 0.0, atol=1e-5)
    # a body rotation moves the term as an inertial vector (the coupling of B̄ survives)
    R2 = R_I_F @ exp_so3(np.array([0.3, 0.0, 0.0]))
    ff2 = src.step(g, 30.0 + 1e-3, None, R2, pan, tilt)
    R_I_C2 = R2 @ R_F_C(pan, tilt)
    assert np.allclose(ff2.a, -R_I_C2.T @ src.dbar.y)
    assert np.linalg.norm(ff2.a + R_F_C(pan, tilt).T @ np.asarray(g.delta)) > 0.1


def test_tracker_velocity_and_delta_terms():
    g = Gains(feedforward="velocity+delta", delta=(0.5, 0.0, 0.5))
    v_d_F = np.array([1.0, 0.0, 0.0])
    ff = ffm.tracking_terms("velocity+delta", v_d_F, np.zeros(3), 1.0, np.eye(3),
                            np.asarray(g.delta))
    s = tt.TTState(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), v_d_F, np.zeros(3), 0.0,
                   0.0, np.eye(3), ff)
    _e_p, _e, _L, _R, r, _B = tt.auxiliary(s, g)
    assert np.allclose(r[:3], 0.0)  # flying the desired velocity on the path: r_p = 0


def test_slew_and_lowpass():
    y = None
    for _ in range(10):
        y = ffm.slew(y, [1.0, 0, 0], 0.1, up=0.5, down=2.0)
    assert np.isclose(y[0], 0.5)  # 10 × 0.1 s at 0.5 m/s²
    y = ffm.slew(y, [0.0, 0, 0], 0.1, up=0.5, down=2.0)
    assert np.isclose(y[0], 0.3)
    assert np.allclose(ffm.lowpass(None, [2.0, 0, 0], 0.0), 0.0)  # starts from zero
    z = None
    for _ in range(1000):
        z = ffm.lowpass(z, [2.0, 0, 0], 0.01, tau=1.0)
    assert np.isclose(z[0], 2.0 * (1 - math.exp(-10)), rtol=1e-9)
    assert not ffm.clip_norm([np.nan, 0, 0], 1.0).any()


def test_disturbance_observer_follows_a_constant_force():
    """(2) with a constant N1/m: d̂ of dob_step converges to it (first-order, τ)."""
    tau, dt, m = 0.5, 0.004, 0.6
    d_true = np.array([-0.6, 0.2, 0.1])
    v, w = np.zeros(3), np.array([0.0, 0.0, 0.2])
    u1 = -m * 9.81
    z, d, f_prev = None, np.zeros(3), np.zeros(3)
    for k in range(int(5.0 / dt)):
        z, d = ffm.dob_step(z, d, f_prev, v, dt if k else 0.0, tau)  # z_k, d̂_k from v_k
        f_prev = ffm.known_acceleration(v, w, u1, np.eye(3), m, 9.81)
        v = v + dt * (f_prev + d_true)  # (2) with N1/m = d_true
    assert np.allclose(d, d_true, atol=1e-3)


# ------------------------------------------------------------------ the leader's velocity

def _fly(v_of_t, frames_ok, T, d=10.0, probe=None, g=None):
    """A hovering follower (level, gimbal at zero) over a leader moving at v_of_t(t) in I;
    frames at 30 Hz when frames_ok(t); the estimator and the feed-forward's sources as
    the companion runs them.  Returns (t, fed v (I), c, true v) per 4 ms."""
    est = RelativePoseEstimator(d, gain=0.04, drift_gain=0.005, spread_s=2 / 30)
    src = LeaderFeedForward()
    g = Gains(feedforward="velocity") if g is None else g
    R_I_F = np.eye(3)
    R_I_C = R_I_F @ R_F_C(0.0, 0.0)
    x_C, x_L = np.array([0.0, 0.0, -d]), np.zeros(3)
    dt, next_frame, out = 1 / 250, 0.0, []
    for k in range(int(T / dt) + 1):
        t = k * dt
        est.on_telemetry(Telemetry(t, np.zeros(3), np.zeros(3), 0.0, 0.0))
        if t + 1e-9 >= next_frame:
            next_frame += 1 / 30
            if frames_ok(t):
                xh = (R_I_C.T @ (x_L - x_C) - np.array([0.0, 0.0, d])) / d  # (15), (30)
                est.on_measurement(t, np.eye(3), xh)
        f = src.step(g, t, est, R_I_F, 0.0, 0.0)
        out.append((t, src.fed.v.copy(), f.weight, np.asarray(v_of_t(t), float)))
        if probe is not None:
            probe(t, src, R_I_C)
        x_L = x_L + np.asarray(v_of_t(t), float) * dt
    return out


def _max_fed(out, t0, t1):
    return max(float(np.linalg.norm(v)) for t, v, _c, _vt in out if t0 <= t < t1)


V = np.array([0.5, 0.2, 0.0])


def test_the_leader_velocity_is_learnt_and_fed_in_gradually():
    out = _fly(lambda t: V, lambda t: True, 10.0)
    assert _max_fed(out, 0.0, 0.15) == 0.0  # the first 5 frames: nothing fed
    err = [float(np.linalg.norm(v - vt)) for t, v, _c, vt in out if t >= 7.0]
    assert max(err) < 0.02  # m/s, of 0.54
    fed = np.array([np.linalg.norm(v) for _t, v, _c, _vt in out])
    assert np.max(np.diff(fed)) <= ffm.FadeLimits().accel_up_m_s2 / 250 + 1e-9  # slew


def test_pattern_lost_the_velocity_fades_and_is_not_fed_stale_after_reacquisition():
    # lost for 2 s; the leader stops while unseen, and stays stopped
    out = _fly(lambda t: V if t < 11 else np.zeros(3), lambda t: not (10 <= t < 12), 20.0)
    lim = ffm.FadeLimits()
    t_gone = 10.0 + lim.age_zero_s + float(np.linalg.norm(V)) / lim.accel_down_m_s2 + 0.05
    assert _max_fed(out, t_gone, 12.0) == 0.0  # gone within ≈ 0.7 s of the last frame
    # re-acquired: never the stale 0.54 m/s (the drift rates ring while they re-learn)
    assert _max_fed(out, 12.0, 20.0) < 0.2
    assert _max_fed(out, 18.0, 20.0) < 0.1


def test_leader_velocity_for_the_visibility_limiter_is_in_C_and_never_stale():
    """controller.visibility.leader_motion (roa10): "estimate" is v̂_L unfaded, in C, while
    the frames are fresh, and None from age_zero_s after the last frame; "fed" is what
    the feed-forward feeds, in C; "none" is None."""
    seen = []
    _fly(lambda t: V, lambda t: t < 8.0, 9.0,
         probe=lambda t, src, R: seen.append((t, src.leader_velocity_C("estimate", R),
                                              src.leader_velocity_C("fed", R),
                                              src.leader_velocity_C("none", R),
                                              R.T @ src.fed.v, R.T @ V,
                                              src.reserve_m_s("estimate", 1.0),
                                              src.reserve_m_s("none", 1.0))))
    lim = ffm.FadeLimits()
    for t, est_C, fed_C, none_C, fed_ref, v_C, res, res_none in seen:
        assert none_C is None
        assert res_none == 1.0  # "none": the whole bound is a reserve
        if t < 0.15:  # the first frames: nothing known, all of it
            assert res == 1.0
        if 7.0 <= t < 8.0:  # learnt and confident: (almost) nothing left to reserve
            assert res < 0.05
        np.testing.assert_allclose(fed_C, fed_ref)
        if 6.0 <= t < 8.0:  # learnt: the estimate is the leader's velocity in C
            assert np.linalg.norm(est_C - v_C) < 0.03
        if t > 8.0 + lim.age_zero_s + 0.04:  # frames gone: no stale velocity
            assert est_C is None
    # early on the estimate leads the fed velocity (which slews up at accel_up_m_s2)
    early = [(t, e, f) for t, e, f, *_ in seen if 1.0 <= t < 1.5 and e is not None]
    assert early and all(np.linalg.norm(e) > np.linalg.norm(f) for _t, e, f in early)


def test_a_leader_that_stops_fades_the_feed_forward():
    out = _fly(lambda t: V if t < 10 else np.zeros(3), lambda t: True, 16.0)
    assert _max_fed(out, 9.5, 10.0) > 0.5
    # in view, the fade runs at accel_down_seen (the law acts on each change of it): of the
    # 0.54 m/s the stop made stale, < 0.2 once the mismatch has shown the stop (≈ 0.2 s)
    # and the slew has taken the rest
    lim = ffm.FadeLimits()
    t_02 = 10.0 + 0.2 + (float(np.linalg.norm(V)) - 0.2) / lim.accel_down_seen_m_s2
    assert _max_fed(out, t_02, 16.0) < 0.2
    assert _max_fed(out, 14.0, 16.0) < 0.1
    # and never faster than that while the frames are fresh
    fed = np.array([np.linalg.norm(v) for _t, v, _c, _vt in out])
    assert np.min(np.diff(fed)) >= -lim.accel_down_seen_m_s2 / 250 - 1e-9


def test_a_dithering_confidence_moves_the_fed_velocity_at_most_at_the_seen_rate():
    """The SITL re-acquire flight's τ_y burst (issue 15): with fresh frames, c dipping
    1 → 0.88 and back (the mismatch ramp on the innovations' noise) moved the fed velocity
    at the fast 2 m/s² (0.4 rad/s of ω_n per 10 ms tick through k_r/δ3, where 5 N·m gives
    0.125).  Fresh frames: at most ``accel_down_seen_m_s2``; ageing frames (the pattern
    being lost): the fast fade still."""
    from vtrack.companion.control.ff_sources import _Fed
    lim = ffm.FadeLimits()
    dt, v = 0.01, np.array([0.5, 0.0, 0.0])
    for seen, rate in ((True, lim.accel_down_seen_m_s2), (False, lim.accel_down_m_s2)):
        f = _Fed(lim)
        f.v = v.copy()
        f.t = 0.0
        out = [f.step(k * dt, v, np.zeros(3), 0.88 if k % 7 < 3 else 1.0, seen)[0][0]
               for k in range(1, 60)]
        steps = np.diff([v[0]] + out)
        assert np.min(steps) == pytest.approx(-rate * dt)  # the dips hit the limit ...
        assert np.min(steps) >= -rate * dt - 1e-12  # ... and no more
    assert lim.accel_down_seen_m_s2 < lim.accel_down_m_s2


OBS = Gains(feedforward="velocity", velocity_observer=(0.25, 0.03))  # roa11


def test_the_observer_relearns_a_stop_and_a_restart_within_a_second():
    """controller.feedforward_velocity_observer (roa11): the feed-forward's own observer
    [α, β] = [0.25, 0.03] (ζ 0.72) has v̂_L within 0.03 m/s of a leader that stopped or
    set off again 1 s before; the law's estimator's drift (ζ 0.28) is still 0.05 m/s or more
    off then.  What is fed keeps its slew limits, so it is never the stale velocity faster
    than the fade allows; the law's estimator is not touched (its drift is its own), and
    controller.visibility's leader motion and reserve still read that estimator."""
    v_of_t = lambda t: V if t < 8 or t >= 12 else np.zeros(3)  # noqa: E731
    seen = {}

    def probe(t, src, R):
        for tk in (9.0, 13.0):
            if abs(t - tk) < 1e-6:
                seen[tk] = (src.vel.v_L_I.copy(), src.vel.obs is not None)
                # controller.visibility keeps reading the law's estimator (its drift, and
                # its confidence for the reserve), not the observer
                np.testing.assert_allclose(src.leader_velocity_C("estimate", R),
                                           R.T @ src.vel_vis.v_L_I)
                assert src.reserve_m_s("estimate", 1.0) == pytest.approx(
                    1.0 - src.vel_vis.weight)
    _fly(v_of_t, lambda t: True, 14.0, g=OBS, probe=probe)
    base = {}
    _fly(v_of_t, lambda t: True, 14.0,
         probe=lambda t, src, _R: base.update({tk: src.vel.v_L_I.copy() for tk in (9.0, 13.0)
                                               if abs(t - tk) < 1e-6}))
    for tk in (9.0, 13.0):
        v_true = v_of_t(tk)
        assert seen[tk][1]  # the observer is the source
        assert np.linalg.norm(seen[tk][0] - v_true) < 0.03
        assert np.linalg.norm(base[tk] - v_true) > 0.05
    out = _fly(v_of_t, lambda t: True, 14.0, g=OBS)
    lim = ffm.FadeLimits()
    t_02 = 8.0 + 0.2 + (float(np.linalg.norm(V)) - 0.2) / lim.accel_down_seen_m_s2
    assert _max_fed(out, t_02, 12.0) < 0.2  # the stop: as fast as without the observer
    assert _max_fed(out, 11.0, 12.0) < 0.02


def test_the_observer_fades_a_lost_pattern_and_restarts_with_the_estimator():
    """The stale-velocity rules hold with the observer: gone ≈ 0.7 s after the last frame,
    never the stale 0.54 m/s after re-acquisition; a fresh estimator (a search) gives a
    fresh observer."""
    out = _fly(lambda t: V if t < 11 else np.zeros(3), lambda t: not (10 <= t < 12), 20.0,
               g=OBS)
    lim = ffm.FadeLimits()
    t_gone = 10.0 + lim.age_zero_s + float(np.linalg.norm(V)) / lim.accel_down_m_s2 + 0.05
    assert _max_fed(out, t_gone, 12.0) == 0.0
    assert _max_fed(out, 12.0, 20.0) < 0.2
    assert _max_fed(out, 14.0, 20.0) < 0.05
    src = LeaderFeedForward()
    e1, e2 = (RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005) for _ in range(2))
    for e in (e1, e2):
        e.on_telemetry(Telemetry(0.0, np.zeros(3), np.zeros(3), 0.0, 0.0))
        e.on_measurement(0.0, np.eye(3), np.zeros(3))
    src.step(OBS, 0.0, e1, np.eye(3), 0.0, 0.0)
    o1 = src.vel.obs
    src.step(OBS, 0.01, e2, np.eye(3), 0.0, 0.0)
    assert src.vel.obs is not o1 and src.vel.obs.est.valid


def test_the_recovery_test_gives_the_confidence_back_once_the_frames_agree():
    """controller.feedforward_recovery_frames N (roa11): after a stop the mismatch's peak
    is held (decaying over 1 s) and the confidence stays down while the innovations
    ring; with N = 10 it is back as soon as 10 frames in a row agree with the estimate,
    and never while they do not (the first frames after the stop: c = 0)."""
    v_of_t = lambda t: V if t < 8 else np.zeros(3)  # noqa: E731
    cs = {}
    for n in (0, 10):
        g = dataclasses.replace(OBS, recovery_frames=n)
        out = _fly(v_of_t, lambda t: True, 12.0, g=g)
        cs[n] = [(t, c) for t, _v, c, _vt in out]
    after = lambda n, t0, t1: [c for t, c in cs[n] if t0 <= t < t1]  # noqa: E731
    assert max(after(10, 8.2, 8.5)) == 0.0 == max(after(0, 8.2, 8.5))  # the stop: faded
    back = lambda n: next(t for t, c in cs[n] if t > 8.2 and c == 1.0)  # noqa: E731
    assert back(10) < back(0) - 0.3
    assert back(10) < 9.3


@pytest.mark.parametrize("gamma", [0.0, 0.002])
def test_the_observer_follows_a_ramp_with_an_acceleration_state(gamma):
    """[α, β, γ] (roa11): a leader speeding up at 0.5 m/s² for 1.6 s; in the ramp's last
    0.6 s the α-β observer lags by a constant ≈ 0.13 m/s, the α-β-γ one by < 0.03 m/s (it
    pays for it after the ramp: ≈ 0.1 m/s of overshoot while the acceleration unlearns)."""
    ramp_v = lambda t: V / np.linalg.norm(V) * min(max(t - 6.0, 0.0) * 0.5, 0.8)  # noqa: E731
    g = Gains(feedforward="velocity", velocity_observer=(0.25, 0.03, gamma))
    errs = []
    _fly(ramp_v, lambda t: True, 7.6, g=g,
         probe=lambda t, src, _R: errs.append(np.linalg.norm(src.vel.v_L_I - ramp_v(t)))
         if 7.0 <= t < 7.6 else None)
    if gamma == 0.0:
        assert 0.1 < min(errs) and max(errs) < 0.16
    else:
        assert max(errs) < 0.03


def test_the_roa11_keys_default_to_the_behaviour_before_and_are_validated():
    for name in ("leader-follow", "leader-follow-ff", "track-circle", "track-circle-ff"):
        c = scenario.load(name).controller
        assert c.feedforward_velocity_observer == [] and c.feedforward_recovery_frames == 0
        assert c.feedforward_fade_up_m_s2 == ffm.FadeLimits().accel_up_m_s2 == 0.25
    sc = scenario.load("leader-follow-ff")
    t, _ = scenario.load_table("leader-follow-ff")
    t["controller"].update(feedforward_velocity_observer=[0.25, 0.03],
                           feedforward_recovery_frames=10, feedforward_fade_up_m_s2=0.6)
    g = Gains.from_scenario(scenario.parse(t))
    assert (g.velocity_observer, g.recovery_frames, g.fade_up) == ((0.25, 0.03), 10, 0.6)
    ff = LeaderFeedForward()
    ff.step(g, 0.0, RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005), np.eye(3),
            0.0, 0.0)
    assert ff.fed.lim.accel_up_m_s2 == 0.6 and ff.vel.recovery_frames == 10
    assert ff.vel.observer_gains == (0.25, 0.03)
    g0 = Gains.from_scenario(sc)
    assert (g0.velocity_observer, g0.recovery_frames, g0.fade_up) == ((), 0, 0.25)
    for key, bad in (("feedforward_velocity_observer", [0.0, 0.03]),
                     ("feedforward_velocity_observer", [0.25]),
                     ("feedforward_recovery_frames", -1), ("feedforward_fade_up_m_s2", 0.0)):
        t, _ = scenario.load_table("leader-follow-ff")
        t["controller"][key] = bad
        with pytest.raises(scenario.ScenarioError, match=key):
            scenario.parse(t)


# ------------------------------------------------------------------ desired rates

def _circle_track(noise=0.0, seed=0, T=20.0, rate=30.0):
    """Desired frames of the track-circle path, as ideal (or noisy) measurements."""
    from vtrack.ladder.model_tracking import _ideal_track, desired_path
    sc = scenario.load("track-circle")
    x_Cs = np.array(sc.reference.position_m, dtype=float)
    d_star = -float(x_Cs[2])
    trk = _ideal_track(desired_path(sc), sc, T, x_Cs, rot_z(sc.reference.yaw_rad), d_star)
    if noise:
        rng = np.random.default_rng(seed)
        trk = dataclasses.replace(trk, xbar_dh=trk.xbar_dh + rng.normal(0, noise,
                                                                          trk.xbar_dh.shape))
    return sc, trk, d_star


def test_desired_rates_recover_the_path_velocity_from_noisy_frames():
    sc, trk, d_star = _circle_track(noise=7e-4)  # 4 cm at d* = 60 m, per frame
    v_Cd, w_Cd = desired_rates(trk.t_s, trk.R_bar_d, trk.xbar_dh, d_star)
    from vtrack.ladder.model_tracking import desired_path, desired_pose
    path = desired_path(sc)
    errs, werr = [], []
    for k in range(30, len(trk.t_s) - 30):
        t = trk.t_s[k]
        xd, Rd, pd, td, vd = desired_pose(path, sc, t)
        R_I_Cd = Rd @ R_F_C(pd, td)
        errs.append(np.linalg.norm(R_I_Cd @ v_Cd[k] - vd))  # m/s, in I
        werr.append(np.linalg.norm(np.cross(R_I_Cd @ w_Cd[k], [0.0, 0.0, 1.0])))
    assert np.sqrt(np.mean(np.square(errs))) < 0.06  # of 1 m/s
    assert max(werr) < 0.01  # the desired camera turns about the vertical only
    yaw_rate = np.mean([(R_F_C(0, 0) @ w)[2] for w in w_Cd[30:-30]])
    assert abs(abs(yaw_rate) - sc.trajectory.speed_m_s / sc.trajectory.radius_m) < 2e-3


def test_desired_rates_weight_is_zero_outside_the_sequence_and_ramps_at_its_end():
    _sc, trk, d_star = _circle_track(T=5.0)
    dr = DesiredRates.of(trk, d_star)
    end = float(trk.t_s[-1])
    assert dr.at(-0.1)[2] == 0.0 and dr.at(end + 0.01)[2] == 0.0
    assert dr.at(end / 2)[2] == 1.0
    assert 0.0 < dr.at(end - 0.25)[2] < 1.0


def test_track_feed_forward_fades_with_a_stale_live_estimate():
    sc, trk, d_star = _circle_track(T=6.0)
    g = Gains(feedforward="velocity")
    src = TrackFeedForward()
    R_I_F = np.eye(3)
    Rbd, xdh = trk.at(2.0)
    ff = None
    for k in range(300):
        t = 0.01 * k
        ff = src.step(g, t, trk, d_star, Rbd, Rbd, 0.0, 0.0, R_I_F, age_s=0.0)
    assert ff.weight == 1.0 and np.linalg.norm(src.fed.v) > 0.5
    ff = src.step(g, 3.0, trk, d_star, Rbd, Rbd, 0.0, 0.0, R_I_F, age_s=1.0)
    assert ff.weight == 0.0


# ------------------------------------------------------------------ scenarios

def test_feedforward_scenarios_and_the_schema():
    lf, tc = scenario.load("leader-follow-ff"), scenario.load("track-circle-ff")
    assert lf.controller.feedforward == tc.controller.feedforward == "velocity+delta"
    # the seed-reproduction scenarios keep the law as printed
    for name in ("leader-follow", "track-circle", "record-circle"):
        c = scenario.load(name).controller
        assert c.feedforward == "none" and c.disturbance_observer_tau_s == 0.0
    assert scenario.load("leader-follow").controller.gravity_feedforward is False
    table, _ = scenario.load_table("leader-follow")
    table["controller"]["feedforward"] = "velocity+gravity"
    with pytest.raises(scenario.ScenarioError, match="controller.feedforward: must be one of"):
        scenario.parse(table)


# ------------------------------------------------------------------ the companion

@pytest.fixture(scope="module")
def sc():
    return scenario.load("leader-follow-ff")


from test_companion_core import Bench, make, reference  # noqa: E402,F401  (the core's harness)


def test_companion_state_reports_the_feed_forward_and_fades_it_when_vision_is_lost(sc,
                                                                                   reference):
    import json

    from vtrack.wire.records import CompanionState

    c = make(sc, reference)
    b = Bench(c)
    assert c.command("follow").ok
    b.run(4.0)
    assert c.mode == "following"
    st = c.state().to_dict()
    ff = st["feedforward"]
    assert ff["mode"] == "velocity+delta" and ff["weight"] == 1.0
    # the scripted leader stands still in the image: no velocity learnt, none fed
    assert np.linalg.norm(ff["leader_velocity_m_s"]) < 0.02
    assert np.linalg.norm(ff["fed_velocity_m_s"]) < 0.02
    back = CompanionState.from_dict(json.loads(json.dumps(st)))
    assert back.feedforward == ff
    b.vision = False
    b.run(0.5)
    assert c.state().feedforward["weight"] == 0.0  # lost: nothing fed


def test_velocity_estimate_block_of_summary_json(sc):
    from vtrack.ladder.summary import velocity_estimate
    truth = [{"t": 0.1 * k, "v_IL_I": [0.5, 0.0, 0.0]} for k in range(500)]
    states = [{"t": 0.1 * k, "feedforward": {"leader_velocity_m_s": [0.5, 0.03, 0.0]}}
              for k in range(500)]
    e = velocity_estimate(states, truth, sc)
    assert e["window_s"] == pytest.approx([20.0, 49.9]) and abs(e["samples"] - 300) <= 1
    assert e["velocity_error_rms_m_s"] == pytest.approx(0.03)
    none = velocity_estimate([{"t": 1.0}], truth, sc)
    assert none["velocity_error_rms_m_s"] is None and "no velocity estimate" in none["note"]


def test_position_error_limit_clips_what_the_law_sees_and_is_off_by_default():
    from vtrack.companion.control.leader_follower import seen_error
    x = np.array([0.0, 0.3, 0.4])  # ‖x̄_h‖ = 0.5: 5 m at d* = 10 m
    assert np.array_equal(seen_error(x, Gains()), x)
    g = Gains(position_error_limit=0.05)
    assert np.allclose(seen_error(x, g), 0.1 * x)
    assert np.array_equal(seen_error(0.01 * x, g), 0.01 * x)  # inside: the seed's law
    s = LFState(np.eye(3), x, np.zeros(3), np.zeros(3), 0.0, 0.0)
    r_p = auxiliary(s, g)[3]
    assert np.linalg.norm(r_p - R_F_C(0.0, 0.0).T @ np.asarray(g.delta)) == \
        pytest.approx(g.kp * 0.05)  # approached at ≤ k_p L
    assert scenario.load("leader-follow-ff").controller.position_error_limit == 0.0


def test_position_error_limit_widens_while_the_feedforward_is_faded():
    """controller.position_error_limit_speed_m_s V: L' = L + (1 − c) V / k_p, so a faded
    (or absent) leader velocity no longer caps the follower's own speed at k_p L."""
    from vtrack.companion.control.feedforward import FeedForward
    from vtrack.companion.control.leader_follower import fed_weight, seen_error
    x = np.array([0.0, 0.3, 0.4])
    g = Gains(position_error_limit=0.05, position_error_limit_speed=1.0,
              feedforward="velocity+delta")
    L = lambda c: float(np.linalg.norm(seen_error(x, g, c)))  # noqa: E731
    assert L(1.0) == pytest.approx(0.05)
    assert L(0.0) == pytest.approx(0.05 + 1.0 / g.kp)
    assert L(0.5) == pytest.approx(0.05 + 0.5 / g.kp)
    assert np.array_equal(seen_error(0.01 * x, g, 0.0), 0.01 * x)  # inside: unchanged
    off = dataclasses.replace(g, position_error_limit_speed=0.0)  # the default: as before
    assert float(np.linalg.norm(seen_error(x, off, 0.0))) == pytest.approx(0.05)
    s = LFState(np.eye(3), x, np.zeros(3), np.zeros(3), 0.0, 0.0,
                FeedForward(weight=0.25))
    assert fed_weight(s, g) == 0.25
    assert fed_weight(s, dataclasses.replace(g, feedforward="none")) == 0.0
    assert fed_weight(dataclasses.replace(s, ff=None), g) == 0.0
    r_p = auxiliary(s, g)[3]  # the law sees it: k_p L' of relative velocity
    assert np.linalg.norm(r_p - R_F_C(0.0, 0.0).T @ np.asarray(g.delta) - s.ff.a) == \
        pytest.approx(g.kp * 0.05 + 0.75)
    sc = scenario.load("leader-follow-ff")
    assert sc.controller.position_error_limit_speed_m_s == 0.0
    assert Gains.from_scenario(sc).position_error_limit_speed == 0.0


def test_fade_mismatch_key_reaches_the_confidence_and_is_validated():
    """controller.feedforward_fade_mismatch_m_s [full, zero]: the mismatch ramp of the
    leader velocity's confidence (FadeLimits); the default is the one measured before."""
    sc = scenario.load("leader-follow-ff")
    assert sc.controller.feedforward_fade_mismatch_m_s == [0.05, 0.25]
    g = dataclasses.replace(Gains.from_scenario(sc), fade_mismatch=(0.2, 0.6))
    ff = LeaderFeedForward()
    est = RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005)
    ff.step(g, 0.0, est, np.eye(3), 0.0, 0.0)
    assert (ff.vel.lim.mismatch_full_m_s, ff.vel.lim.mismatch_zero_m_s) == (0.2, 0.6)
    assert ffm.confidence(0.0, 30, 0.3, ff.vel.lim) == pytest.approx(0.75)
    assert ffm.confidence(0.0, 30, 0.3) == 0.0  # the default fades it out there
    t, _ = scenario.load_table("leader-follow-ff")
    for bad in ([0.3, 0.2], [-0.1, 0.2]):
        t["controller"]["feedforward_fade_mismatch_m_s"] = bad
        with pytest.raises(scenario.ScenarioError, match="feedforward_fade_mismatch_m_s"):
            scenario.parse(t)


def test_fade_down_key_reaches_the_slew_and_is_validated():
    """controller.feedforward_fade_down_m_s2: the fed velocity's fade while frames are
    fresh (FadeLimits.accel_down_seen_m_s2), default 0.5; 2.0 is the behaviour before."""
    sc = scenario.load("leader-follow-ff")
    assert sc.controller.feedforward_fade_down_m_s2 == 0.5
    assert Gains.from_scenario(sc).fade_down_seen == 0.5
    g = dataclasses.replace(Gains.from_scenario(sc), fade_down_seen=2.0)
    ff = LeaderFeedForward()
    est = RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005)
    ff.step(g, 0.0, est, np.eye(3), 0.0, 0.0)
    assert ff.fed.lim.accel_down_seen_m_s2 == 2.0 and ff.vel.lim.accel_down_seen_m_s2 == 2.0
    t, _ = scenario.load_table("leader-follow-ff")
    for bad in (0.0, -1.0):
        t["controller"]["feedforward_fade_down_m_s2"] = bad
        with pytest.raises(scenario.ScenarioError, match="feedforward_fade_down_m_s2"):
            scenario.parse(t)


def _fly_estimate_error(v_of_t, T, g, d=10.0):
    """As _fly; returns (t, d*·‖x̄_h estimated − x̄_h true‖ m) per 4 ms: what the law's
    estimator misses of the position (the law acts on the estimate)."""
    est = RelativePoseEstimator(d, gain=0.04, drift_gain=0.005, spread_s=2 / 30)
    src = LeaderFeedForward()
    R_I_C = R_F_C(0.0, 0.0)
    x_C, x_L = np.array([0.0, 0.0, -d]), np.zeros(3)
    dt, next_frame, out = 1 / 250, 0.0, []
    for k in range(int(T / dt) + 1):
        t = k * dt
        est.on_telemetry(Telemetry(t, np.zeros(3), np.zeros(3), 0.0, 0.0))
        xh = (R_I_C.T @ (x_L - x_C) - np.array([0.0, 0.0, d])) / d  # (15), (30)
        if t + 1e-9 >= next_frame:
            next_frame += 1 / 30
            est.on_measurement(t, np.eye(3), xh)
        src.step(g, t, est, np.eye(3), 0.0, 0.0)
        out.append((t, d * float(np.linalg.norm(est.estimate(t)[1] - xh))))
        x_L = x_L + np.asarray(v_of_t(t), float) * dt
    return np.array(out)


def test_the_observer_drift_keeps_the_law_s_estimate_on_a_ramping_leader():
    """controller.feedforward_observer_drift_s τ (roa12): a leader ramping 0 → 0.8 m/s at
    0.5 m/s² and back to 0 (a line with stops as a ground vehicle drives it).  The law's
    estimator with its own drift (α 0.04, β 0.005) lets x̄_h lag by ≈ 0.16 m during the
    ramps (a T² (1 − α)/β ≈ 0.11 m in steady state, more through its underdamped
    transient); the observer's velocity alone (τ = 0) does not change that; with τ = 0.3 s
    it is within 0.05 m, and the drift rates move as rates (no step of x̄_h)."""
    u = V / np.linalg.norm(V)
    ramp = lambda t: u * (min(max(t - 6.0, 0.0) * 0.5, 0.8)  # noqa: E731
                          - min(max(t - 10.0, 0.0) * 0.5, 0.8))
    own = _fly_estimate_error(ramp, 14.0, OBS)
    drv = _fly_estimate_error(ramp, 14.0, dataclasses.replace(OBS, observer_drift=0.3))
    w = own[:, 0] >= 6.0
    assert own[w, 1].max() > 0.12
    assert drv[w, 1].max() < 0.05
    assert np.sqrt(np.mean(drv[w, 1] ** 2)) < 0.4 * np.sqrt(np.mean(own[w, 1] ** 2))
    # before the observer has 30 frames the estimator keeps its own drift: the same bits
    early = own[:, 0] < 0.9
    assert np.array_equal(own[early, 1], drv[early, 1])
    # off (τ = 0) and without an observer it is the behaviour before
    base = _fly_estimate_error(ramp, 8.0, Gains(feedforward="velocity", observer_drift=0.3))
    assert np.array_equal(base[:, 1], _fly_estimate_error(ramp, 8.0,
                                                          Gains(feedforward="velocity"))[:, 1])


def test_drive_drift_is_a_rate_toward_the_observer():
    """leader_velocity.drive_drift: the estimator takes the observer's drift plus its
    pose difference over τ (x̄_h in 1/s, R̄ in rad/s, frame C)."""
    from vtrack.companion.estimator.leader_velocity import drive_drift
    e, o = (RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005) for _ in range(2))
    for est, R, x in ((e, np.eye(3), np.zeros(3)),
                      (o, rot_z(0.03), np.array([0.02, -0.01, 0.0]))):
        est.on_telemetry(Telemetry(0.0, np.zeros(3), np.zeros(3), 0.0, 0.0))
        est.on_measurement(0.0, R, x)
    o.x_drift, o.w_drift = np.array([0.05, 0.0, 0.0]), np.array([0.0, 0.0, 0.01])
    drive_drift(e, o, 0.0, 0.5)
    assert np.allclose(e.x_drift, [0.05 + 0.04, -0.02, 0.0])
    assert np.allclose(e.w_drift, [0.0, 0.0, 0.01 + 0.06])
    x0 = e.xbar_h.copy()
    drive_drift(e, o, 0.0, 0.0)  # τ = 0: nothing
    assert np.allclose(e.x_drift, [0.09, -0.02, 0.0]) and np.array_equal(e.xbar_h, x0)


def test_the_observer_drift_key_defaults_off_and_is_validated():
    c = scenario.parse(scenario.load_table("leader-follow-ff")[0]).controller
    assert c.feedforward_observer_drift_s == 0.0
    t, _ = scenario.load_table("leader-follow-ff")
    t["controller"]["feedforward_observer_drift_s"] = 0.3
    assert Gains.from_scenario(scenario.parse(t)).observer_drift == 0.3
    t["controller"]["feedforward_observer_drift_s"] = -1.0
    with pytest.raises(scenario.ScenarioError):
        scenario.parse(t)


# ------------------------------------------------------------------ roa13: γ clipped, gated

def test_clip_accel_bounds_the_acceleration_state_to_the_leader_s():
    """leader_velocity.clip_accel (controller.leader_accel_max_m_s2): ‖d*·x_acc‖ ≤ A
    (m/s²), ‖w_acc‖ ≤ A/d* (rad/s²), directions kept; inside the bound or A = 0: as is."""
    from vtrack.companion.estimator.leader_velocity import clip_accel
    d = 5.0
    x, w = np.array([0.3, -0.4, 0.0]) / d, np.array([0.0, 0.0, 0.5])  # 0.5 m/s², 0.5 rad/s²
    xc, wc = clip_accel(x, w, d, 0.25)
    assert np.linalg.norm(d * xc) == pytest.approx(0.25)
    assert np.linalg.norm(wc) == pytest.approx(0.25 / d)
    np.testing.assert_allclose(xc / np.linalg.norm(xc), x / np.linalg.norm(x))
    np.testing.assert_allclose(wc, [0.0, 0.0, 0.05])
    xs, ws = clip_accel(x, w * 0.01, d, 1.0)  # inside: unchanged
    np.testing.assert_array_equal(xs, x)
    np.testing.assert_array_equal(ws, w * 0.01)
    x0, w0 = clip_accel(x, w, d, 0.0)  # off
    np.testing.assert_array_equal(x0, x)
    np.testing.assert_array_equal(w0, w)


def test_accel_gate_open():
    from vtrack.companion.estimator.leader_velocity import accel_gate_open
    assert accel_gate_open(0.0, 0.0)  # off: always
    assert accel_gate_open(1.0, 1.0) and not accel_gate_open(0.999, 1.0)
    assert accel_gate_open(0.8, 0.7) and not accel_gate_open(0.6, 0.7)


# with ff+'s mismatch ramp [0.2, 0.6] (bench/region_of_attraction.py): the two-state
# filter's 0.13-0.15 m/s lag on a 0.5 m/s² ramp stays below its full end, so c = 1 there
GAMMA = Gains(feedforward="velocity", velocity_observer=(0.25, 0.03, 0.002),
              fade_mismatch=(0.2, 0.6))


def _ramp_stop(t):
    """0 → 0.8 m/s at 0.5 m/s² from 6 s, then a dead stop at 10 s (a step)."""
    u = V / np.linalg.norm(V)
    return u * min(max(t - 6.0, 0.0) * 0.5, 0.8) if t < 10.0 else np.zeros(3)


def test_the_clipped_gated_acceleration_state_follows_a_ramp_and_drops_at_a_stop():
    """controller.leader_accel_max_m_s2 A and feedforward_accel_gate (roa13), with the
    observer's γ: a 0.5 m/s² ramp inside A = 0.6 is followed as by the unclipped γ (within
    0.03 m/s, the two-state filter lags 0.1-0.16), c = 1 through it; a bound below the ramp
    (A = 0.2) leaves a lag between; at the dead stop c falls, the gate drops the state, and
    the acceleration state is within the bound throughout."""
    def fly(g):
        seen = []
        _fly(_ramp_stop, lambda t: True, 11.5, g=g,
             probe=lambda t, src, _R: seen.append(
                 (t, float(np.linalg.norm(src.vel.v_L_I - _ramp_stop(t))), src.vel.weight,
                  src.vel.obs.est.d_star * float(np.linalg.norm(src.vel.obs.x_acc))
                  if src.vel.obs is not None else 0.0)))
        return np.array(seen)
    gated = fly(dataclasses.replace(GAMMA, leader_accel_max=0.6, accel_gate=1.0))
    free = fly(GAMMA)
    low = fly(dataclasses.replace(GAMMA, leader_accel_max=0.2, accel_gate=1.0))
    ramp = (gated[:, 0] >= 7.0) & (gated[:, 0] < 7.6)
    assert gated[ramp, 1].max() < 0.03 and free[ramp, 1].max() < 0.03
    assert np.all(gated[ramp, 2] == 1.0)
    assert 0.03 < low[ramp, 1].max() < 0.16
    assert gated[:, 3].max() <= 0.6 + 1e-9 and low[:, 3].max() <= 0.2 + 1e-9
    assert free[:, 3].max() > 0.6  # unclipped, the state overshoots the leader's 0.5
    after = (gated[:, 0] >= 10.3) & (gated[:, 0] < 11.5)
    assert gated[after, 2].min() < 1.0  # the stop is seen ...
    shut = after & (gated[:, 2] < 1.0)
    assert np.all(gated[shut, 3] == 0.0)  # ... and γ's state is dropped meanwhile


def test_the_roa13_keys_are_off_by_default_and_bit_identical_when_off():
    """Off in every shipped scenario; with γ but both keys 0 the observer is the roa11
    one to the bit; validated."""
    for name in ("leader-follow", "leader-follow-ff", "track-circle", "track-circle-ff"):
        c = scenario.load(name).controller
        assert (c.leader_accel_max_m_s2, c.feedforward_accel_gate,
                c.feedforward_fade_confident_m_s2) == (0.0, 0.0, 0.0)
    t, _ = scenario.load_table("leader-follow-ff")
    t["controller"].update(leader_accel_max_m_s2=0.6, feedforward_accel_gate=1.0,
                           feedforward_fade_confident_m_s2=0.8)
    g = Gains.from_scenario(scenario.parse(t))
    assert (g.leader_accel_max, g.accel_gate, g.fade_confident) == (0.6, 1.0, 0.8)
    for key, bad in (("leader_accel_max_m_s2", -1.0), ("feedforward_accel_gate", 1.5),
                     ("feedforward_fade_confident_m_s2", -0.1)):
        t, _ = scenario.load_table("leader-follow-ff")
        t["controller"][key] = bad
        with pytest.raises(scenario.ScenarioError, match=key):
            scenario.parse(t)
    a = _fly(_ramp_stop, lambda t: True, 8.0, g=GAMMA)
    b = _fly(_ramp_stop, lambda t: True, 8.0,
             g=dataclasses.replace(GAMMA, leader_accel_max=0.0, accel_gate=0.0,
                                   fade_confident=0.0))
    assert all(np.array_equal(x[1], y[1]) and x[2] == y[2] for x, y in zip(a, b))


def test_the_confident_fade_follows_a_decelerating_leader():
    """controller.feedforward_fade_confident_m_s2 (roa13): a leader at 0.8 m/s that
    brakes at 0.7 m/s² (above the fresh-frame fade-down 0.5): with the key at 1.0 the
    fed velocity keeps within 0.1 m/s of the observer's estimate while c = 1; without it
    the fed velocity lags by the slew's difference, (0.7 − 0.5)·t, and still carries
    > 0.15 m/s once the leader has stopped.  While c < 1 the rates are the fade's own."""
    u = V / np.linalg.norm(V)
    brake = lambda t: u * float(np.clip(0.8 - 0.7 * max(t - 8.0, 0.0), 0.0, 0.8))  # noqa: E731
    g = dataclasses.replace(OBS, recovery_frames=10, fade_up=0.6, fade_mismatch=(0.2, 0.6))
    rows = {}
    for f in (0.0, 1.0):
        seen = []
        _fly(brake, lambda t: True, 10.0, g=dataclasses.replace(g, fade_confident=f),
             probe=lambda t, src, _R: seen.append(
                 (t, float(np.linalg.norm(src.fed.v)), float(np.linalg.norm(src.vel.v_L_I)),
                  src.vel.weight)))
        rows[f] = np.array(seen)
    stop_t = 8.0 + 0.8 / 0.7
    on, off = rows[1.0], rows[0.0]
    at = np.argmin(np.abs(on[:, 0] - (stop_t + 0.05)))
    assert off[at, 1] > 0.15
    conf = (on[:, 0] >= 8.0) & (on[:, 0] <= stop_t) & (on[:, 3] >= 1.0)
    assert conf.any() and np.max(np.abs(on[conf, 1] - on[conf, 2])) < 0.1
    assert np.max(np.abs(off[conf, 1] - off[conf, 2])) > 0.1
    # the slew is still bounded: by the key's rate
    dv = np.abs(np.diff(on[:, 1]))
    assert dv.max() <= 1.0 / 250 + 1e-9


def test_rotation_speed_weighs_the_optical_axis_by_the_lever():
    """leader_velocity.rotation_speed (controller.feedforward_mismatch_yaw_lever_m): x, y of
    C at d*, z (the optical axis) at ℓ; ℓ = d* is the mismatch's d*·‖ir‖ of before."""
    from vtrack.companion.estimator.leader_velocity import rotation_speed
    assert rotation_speed([0.0, 0.0, 0.1], 5.0, 1.0) == pytest.approx(0.1)
    assert rotation_speed([0.03, 0.04, 0.0], 5.0, 1.0) == pytest.approx(0.25)
    r = np.array([0.01, -0.02, 0.05])
    assert rotation_speed(r, 5.0, 5.0) == pytest.approx(5.0 * np.linalg.norm(r))


def test_the_yaw_lever_keeps_c_through_a_turn_in_place():
    """A leader stopped under the camera turning in place (ω_z 0.6 rad/s for 2.6 s, the
    staircase's stop): with the mismatch's optical-axis rotation at d* = 10 m c falls to 0
    at the turn's start and end; at ℓ = 1 m it stays higher.  The velocity fed is the
    leader's (0) either way; off (ℓ = 0) is the behaviour before to the bit."""
    from vtrack.geometry.so3 import exp_so3

    def fly(g, T=8.0, d=10.0):
        est = RelativePoseEstimator(d, gain=0.04, drift_gain=0.005, spread_s=2 / 30)
        src = LeaderFeedForward()
        dt, next_frame, cs, psi = 1 / 250, 0.0, [], 0.0
        for k in range(int(T / dt) + 1):
            t = k * dt
            est.on_telemetry(Telemetry(t, np.zeros(3), np.zeros(3), 0.0, 0.0))
            if t + 1e-9 >= next_frame:
                next_frame += 1 / 30
                est.on_measurement(t, exp_so3(np.array([0.0, 0.0, psi])), np.zeros(3))
            f = src.step(g, t, est, np.eye(3), 0.0, 0.0)
            cs.append((t, f.weight))
            psi += (0.6 if 3.0 <= t < 5.6 else 0.0) * dt
        return np.array(cs)
    g = dataclasses.replace(OBS, recovery_frames=10, fade_mismatch=(0.2, 0.6))
    d_star = fly(g)
    lever = fly(dataclasses.replace(g, mismatch_yaw_lever=1.0))
    turn = (d_star[:, 0] >= 3.0) & (d_star[:, 0] < 7.0)
    assert d_star[turn, 1].min() == 0.0
    assert lever[turn, 1].mean() > d_star[turn, 1].mean() + 0.2
    off = fly(dataclasses.replace(g, mismatch_yaw_lever=0.0))
    assert np.array_equal(off, d_star)


def _ramp_waypoints(t0=1.0, a=0.5, v=0.8, T=6.0, dt=0.1):
    """Timed waypoints [t, x, y] of a leader heading north (+x) from rest: at rest until
    t0 (creeping 0.1 mm/s so that its heading is north), ramping at a to v, then at v."""
    out = [[0.0, 0.0, 0.0]]
    for t in np.arange(dt, T + 1e-9, dt):
        u = max(t - t0, 0.0)
        t_r = v / a
        s = 1e-4 * t + (0.5 * a * u * u if u < t_r else 0.5 * v * t_r + v * (u - t_r))
        out.append([float(t), float(s), 0.0])
    return out


def test_model_rung_a_ramping_leader_with_the_clipped_gated_acceleration():
    """The model rung (one process, ideal frames at 30 Hz into the companion's estimator),
    leader-follow-ff with ff+'s mismatch ramp, started on the desired pose over a leader
    that sets off at 0.5 m/s²: with γ clipped to A = 0.6 m/s² and gated on c = 1 the
    observer's v̂_L follows the ramp within 0.06 m/s (the two-state filter's lag is
    0.13), c = 1 through it, and the follower is within 0.1 m of its desired pose from 3 s."""
    from vtrack.ladder.model_flight import _run_seed
    from vtrack.vehicle.world.leader import Leader

    sc = scenario.load("leader-follow-ff")
    lp = dataclasses.replace(sc.leader.path, kind="waypoints", waypoints=_ramp_waypoints())
    sc = dataclasses.replace(sc, leader=dataclasses.replace(sc.leader, path=lp))
    L0 = Leader.from_scenario(sc).state(0.0)
    d = sc.follow.desired_height_m
    yaw = math.atan2(L0.R_I_L[1, 0], L0.R_I_L[0, 0])
    v = dataclasses.replace(sc.vehicle, initial_position_relative_to="leader",
                            initial_position_m=[float(x) for x in L0.R_I_L @ [0, 0, -d]],
                            initial_rpy_rad=[0.0, 0.0, yaw])
    c = dataclasses.replace(sc.controller, feedforward_velocity_observer=[0.25, 0.03, 0.002],
                            feedforward_recovery_frames=10, feedforward_fade_up_m_s2=0.6,
                            feedforward_fade_mismatch_m_s=[0.2, 0.6],
                            leader_accel_max_m_s2=0.6, feedforward_accel_gate=1.0)
    log = _run_seed(dataclasses.replace(sc, vehicle=v, controller=c), 4.2)
    ff, t = log.feedforward, log.t
    ramp = (t >= 2.0) & (t <= 2.6)  # inside the ramp (1.0-2.6 s), after γ has settled
    err = np.linalg.norm(ff[:, 1:4] - ff[:, 4:7], axis=1)
    assert ramp.sum() > 10
    assert err[ramp].max() < 0.06
    assert np.all(ff[ramp, 0] == 1.0)
    x_s = np.array([0.0, 0.0, d])
    pos = np.array([np.linalg.norm(d * xh + (exp_so3(e) - np.eye(3)) @ x_s)
                    for xh, e in zip(log.xbar_h, log.e_theta)])
    assert pos[t >= 3.0].max() < 0.1  # (the first second: the engagement's own transient)


def test_the_drift_gate_drives_the_estimate_only_while_c_is_full():
    """controller.feedforward_observer_drift_gate g (roa13): with g = 1 the law's estimator
    is driven by the observer exactly as without the gate while c = 1 (the ramp: the same
    bits), and left to its own drift once c < 1 (the dead stop at 10 s: it differs)."""
    g = dataclasses.replace(GAMMA, observer_drift=0.3, leader_accel_max=0.6, accel_gate=1.0)
    free = _fly_estimate_error(_ramp_stop, 11.5, g)
    gated = _fly_estimate_error(_ramp_stop, 11.5, dataclasses.replace(g, drift_gate=1.0))
    before = free[:, 0] < 10.0
    assert np.array_equal(free[before, 1], gated[before, 1])
    assert not np.array_equal(free[~before, 1], gated[~before, 1])
    c = scenario.parse(scenario.load_table("leader-follow-ff")[0]).controller
    assert c.feedforward_observer_drift_gate == 0.0
