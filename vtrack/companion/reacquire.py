"""Re-acquire the leader after a loss (issue 15; not in the seed; docs/REACQUIRE.md).

The seed's law needs the pattern in view.  As printed, the companion holds once vision
is lost for ``companion.loss_hold_s`` and stops streaming after ``loss_stop_s`` (the
vehicle's offboard-loss failsafe takes over).  With ``controller.reacquire.enabled`` the
hold becomes a **search**:

1. **predict** where the leader went: at the search's start the estimator's relative
   pose, propagated over the loss (R̄, x̄_h of (14), (30)), gives the leader's position
   relative to the camera, x_CL^C = d* x̄_h + R̄ x_CL*^C with x_CL*^C = [0, 0, d*]
   (the desired view straight above the plate); in I,
   p = R_I^F R_F^C(θ_p, θ_t) x_CL^C (8).  Its drift rate x_drift (34) gives the leader's
   velocity v̂_L^I = R_I^C d* x_drift.  Then, each control period,
   ṗ = v̂_L^I − R_I^F v_IF^F (the follower's own velocity from ODOMETRY);
2. **aim** the camera at p: the optical axis of C in F is R_F^C e3 =
   [sin θ_t, −sin θ_p cos θ_t, cos θ_p cos θ_t], so the aim is θ_t = asin(u_x),
   θ_p = atan2(−u_y, u_z) for u = R_F^I p / ‖p‖, clipped inside the gimbal's limits, and
   the rate command k (aim − θ) clipped to the gimbal's rate limit;
3. **fly**: level the body, damp the horizontal velocity (a = −k_v v_h, tilt at most
   ``max_tilt_rad``), and climb at ``climb_rate_m_s`` until ``max_climb_m`` above where
   the search began (a wider footprint of the same field of view), then hold height;
   the thrust and body rates are the vehicle's attitude-rate setpoint (commands.py);
4. **re-engage** when a frame measures the pattern again and the follower has settled:
   meanwhile it flies (the same level-and-climb loop) toward d* straight above the
   measured leader, yaws to its heading and the camera aims at it, until within ``settle_position_m`` and
   moving with the predicted leader within ``settle_speed_m_s`` (or ``settle_s`` after
   the sighting).  Then the estimator restarts from the first frame that sees the
   pattern (a fresh one, made at the search's start: the propagated estimate is stale by
   seconds and its correction gain would take many frames to pull it in), as does the
   vision (its feature order from before the loss is stale), the feed-forward restarts
   (never a stale velocity), and the law runs again; or **give up** after ``timeout_s``
   without a sighting, or when the session's ``max_attempts`` searches are used:
   streaming stops (at once, or after the core's own hold), the
   vehicle's failsafe takes over, as without the option.

Events (``/companion/state`` mode and events, STATUSTEXT): ``Vision: leader lost``,
``searching`` (attempt k/N, the predicted bearing), ``re-acquired`` (after s), ``search
gave up`` (why).  Mode ``searching`` while it runs.

**Pilot authority** (issue 13, core.Engagement): the search only runs while the
companion holds OFFBOARD for this session (granted, never preempted).  It never asks for
OFFBOARD: if the pilot, a ground station or a failsafe took the vehicle, the core's
preemption ends the session first; a search that is not in OFFBOARD (still engaging)
does not start — the core's hold applies.

:class:`Search` is pure (sim time, NumPy in, a command out); :func:`control` is the
core's one call into it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtrack.geometry.pantilt import R_F_C

__all__ = ["SearchLimits", "SearchCommand", "Search", "EngageRamp", "predict_leader_I",
           "aim_pan_tilt", "level_and_climb", "leader_yaw_error", "warm_start", "new_session",
           "fresh_estimator", "control"]

E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SearchLimits:
    """``controller.reacquire`` plus the vehicle's and gimbal's limits it needs."""

    timeout_s: float = 8.0
    max_climb_m: float = 5.0
    climb_rate_m_s: float = 1.0
    max_attempts: int = 3
    gimbal_gain: float = 3.0
    max_tilt_rad: float = 0.3
    pan_limit_rad: float = 1.45
    tilt_limit_rad: float = 1.45
    gimbal_rate_rad_s: float = 3.0
    mass_kg: float = 0.6
    gravity_m_s2: float = 9.81
    thrust_max_n: float = 20.0
    velocity_gain: float = 0.8  # 1/s: horizontal velocity damping and climb-rate loop
    # re-engage once the follower moves with the leader again (the law as printed answers
    # a 1 m/s climb with zero thrust and every rate at its limit: measured in SITL), or
    # after settle_s at most
    settle_speed_m_s: float = 0.25
    settle_s: float = 3.0
    settle_position_m: float = 0.4  # and within this of the desired pose (d* above it)
    position_gain: float = 1.0  # 1/s: the settling's approach to that pose
    yaw_gain: float = 1.0  # 1/s: and to the leader's heading
    settle_yaw_rad: float = 0.05
    attitude_gain: float = 4.0  # 1/s: body rate per rad of tilt error
    settle_frames: int = 10  # measured frames since the sighting, at least
    engage_ramp_s: float = 3.0  # the law's error ramped in over this (EngageRamp; 0: none)
    search_after_s: float = 0.0  # the search starts after this long lost (0: loss_hold_s)
    # and, > 0, on the law's own errors: ‖x̄_h − x̄_h,ref‖ and ‖e_θ‖ (rad) below these
    settle_xbar_h: float = 0.0
    settle_e_theta_rad: float = 0.0

    @classmethod
    def from_scenario(cls, sc) -> "SearchLimits":
        r, g, v = sc.controller.reacquire, sc.gimbal, sc.vehicle
        return cls(r.timeout_s, r.max_climb_m, r.climb_rate_m_s, r.max_attempts,
                   r.gimbal_gain, r.max_tilt_rad, g.pan_limit_rad, g.tilt_limit_rad,
                   g.rate_limit_rad_s, v.mass_kg, v.gravity_m_s2, v.thrust_max_n,
                   settle_speed_m_s=r.settle_speed_m_s, settle_s=r.settle_s,
                   settle_position_m=r.settle_position_m, settle_yaw_rad=r.settle_yaw_rad,
                   settle_frames=r.settle_frames, engage_ramp_s=r.engage_ramp_s,
                   search_after_s=r.search_after_s, settle_xbar_h=r.settle_xbar_h,
                   settle_e_theta_rad=r.settle_e_theta_rad)

    def lost_after(self, loss_hold_s: float) -> float:
        """How long without a measured frame before the search takes over: ``search_after_s``
        (at most ``loss_hold_s``), or ``loss_hold_s`` when 0.  Until then the law runs on
        the estimator's propagation, blind."""
        a = self.search_after_s
        return min(a, loss_hold_s) if a > 0 else loss_hold_s


