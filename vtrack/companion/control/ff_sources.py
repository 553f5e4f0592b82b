"""Where the feed-forward's known terms come from, per mission, with their small state
(δ̄_I's low-pass, the leader-velocity confidence).  The terms themselves are the pure
functions of feedforward.py; the model, vision and SITL rungs all build them here.

- :class:`LeaderFeedForward`: v̂_L, ω̂_IL from the relative-pose estimator's drift rates
  (vtrack/companion/estimator/leader_velocity.py), faded by their confidence.
- :class:`TrackFeedForward`: R_I^F ẋ_IF_d and ω_IC_d^C from the recorded sequence
  (vtrack/companion/estimator/desired_rates.py), faded at the sequence's ends and when
  the live estimate is stale.
"""

from __future__ import annotations

import numpy as np

import dataclasses

from vtrack.companion.control.feedforward import (FadeLimits, FeedForward, clip_norm, dob_step,
                                                  known_acceleration, leader_follow_terms,
                                                  lowpass, ramp, slew, tracking_terms)
from vtrack.companion.estimator.desired_rates import DesiredRates
from vtrack.companion.estimator.leader_velocity import LeaderVelocity
from vtrack.geometry.pantilt import R_F_C

__all__ = ["LeaderFeedForward", "TrackFeedForward"]


class _DeltaBar:
    """δ̄_I = R_F^I δ low-passed in I (feedforward.py's module docstring)."""

    def __init__(self):
        self.y = None
        self.t = None

    def step(self, t: float, R_I_F, delta) -> np.ndarray:
        target = np.asarray(R_I_F, float) @ np.asarray(delta, float)
        self.y = lowpass(self.y, target, 0.0 if self.t is None else t - self.t)
        self.t = t
        return self.y


class Disturbance:
    """N̂1/m (m/s², F) by :func:`feedforward.dob_step` from telemetry v, ω, the attitude and
    the thrust last commanded (:meth:`applied`).  ``tau`` ≤ 0: off (d̂ = None)."""

    def __init__(self, tau: float):
        self.tau = float(tau)
        self.z = self.d = self.t = None
        self.f_prev = None
        self.u1 = None  # the thrust applied since the last step (N, ≤ 0 lifts)

    def step(self, g, t, v, w, R_I_F):
        if self.tau <= 0 or R_I_F is None:
            return None
        dt = 0.0 if self.t is None else t - self.t
        if self.t is not None and dt <= 0:
            return self.d
        f = self.f_prev if self.f_prev is not None else np.zeros(3)
        d = self.d if self.d is not None else np.zeros(3)
        self.z, self.d = dob_step(self.z, d, f, v, dt, self.tau)
        self.t = t
        u1 = self.u1 if self.u1 is not None else -g.mass * g.gravity
        self.f_prev = known_acceleration(v, w, u1, R_I_F, g.mass,
                                         g.gravity if g.gravity_feedforward else None)
        return self.d

    def applied(self, u1: float):
        self.u1 = float(u1)


class _Fed:
    """What is fed, in I: c·v̂ and c·ω̂ slew-limited (FadeLimits.accel_*, rate_*)."""

    def __init__(self, lim: FadeLimits):
        self.lim, self.v, self.w, self.t = lim, None, None, None

    def step(self, t, v_I, w_I, c, seen: bool = False, confident: float = 0.0):
        """``seen``: the frames are fresh (the law acts on every change): fade out at
        ``accel_down_seen_m_s2``, else at ``accel_down_m_s2`` (FadeLimits).
        ``confident`` A > 0 (roa13, ``controller.feedforward_fade_confident_m_s2``): while
        c = 1 and the frames are fresh the fed velocity follows v̂ at up to A both ways
        (at least the rates above): a leader decelerating at the fade-down rate was
        otherwise never caught up with before its ramp ended (docs/REACQUIRE.md, roa12)."""
        lim = self.lim
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        down = min(lim.accel_down_m_s2, lim.accel_down_seen_m_s2) if seen \
            else lim.accel_down_m_s2
        up = lim.accel_up_m_s2
        if confident > 0 and seen and c >= 1.0:
            up, down = max(up, confident), max(down, confident)
        self.v = slew(self.v, c * clip_norm(v_I, lim.max_speed_m_s), dt, up, down)
        self.w = slew(self.w, c * clip_norm(w_I, lim.max_rate_rad_s), dt, lim.rate_up_rad_s2,
                      lim.rate_down_rad_s2)
        return self.v, self.w