@dataclass
class SearchCommand:
    rates: np.ndarray  # body rates ω (FRD, rad/s)
    thrust_n: float  # thrust magnitude (N, ≥ 0)
    pan_rate: float  # θ̇_p, θ̇_t (rad/s)
    tilt_rate: float


def predict_leader_I(R_bar, xbar_h, d_star, R_I_F, pan, tilt, x_drift=None):
    """(p, v̂_L^I): the leader's plate centre relative to the camera in I (m) and its
    velocity (m/s, I) from the estimator's R̄, x̄_h (14), (30) and drift rate (34)."""
    R_I_C = np.asarray(R_I_F) @ R_F_C(pan, tilt)
    x_CL = d_star * np.asarray(xbar_h, float) + np.asarray(R_bar) @ (d_star * E3)
    v = np.zeros(3) if x_drift is None else R_I_C @ (d_star * np.asarray(x_drift, float))
    return R_I_C @ x_CL, v


def leader_yaw_error(R_bar, R_I_F, pan, tilt) -> float:
    """The leader's heading minus the body's (rad, wrapped): the desired view has C
    aligned with L (R_L*^C = I), so R_I^L = R_I^C R̄ (14), and the body, level with the
    camera straight down, is aligned with the leader when yaw(R_I^F) = yaw(R_I^C R̄)."""
    RL = np.asarray(R_I_F) @ R_F_C(pan, tilt) @ np.asarray(R_bar)
    R = np.asarray(R_I_F)
    d = math.atan2(RL[1, 0], RL[0, 0]) - math.atan2(R[1, 0], R[0, 0])
    return (d + math.pi) % (2 * math.pi) - math.pi