class LeaderFeedForward:
    def __init__(self, lim: FadeLimits = FadeLimits(), dob_tau: float = 0.0):
        self.lim = lim
        self.dob = Disturbance(dob_tau)
        self.vel = LeaderVelocity(lim)
        # controller.visibility's leader motion and reserve (roa10) read the law's estimator
        # (its drift and their confidence) even when the feed-forward has its own observer
        # (roa11): with the observer's faster confidence the reserve went too early and the
        # figure-eight from 5 m at yaw π lost the pattern on SITL (docs/REACQUIRE.md)
        self.vel_vis = None
        self.v_vis_I = None
        self.dbar = _DeltaBar()
        self.fed = _Fed(lim)
        self.last: FeedForward | None = None
        self.v_est_I = None  # v̂_L^I unfaded (clipped), while the frames are fresh

    def leader_velocity_C(self, mode: str, R_I_C):
        """The leader's predicted velocity in C (m/s) for controller.visibility's
        ``leader_motion`` (control/visibility.py): "fed" = what the feed-forward feeds
        (c·v̂ slew-limited, in I), "estimate" = v̂_L unfaded while the last frame is younger
        than ``age_zero_s`` (never a stale one); None for "none" or nothing yet."""
        v_est = self.v_est_I if self.vel_vis is None else self.v_vis_I
        v = self.fed.v if mode == "fed" else v_est if mode == "estimate" else None
        if v is None or R_I_C is None:
            return None
        return np.asarray(R_I_C, float).T @ np.asarray(v, float)

    def reserve_m_s(self, mode: str, v_max: float) -> float:
        """The leader speed (m/s) controller.visibility must budget beyond the velocity
        :meth:`leader_velocity_C` gives it: v_max (1 − c), c the confidence in v̂_L (0 for
        ``mode`` "none")."""
        vel = self.vel if self.vel_vis is None else self.vel_vis
        c = 0.0 if mode == "none" else float(np.clip(vel.weight, 0.0, 1.0))
        return float(v_max) * (1.0 - c)

    def step(self, g, t: float, est, R_I_F, pan: float, tilt: float, v=None,
             w_body=None) -> FeedForward | None:
        """The FeedForward of (36'), (57') now, or None (no attitude yet); ``v``, ``w_body``:
        telemetry v_IF^F, ω_IF^F, for the disturbance observer."""
        if R_I_F is None:
            return None
        fm = tuple(getattr(g, "fade_mismatch", ()))  # controller.feedforward_fade_mismatch_m_s
        fd = float(getattr(g, "fade_down_seen", self.lim.accel_down_seen_m_s2))
        fu = float(getattr(g, "fade_up", self.lim.accel_up_m_s2))
        want = dataclasses.replace(self.lim, accel_down_seen_m_s2=fd, accel_up_m_s2=fu)
        if len(fm) == 2:
            want = dataclasses.replace(want, mismatch_full_m_s=float(fm[0]),
                                       mismatch_zero_m_s=float(fm[1]))
        if want != self.lim:
            self.lim = want
            self.vel.lim = self.fed.lim = self.lim
        obs = tuple(getattr(g, "velocity_observer", ())) or None  # roa11
        rec = int(getattr(g, "recovery_frames", 0))
        drv = float(getattr(g, "observer_drift", 0.0)) if obs is not None else 0.0  # roa12
        amax = float(getattr(g, "leader_accel_max", 0.0))  # roa13
        gate = float(getattr(g, "accel_gate", 0.0))
        lever = float(getattr(g, "mismatch_yaw_lever", 0.0))
        dgate = float(getattr(g, "drift_gate", 0.0))
        if (obs, rec, drv, amax, gate, lever, dgate) != (
                self.vel.observer_gains, self.vel.recovery_frames, self.vel.drive_estimator,
                self.vel.accel_max, self.vel.accel_gate, self.vel.yaw_lever,
                self.vel.drift_gate):
            self.vel = LeaderVelocity(self.lim, observer=obs, recovery_frames=rec,
                                      drive_estimator=drv, accel_max=amax, accel_gate=gate,
                                      yaw_lever=lever, drift_gate=dgate)
            self.vel_vis = LeaderVelocity(self.lim) if obs is not None else None
        if self.vel_vis is not None:
            self.vel_vis.lim = self.lim
        d = self.dob.step(g, t, v, w_body, R_I_F) if v is not None else None
        R_I_C = np.asarray(R_I_F, float) @ R_F_C(pan, tilt)  # camera → inertial
        v, w, c = self.vel.update(est, t, R_I_C)
        if self.vel_vis is not None:
            fresh_v = est is not None and est.valid and est.age(t) <= self.lim.age_zero_s
            v_vis = self.vel_vis.update(est, t, R_I_C)[0]
            self.v_vis_I = clip_norm(v_vis, self.lim.max_speed_m_s) if fresh_v else None
        fresh = est is not None and est.valid and est.age(t) <= self.lim.age_zero_s
        self.v_est_I = clip_norm(v, self.lim.max_speed_m_s) if fresh and v is not None \
            else None
        seen = est is not None and est.valid and est.age(t) <= self.lim.age_full_s
        v, w = self.fed.step(t, v, w, c, seen, float(getattr(g, "fade_confident", 0.0)))
        dbar = self.dbar.step(t, R_I_F, g.delta)
        ff = leader_follow_terms(g.feedforward, v, w, 1.0, R_I_C, dbar, self.lim)
        lead = (R_I_C.T @ v, float(est.d_star)) if g.feedforward != "none" and est is not None \
            else None
        self.last = dataclasses.replace(ff, weight=c, d=d, leader=lead)
        return self.last


class TrackFeedForward:
    def __init__(self, lim: FadeLimits = FadeLimits(), dob_tau: float = 0.0):
        self.lim = lim
        self.dob = Disturbance(dob_tau)
        self.rates: DesiredRates | None = None
        self._for = None  # the DesiredTrack the rates were computed from
        self.dbar = _DeltaBar()
        self.fed = _Fed(lim)
        self.last: FeedForward | None = None
        self.v_d_I = None  # the desired velocity now, in I (m/s), for the logs

    def step(self, g, t_track: float, desired, d_star: float, Rb, Rbd, pan: float,
             tilt: float, R_I_F, age_s: float = 0.0, v=None, w_body=None) -> FeedForward | None:
        """The FeedForward of (93'), (103') at the tracker's time ``t_track`` (s from its
        start); ``age_s``: the live estimate's last frame age (a stale R̄ fades it)."""
        if R_I_F is None or desired is None:
            return None
        d = self.dob.step(g, t_track, v, w_body, R_I_F) if v is not None else None
        if self._for is not desired:
            self.rates, self._for = DesiredRates.of(desired, d_star), desired
        v_Cd, w_Cd, c = self.rates.at(t_track)
        c *= ramp(age_s, self.lim.age_full_s, self.lim.age_zero_s)
        R_IF = np.asarray(R_I_F, float)
        R_e = np.asarray(Rb, float) @ np.asarray(Rbd, float).T  # (85): C_d → C
        R_I_C = R_IF @ R_F_C(pan, tilt)  # camera → inertial
        # in I, to be slew-limited there: ẋ_IF_d = R_C^I R_e (R_I^{C_d} ẋ_IF_d)
        self.v_d_I = R_I_C @ (R_e @ v_Cd)
        v_I, w_I = self.fed.step(t_track, self.v_d_I, R_I_C @ (R_e @ w_Cd), c)
        v_d_F = R_IF.T @ v_I  # R_I^F ẋ_IF_d
        w_d_C = R_I_C.T @ w_I  # ω_IC_d^C
        dbar = self.dbar.step(t_track, R_I_F, g.delta)
        ff = tracking_terms(g.feedforward, v_d_F, w_d_C, 1.0, R_I_F, dbar, self.lim)
        des = None
        if g.feedforward != "none":  # the fed rates, back in C_d
            R_CdI = (R_I_C @ R_e).T
            des = (R_CdI @ v_I, R_CdI @ w_I, float(d_star))
        self.last = dataclasses.replace(ff, weight=c, d=d, desired=des)
        return self.last