def aim_pan_tilt(p_I, R_I_F, pan_limit, tilt_limit):
    """(θ_p, θ_t) that put the optical axis along p (module docstring, step 2), clipped
    to 0.95 of the gimbal's limits.  A target above the body (u_z ≤ 0) aims at the limit
    on its side."""
    u = np.asarray(R_I_F).T @ np.asarray(p_I, float)
    n = float(np.linalg.norm(u))
    if n < 1e-9:
        return 0.0, 0.0
    u = u / n
    tilt = math.asin(max(-1.0, min(1.0, u[0])))
    pan = math.atan2(-u[1], max(u[2], 1e-6))
    return (max(-0.95 * pan_limit, min(0.95 * pan_limit, pan)),
            max(-0.95 * tilt_limit, min(0.95 * tilt_limit, tilt)))


def level_and_climb(R_I_F, v_I, climb_rate, lim: SearchLimits, v_ref=None):
    """(ω body rates, thrust N): the body's thrust axis −b3 steered to the specific
    force m(a − g e3) of a = k_v (v_ref,h − v_h) + k_v (−climb_rate − v_z) e3 (NED, climb
    negative z; v_ref: the predicted leader's velocity, so the follower keeps pace and
    re-engages with little relative motion; None: zero), its tilt at most
    ``max_tilt_rad``; ω = k_att R_F^I (b3 × b3_d), no yaw rate; the thrust is the
    force's component on the current axis."""
    R = np.asarray(R_I_F)
    k = lim.velocity_gain
    vr = np.zeros(3) if v_ref is None else np.asarray(v_ref, float)
    a = np.array([k * (vr[0] - v_I[0]), k * (vr[1] - v_I[1]), k * (-climb_rate - v_I[2])])
    f = lim.mass_kg * (a - lim.gravity_m_s2 * E3)  # thrust force wanted (points up: f_z < 0)
    b3d = -f / max(np.linalg.norm(f), 1e-9)  # desired body z (down)
    tilt = math.acos(max(-1.0, min(1.0, float(b3d[2]))))
    if tilt > lim.max_tilt_rad:  # keep the direction, bound the tilt
        h = b3d[:2] / max(np.linalg.norm(b3d[:2]), 1e-9)
        b3d = np.array([h[0] * math.sin(lim.max_tilt_rad), h[1] * math.sin(lim.max_tilt_rad),
                        math.cos(lim.max_tilt_rad)])
    b3 = R @ E3
    w_I = lim.attitude_gain * np.cross(b3, b3d)
    rates = R.T @ w_I
    rates[2] = 0.0
    thrust = float(min(lim.thrust_max_n, max(0.0, -f @ b3)))
    return rates, thrust


class Search:
    """One follow session's searches (module docstring).  Pure: sim time in."""

    def __init__(self, lim: SearchLimits):
        self.lim = lim
        self.attempts = 0
        self.active = False
        self.t0 = self.t_prev = None
        self.p = self.v_L = None
        self.climbed = 0.0
        self.gave_up: str | None = None
        self.seen_at = None  # the pattern is measured again: settling since
        self.d_star = None
        self.p_target = None
        self.xh_ref = np.zeros(3)  # the x̄_h (30) the law held before the loss
        self.yaw_err = 0.0  # the leader's heading − the body's (rad), while settling
        self.frames = 0  # frames that measured the pattern since the sighting
        self.t_meas = None  # the last one's exposure time
        self.law_err = (math.inf, math.inf)  # (‖x̄_h − x̄_h,ref‖, ‖e_θ‖) of the last frame

    def start(self, t, p_I, v_L_I) -> str | None:
        """A loss: start a search from the prediction; returns why not (gave up) or None."""
        if self.attempts >= self.lim.max_attempts:
            self.gave_up = f"{self.attempts} of {self.lim.max_attempts} searches used"
            return self.gave_up
        self.attempts += 1
        self.active, self.t0, self.t_prev = True, t, t
        self.p, self.v_L = np.array(p_I, float), np.array(v_L_I, float)
        self.climbed = 0.0
        self.seen_at = None
        self.frames, self.t_meas = 0, None
        self.law_err = (math.inf, math.inf)
        return None

    def bearing_deg(self) -> float:
        """The prediction's bearing from north (deg, I), for the event."""
        return math.degrees(math.atan2(self.p[1], self.p[0]))

    def step(self, t, R_I_F, v_F, pan, tilt) -> SearchCommand | None:
        """The search's command now (None: timed out, ``gave_up`` says so)."""
        if not self.active:
            return None
        if t - self.t0 > self.lim.timeout_s and self.seen_at is None:
            self.active = False
            self.gave_up = f"not found within {self.lim.timeout_s:g} s"
            return None
        dt = max(0.0, t - self.t_prev)
        self.t_prev = t
        R = np.asarray(R_I_F)
        v_I = R @ np.asarray(v_F, float)
        self.p = self.p + (self.v_L - v_I) * dt
        self.climbed += -v_I[2] * dt
        climb = self.lim.climb_rate_m_s if self.climbed < self.lim.max_climb_m else 0.0
        v_ref = self.v_L
        if self.seen_at is not None:  # settling: toward d* above the leader, keeping pace
            e = self._pose_error()
            c = self.lim.climb_rate_m_s
            climb = max(-c, min(c, self.lim.position_gain * e[2]))
            v_ref = self.v_L + np.clip(-self.lim.position_gain * e, -1.0, 1.0) * [1, 1, 0]
        rates, thrust = level_and_climb(R, v_I, climb, self.lim, v_ref)
        if self.seen_at is not None:
            rates[2] = self.lim.yaw_gain * self.yaw_err
        ap, at = aim_pan_tilt(self.p, R, self.lim.pan_limit_rad, self.lim.tilt_limit_rad)
        r = self.lim.gimbal_rate_rad_s
        pr = max(-r, min(r, self.lim.gimbal_gain * (ap - pan)))
        tr = max(-r, min(r, self.lim.gimbal_gain * (at - tilt)))
        return SearchCommand(rates, thrust, pr, tr)

    def seen(self, t, p_I, d_star, yaw_err=0.0, p_target=None, t_meas=None):
        """A frame measured the pattern: aim at it (``p_I`` from the fresh estimate) and
        settle toward ``p_target`` (the leader's position relative to the camera wanted,
        m, I; None: d* straight below) aligned with it (``yaw_err``:
        :func:`leader_yaw_error`; :meth:`ready`).  The core's target is the law's own
        equilibrium as it was before the loss, x̄_h,ref: the law as printed holds a
        standing x̄_h of ≈ (0.02, 0, −0.07) and saturates thrust and the tilt rate when
        engaged 0.02 away from it (measured: control_inputs at hover over the goal gives
        u1 > 0, the pitch rate and tilt rate at their limits)."""
        self.p = np.array(p_I, float)
        self.d_star = float(d_star)
        self.p_target = self.d_star * E3 if p_target is None else np.asarray(p_target, float)
        self.yaw_err = float(yaw_err)
        if self.seen_at is None:
            self.seen_at = t
        if t_meas is None or t_meas != self.t_meas:  # a new frame (None: count each call)
            self.frames += 1
            self.t_meas = t_meas

    def _pose_error(self):
        """The camera's position error from the settling's target (m, I): −(p − p*),
        p* = R_I^C d* (e3 + x̄_h,ref) (:meth:`seen`)."""
        return -(self.p - self.p_target)

    def ready(self, t, v_I) -> bool:
        """Settled: within ``settle_position_m`` of the desired pose and moving with the
        predicted leader within ``settle_speed_m_s``, or ``settle_s`` after the pattern
        came back.  (The law as printed, k_r k_p = 200, saturates thrust and the tilt rate
        for a 0.4 m height error: measured in SITL after a search had climbed.)"""
        if self.seen_at is None:
            return False
        if t - self.seen_at >= self.lim.settle_s:
            return True
        dv = np.asarray(v_I, float) - np.array([self.v_L[0], self.v_L[1], 0.0])
        lim = self.lim
        law = ((lim.settle_xbar_h <= 0 or self.law_err[0] < lim.settle_xbar_h) and
               (lim.settle_e_theta_rad <= 0 or self.law_err[1] < lim.settle_e_theta_rad))
        return bool(self.frames >= lim.settle_frames and law and
                    np.linalg.norm(dv) < lim.settle_speed_m_s and
                    np.linalg.norm(self._pose_error()) < lim.settle_position_m and
                    abs(self.yaw_err) < lim.settle_yaw_rad)

    def law_errors(self, R_bar, xbar_h):
        """The law's own errors now, for ``settle_xbar_h`` / ``settle_e_theta_rad``:
        (‖x̄_h − x̄_h,ref‖ of (30), ‖e_θ‖ = ‖log R̄‖ of (23), rad)."""
        from vtrack.geometry.so3 import log_so3
        self.law_err = (float(np.linalg.norm(np.asarray(xbar_h, float) - self.xh_ref)),
                        float(np.linalg.norm(log_so3(np.asarray(R_bar)))))
        return self.law_err

    def observe(self, t, est, R_I_F, pan, tilt):
        """A frame measured the pattern during the search (``est``: the fresh estimator,
        valid): warm-start its drift at the first one (:func:`warm_start`) and settle toward
        the law's pre-loss equilibrium d* (e3 + x̄_h,ref) (:meth:`seen`).  The companion's
        and the rungs' one call (reacquire.control, ladder/model_flight._LossRules)."""
        d = est.d_star
        R_I_C = np.asarray(R_I_F) @ R_F_C(pan, tilt)
        if self.seen_at is None:
            warm_start(est, self.v_L, R_I_C)
        Rb, xh = est.estimate(t)
        self.law_errors(Rb, xh)
        self.seen(t, predict_leader_I(Rb, xh, d, R_I_F, pan, tilt)[0], d,
                  leader_yaw_error(Rb, R_I_F, pan, tilt), R_I_C @ (d * (E3 + self.xh_ref)),
                  est.t_meas)

    def begin(self, t, est, R_I_F, pan, tilt):
        """A loss: start a search from ``est``'s propagated pose (valid); returns (why not —
        gave up — or None, the predicted leader position p in I).  The law's equilibrium
        before the loss becomes the settling target (not a transient's: then the goal)."""
        Rb, xh = est.estimate(t)
        p, v = predict_leader_I(Rb, xh, est.d_star, R_I_F, pan, tilt,
                                est.x_drift if est.drift_gain > 0 else None)
        why = self.start(t, p, v)
        self.xh_ref = np.array(xh, float) if np.linalg.norm(xh) < 0.15 else np.zeros(3)
        return why, p

    def found(self, t) -> float:
        """The pattern is measured again: the search ends; returns how long it took."""
        self.active = False
        return t - self.t0


class EngageRamp:
    """The law's error ramped in after a re-engagement (``engage_ramp_s`` T > 0).

    Why (measured in SITL, leader-follow-ff, camera failed 2 s, docs/REACQUIRE.md): the
    law engaged 0.4 m and 0.2 m/s away from its equilibrium asks k_r k_p x̄_h / δ3 ≈
    17 rad/s of pitch and zero thrust at once; ω_n and θ̇_c sit at their limits, the body
    and the gimbal swing against each other (±1 rad/s, ±3 rad/s, 1.2 s period, ±8 m) and
    the pattern is lost again.  And the feed-forward restarts from zero (never a stale
    velocity), so a follower that keeps pace with the leader is itself 0.5 m/s of error in
    r_p (36) for the law as it sees it then.

    So at the first law period after re-engaging (t0) the law's inputs are shifted so that
    r = [r_p; e_θ] of (35) is zero there, the shift fading linearly to none at t0 + T:

        x̄_h' = x̄_h − (1 − λ) Δ,   Δ = x̄_h(t0) − y,  y = s(x̄_h(t0)) − r_p(t0)/k_p
        R̄'  = exp(−(1 − λ) e_θ(t0)) R̄,   λ = (t − t0)/T ∈ [0, 1]

    (s: ``position_error_limit``'s scaling, the identity without it, so k_p s(x̄_h') =
    k_p s(x̄_h) − r_p(t0) at t0; r_p(t0) with the feed-forward as it is then).  The law
    thus tracks a virtual goal that starts where the follower is and moves to the true
    one at ‖Δ‖ d*/T m/s; its known rate Δ/T is left to the robust terms (a bounded
    disturbance of (34) that is zero after T).  After T it is the law as configured."""

    def __init__(self, t0: float, duration_s: float):
        self.t0, self.T = float(t0), float(duration_s)
        self.dx = self.e0 = None
        self.started = None

    def apply(self, g, t, Rb, xh, v, pan, tilt, ff, att=None):
        """(R̄', x̄_h', done): the shifted inputs of the law at ``t``."""
        if self.dx is None:
            from vtrack.companion.control.leader_follower import (LFState, auxiliary,
                                                                  fed_weight, seen_error)
            self.started = t
            st = LFState(np.asarray(Rb), np.asarray(xh, float), np.asarray(v, float),
                         np.zeros(3), pan, tilt, ff, att)
            e, _L, _R, r_p, _r, _B = auxiliary(st, g, False)
            y = seen_error(np.asarray(xh, float), g, fed_weight(st, g)) - r_p / g.kp
            self.dx, self.e0 = np.asarray(xh, float) - y, np.asarray(e, float)
        lam = (t - self.started) / self.T if self.T > 0 else 1.0
        if lam >= 1.0:
            return Rb, xh, True
        from vtrack.geometry.so3 import exp_so3
        k = 1.0 - max(0.0, lam)
        return exp_so3(-k * self.e0) @ np.asarray(Rb), np.asarray(xh, float) - k * self.dx, \
            False


# --------------------------------------------------------------------------- the core's hook


def new_session(sc) -> Search | None:
    """A follow session's searches, or None without ``controller.reacquire.enabled``."""
    return Search(SearchLimits.from_scenario(sc)) if sc.controller.reacquire.enabled else None


def warm_start(est, v_L_I, R_I_C):
    """The fresh estimator's leader drift (34) from the search's predicted leader velocity
    (m/s, I), in the camera frame of the sighting: x_drift = R_C^I v̂_L / d* (so the
    propagation between the first frames does not run away at v_L/d*, and the
    feed-forward's v̂_L starts from it, still faded in by its confidence).  Only when the
    estimator learns drift rates (``companion.estimator_drift_gain`` > 0)."""
    if est.drift_gain > 0 and v_L_I is not None:
        est.x_drift = np.asarray(R_I_C).T @ np.asarray(v_L_I, float) / est.d_star


def fresh_estimator(e):
    """A new relative-pose estimator with ``e``'s tuning: a search's (the propagated
    estimate is seconds stale; the next frame that sees the pattern sets the new one)."""
    from vtrack.companion.estimator.relative_pose import RelativePoseEstimator
    return RelativePoseEstimator(e.d_star, history_s=e.history_s, gain=e.gain,
                                 drift_gain=e.drift_gain, spread_s=e.spread_s)


def _fresh_estimator(comp):
    comp.est = fresh_estimator(comp.est)
    comp.mission.est = comp.est


def control(comp, t: float, lost_for: float):
    """The core's call at each control period of a follow session (core._control, before
    its loss rules): the packets of a search step, or None to let the core go on (no
    search: following, the core's own hold, or re-acquired this period)."""
    from vtrack.companion.commands import attitude_target_msg, gimbal_rate_msg
    from vtrack.wire.records import Event

    s: Search | None = comp.search
    if s is None:
        return None
    fresh = comp.last_ok is not None and lost_for <= s.lim.lost_after(comp.cfg.loss_hold_s)
    if s.active and fresh and comp.est.valid and comp.att is not None:
        s.observe(t, comp.est, comp.att, comp.gim[0], comp.gim[1])
    if s.active and fresh and s.ready(t, np.asarray(comp.att) @ comp.odo[1]):
        took = s.found(t)
        comp.event(Event.REACQUIRED.text(f"after {took:.1f} s, attempt {s.attempts}"))
        comp.mission.on_engage()  # the feed-forward restarts: no stale velocity
        comp.mission.est = comp.est
        if s.lim.engage_ramp_s > 0:
            comp.mission.engage_ramp = EngageRamp(t, s.lim.engage_ramp_s)
        return None
    if not (s.active and fresh) and (s.gave_up is not None or fresh or comp.last_ok is None):
        return None  # (seen but not settled: the search's command goes on below)
    if not s.active:
        # only while OFFBOARD is ours (never re-taken) and the estimator has a pose
        if not comp.eng.in_offboard or not comp.est.valid or comp.att is None:
            return None
        comp.event(Event.LEADER_LOST.text(f"{lost_for:.1f} s without the pattern"))
        why, p = s.begin(t, comp.est, comp.att, comp.gim[0], comp.gim[1])
        if why is not None:
            comp.event(Event.SEARCH_GAVE_UP.text(why))
            return None  # the core's hold, then stop
        comp.event(Event.SEARCHING.text(
            f"attempt {s.attempts}/{s.lim.max_attempts}, bearing {s.bearing_deg():.0f} deg, "
            f"{np.linalg.norm(p[:2]):.1f} m"))
        _fresh_estimator(comp)  # the next frame that sees the pattern sets it
        # and a fresh vision: the old one orders the features by where they were before
        # the loss (its tracking state), which can mislabel them once the pattern is back
        comp.vision = comp.mission.make_vision(comp.ref)
    cmd = s.step(t, comp.att, comp.odo[1], comp.gim[0], comp.gim[1])
    if cmd is None:  # timed out: streaming stops, the vehicle's failsafe takes over
        comp.event(Event.SEARCH_GAVE_UP.text(s.gave_up))
        comp.end_following("stopped")
        comp.events.append((t, Event.STOPPED_STREAMING.value))
        return [comp.statustext("Vision lost: stopping setpoints")]
    comp.mode = "searching"
    comp.streaming = True
    thrust = cmd.thrust_n / comp.thrust_max
    if comp.thrust_of is not None:
        thrust = comp.thrust_of(-cmd.thrust_n)
    comp.counts["setpoints"] += 1
    return [comp.codec.pack(attitude_target_msg(comp.sysid, t * 1000, cmd.rates, thrust)),
            comp.codec.pack(gimbal_rate_msg(comp.sysid, comp.gim[0], cmd.pan_rate,
                                            cmd.tilt_rate))]
