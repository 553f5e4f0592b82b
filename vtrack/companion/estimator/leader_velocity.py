"""The leader's velocity from the frames the companion already has, and how far to trust
it (issue 15; for the feed-forward of vtrack/companion/control/feedforward.py).

The relative-pose estimator (relative_pose.py) propagates R̄ and x̄_h by (25), (27), (34)
without the leader's terms and, with ``drift_gain`` β > 0, learns them from the frames'
innovations as two drift rates in C: ``x_drift`` ≈ (v_IL^C − S(ω_IL^C) R̄ x_CL*^C) / d*
(the leader's terms of (34), 1/s) and ``w_drift`` ≈ ω_IL^C of (25) (rad/s).  So

    v̂_L^I = R_C^I d* x_drift        ω̂_IL^I = R_C^I w_drift

(m/s and rad/s in I, with the current attitude and pan-tilt).  For a leader driving
level and turning about the vertical with the camera above it, S(ω_IL^C) R̄ x_CL*^C ≈ 0,
so v̂_L^I is its ground velocity; that is what ``/companion/state`` reports and what
summary.json scores against the truth.

**Confidence.**  Each frame's innovation ix (x̄_h, against the estimate at its exposure)
is what the propagation did not explain.  Against a steady unexplained rate e (1/s) the
complementary filter (gain α) settles with ix = e T / α, T the frame interval, so

    mismatch = d* α ‖EMA(ix)‖ / T  (+ the same for the rotation's innovation, × d*)

is the relative speed (m/s) the estimate misses: ≈ 0 once the drift has learnt a steady
leader, ≈ the step in speed right after the leader stops or turns sharply.  Its peak is
held, decaying over ``FadeLimits.mismatch_hold_s``, because the drift rates ring while
they re-learn and the innovations cross zero on the way.  With the
frame's age and the count of frames since the pattern was (re)acquired it sets c of
feedforward.confidence.  Measured noise floor (vision rung, leader-follow, ideal
tracking): a few cm/s against the 5 cm/s where the fade starts.
"""

from __future__ import annotations

import math

import numpy as np

from vtrack.companion.control.feedforward import FadeLimits, clip_norm, confidence

__all__ = ["LeaderVelocity", "Observer", "drive_drift", "clip_accel", "accel_gate_open",
           "rotation_speed"]


class Observer:
    """The feed-forward's own observer of the leader's terms (roa11; not in the seed, key
    ``controller.feedforward_velocity_observer`` = [α, β] or [α, β, γ]): a second
    :class:`RelativePoseEstimator` with its own gains, fed the same telemetry and the same
    measured frames as the law's, whose drift rates are v̂_L, ω̂_IL.  Only the
    feed-forward reads it (controller.visibility's leader motion and reserve keep the
    estimator's drift and confidence: ff_sources.LeaderFeedForward.vel_vis); the law's
    R̄, x̄_h and their drift stay the estimator's (whose small α keeps the torque quiet).

    As an α-β filter per frame (T = 1/30 s) the law's estimator (α 0.04, β 0.005) has
    ω_n T = √β, ζ = α/(2√β) = 0.28: a 40 % overshoot and ≈ 7 s to settle after a step of
    the leader's speed; [0.25, 0.03] gives ζ = 0.72 and ≈ 1 s.  γ > 0 adds an
    acceleration state (an α-β-γ filter, the constant-acceleration model): x_drift grows
    by a·T each frame, a by γ·ix/T², so a ramp of the leader's speed is followed without
    the constant lag of the two-state filter (0.13 m/s on a 0.5 m/s² ramp for [0.25,
    0.03]; < 0.03 with γ = 0.002, which overshoots ≈ 0.1 m/s once the ramp ends).

    ``accel_max`` A > 0 (roa13, key ``controller.leader_accel_max_m_s2``; 0 = off): the
    acceleration state is clipped to the leader's known bound, ‖d*·x_acc‖ ≤ A (m/s², the
    norm is the same in C and I), and ω's to ‖w_acc‖ ≤ A/d* (rad/s²) — :func:`clip_accel`.
    ``follow(src, learn=False)`` (the gate of ``controller.feedforward_accel_gate``) drops the
    acceleration state and does not learn it on that frame: the observer is then the
    two-state α-β filter.
    """

    def __init__(self, d_star: float, gain: float, drift_gain: float, accel_gain: float = 0.0,
                 accel_max: float = 0.0):
        from vtrack.companion.estimator.relative_pose import RelativePoseEstimator
        self.est = RelativePoseEstimator(d_star, gain=gain, drift_gain=drift_gain)
        self.accel_gain = float(accel_gain)
        self.accel_max = float(accel_max)
        self.d_star = float(d_star)
        self.x_acc = np.zeros(3)  # d/dt of x_drift (1/s², C)
        self.w_acc = np.zeros(3)
        self._t_tel = -math.inf
        self._t_meas = None

    def follow(self, src, learn: bool = True):
        """Feed what ``src`` (the law's estimator) has received since the last call;
        ``learn`` False: no acceleration state on this frame (it is dropped)."""
        o = self.est
        new = []
        for tel in reversed(src.tel):  # the samples since the last call, newest first
            if tel.t <= self._t_tel:
                break
            new.append(tel)
        for tel in reversed(new):
            o.on_telemetry(tel)
            self._t_tel = tel.t
        m = getattr(src, "last_measurement", None)
        if m is None or m[0] == self._t_meas:
            return False
        t_prev = o._t_prev_meas
        o.on_measurement(*m)
        self._t_meas = m[0]
        if self.accel_gain > 0 and not learn:
            self.x_acc = np.zeros(3)
            self.w_acc = np.zeros(3)
        elif self.accel_gain > 0 and o.innovation is not None and t_prev is not None \
                and m[0] > t_prev:
            T = m[0] - t_prev
            _, ir, ix, _ = o.innovation
            self.x_acc = self.x_acc + self.accel_gain * np.asarray(ix) / (T * T)
            self.w_acc = self.w_acc + self.accel_gain * np.asarray(ir) / (T * T)
            if self.accel_max > 0:
                self.x_acc, self.w_acc = clip_accel(self.x_acc, self.w_acc, self.d_star,
                                                    self.accel_max)
            o.x_drift = o.x_drift + self.x_acc * T
            o.w_drift = o.w_drift + self.w_acc * T
        return True


def clip_accel(x_acc, w_acc, d_star: float, a_max: float):
    """The observer's acceleration state within a known bound on the leader's acceleration
    (roa13; ``controller.leader_accel_max_m_s2``): x_acc (1/s², C; d*·x_acc is the leader's
    term of (34) differentiated, m/s²) scaled to ‖d*·x_acc‖ ≤ a_max, w_acc (rad/s², C)
    to ‖w_acc‖ ≤ a_max/d* (the tangential acceleration of a point d* away); a_max ≤ 0:
    unchanged.  A ramp within the bound is followed as by the unclipped α-β-γ filter; what
    the follower's own transient (a yaw turn, the climb) makes look like a larger leader
    acceleration is cut to it."""
    if a_max <= 0:
        return np.asarray(x_acc, float), np.asarray(w_acc, float)
    x = clip_norm(np.asarray(x_acc, float) * d_star, a_max) / d_star
    w = clip_norm(w_acc, a_max / d_star)
    return x, w


def drive_drift(est, obs_est, t: float, tau: float) -> None:
    """The law's estimator ``est`` propagates with the observer's rates (roa12; both
    :class:`RelativePoseEstimator`, rates in the camera frame C) plus a pull toward the
    observer's estimate at time t over ``tau`` s:

        x_drift = x_drift_obs + (x̄_h,obs − x̄_h) / τ            (1/s; the leader's term of (34) / d*)
        w_drift = w_drift_obs + log(R̄_obs R̄ᵀ) / τ             (rad/s; ω_IL^C of (25))

    so from now on ``est`` carries the observer's v̂_L, ω̂_IL in its propagation (_prop) and
    converges to the observer's R̄, x̄_h with time constant τ as a rate, never as a step
    (each step of R̄ or x̄_h is a torque kick through (58)).  Its own β learning restarts
    from these at its next frame and is overwritten at the next call.

    Why: the estimator's own drift is an α-β filter, α = 0.04, β = 0.005 per frame
    (T = 1/30 s; ω_n = √β/T = 2.1 rad/s, ζ = α/(2√β) = 0.28).  Against a leader ramping at
    a its steady-state errors are e_v = a T (α/β − ½) ≈ 0.125 m/s and, in x̄_h,
    e_x = a T² (1 − α)/β /d*: d* e_x ≈ 0.107 m at a = 0.5 m/s², what the law does not see
    (and more through the transient of a 1.6 s ramp: underdamped).  Handing it only the
    observer's velocity does not remove that: with a velocity error e_v its α corrections
    leave e_v T (1 − α)/α ≈ 0.10 m for the observer's e_v ≈ 0.13 m/s.  The observer
    ([0.25, 0.03]) has d* e_x = a T² (1 − α)/β ≈ 0.014 m; with the pull the estimator
    follows that within τ, the frames' noise low-passed by τ on top of the observer's α."""
    o = obs_est.estimate(t)
    e = est.estimate(t)
    if o is None or e is None or tau <= 0:
        return
    from vtrack.geometry.so3 import log_so3
    Ro, xo = o
    Re, xe = e
    est.x_drift = np.asarray(obs_est.x_drift, float) + (np.asarray(xo, float) -
                                                        np.asarray(xe, float)) / tau
    est.w_drift = np.asarray(obs_est.w_drift, float) + log_so3(Ro @ Re.T) / tau


def rotation_speed(ir, d_star: float, lever: float) -> float:
    """The relative speed (m/s per unit of rate) a rotation error ``ir`` (C, rad or rad/s)
    stands for in the mismatch (roa13): ‖diag(d*, d*, ℓ)·ir‖.  A rotation about C's x or y
    axis moves the pattern, d* away along the optical axis, by d*·|ir| (what the
    mismatch's d*·‖ir‖ assumed for every axis); one about the optical axis (z of C) turns
    it about itself, its points moving by at most its own radius ℓ — the leader turning in
    place under the camera, which does not make v̂_L wrong (the staircase's 90° turns held
    c at 0 for 1.5 s up to the re-start, docs/REACQUIRE.md, roa12)."""
    r = np.asarray(ir, float)
    return float(math.sqrt(d_star * d_star * (r[0] * r[0] + r[1] * r[1]) +
                           lever * lever * r[2] * r[2]))


def accel_gate_open(c_prev: float, gate: float) -> bool:
    """Whether the observer's acceleration state may learn on this frame (roa13, key
    ``controller.feedforward_accel_gate`` g; 0 = always, as before): only while the last
    confidence c ≥ g, i.e. while the observer's innovations agree with its estimate
    (the mismatch below the fade's ramp) — a steady ramp of the leader's speed, followed
    with the lag a·T·(α/β − ½) of the two-state filter, keeps c = 1; the follower's own
    transient (a turn, the climb from a far start) and a stop do not, and there γ would
    turn the innovations into an acceleration the leader does not have."""
    return gate <= 0 or c_prev >= gate


class LeaderVelocity:
    """Reads a :class:`RelativePoseEstimator` each control period: (v̂_L^I, ω̂_IL^I, c).

    ``observer`` = (α, β[, γ]): v̂_L, ω̂_IL and the mismatch from the feed-forward's own
    :class:`Observer` instead of the estimator's drift rates (None: those, as before).
    ``recovery_frames`` N > 0: the mismatch's held peak is released once N frames in a row
    show a mismatch below ``mismatch_full_m_s`` — the estimate agrees with the frames
    again — instead of decaying over ``mismatch_hold_s`` (0: the hold, as before).
    ``drive_estimator`` τ > 0 (roa12, key ``controller.feedforward_observer_drift_s``;
    needs ``observer``): once the observer has seen ``lim.frames_full`` frames since
    (re)acquisition, :func:`drive_drift` sets the drift rates of the estimator it follows
    each call, so the law's R̄, x̄_h are propagated with the observer's v̂_L, ω̂_IL and pulled
    toward its R̄, x̄_h over τ.
    ``accel_max`` (m/s², roa13, ``controller.leader_accel_max_m_s2``) and ``accel_gate``
    (``controller.feedforward_accel_gate``): the observer's γ state clipped to the
    leader's known acceleration bound (:func:`clip_accel`) and learnt only while the
    last c ≥ the gate (:func:`accel_gate_open`); 0 = off, as before.
    ``yaw_lever`` ℓ > 0 (m, roa13, ``controller.feedforward_mismatch_yaw_lever_m``): the
    mismatch's rotation part weighs the rotation about the optical axis by ℓ instead of d*
    (:func:`rotation_speed`); 0 = d* for every axis, as before.
    ``drift_gate`` g (roa13, ``controller.feedforward_observer_drift_gate``): with
    ``drive_estimator``, the estimator is driven only while the last c ≥ g (its own drift
    otherwise); 0 = always, as before.
    """

    def __init__(self, lim: FadeLimits = FadeLimits(), ema_frames: float = 8.0,
                 observer=None, recovery_frames: int = 0, drive_estimator: float = 0.0,
                 accel_max: float = 0.0, accel_gate: float = 0.0, yaw_lever: float = 0.0,
                 drift_gate: float = 0.0):
        self.lim = lim
        self.drift_gate = float(drift_gate)
        self.yaw_lever = float(yaw_lever)
        self.accel_max = float(accel_max)
        self.accel_gate = float(accel_gate)
        self.k_ema = 2.0 / (ema_frames + 1.0)
        self.observer_gains = tuple(observer) if observer else None
        self.recovery_frames = int(recovery_frames)
        self.drive_estimator = float(drive_estimator)
        self.obs = None  # Observer, made at the first valid estimate
        self._src = None  # the estimator it follows (a fresh one after a search: restart)
        self.frames = 0  # frames used since the pattern was (re)acquired
        self.agree = 0  # frames in a row with the mismatch below mismatch_full_m_s
        self.t_frame = None  # exposure time of the last frame seen
        self.ema_x = np.zeros(3)
        self.ema_r = np.zeros(3)
        self.mismatch = math.inf  # m/s; inf until a frame has been compared
        self.v_L_I = np.zeros(3)
        self.w_L_I = np.zeros(3)
        self.weight = 0.0

    def reset(self):
        self.__init__(self.lim, 2.0 / self.k_ema - 1.0, self.observer_gains,
                      self.recovery_frames, self.drive_estimator, self.accel_max,
                      self.accel_gate, self.yaw_lever, self.drift_gate)

    def _on_frame(self, est, t_exp: float):
        gap = math.inf if self.t_frame is None else t_exp - self.t_frame
        if gap > self.lim.age_zero_s:  # first frame, or re-acquired after a loss
            self.frames = 0
            self.agree = 0
            self.ema_x[:] = 0.0
            self.ema_r[:] = 0.0
            self.mismatch = math.inf
        self.t_frame = t_exp
        self.frames += 1
        inn = getattr(est, "innovation", None)
        if inn is None or inn[0] != t_exp or not (inn[3] > 0):
            return
        _, ir, ix, T = inn
        k = self.k_ema
        self.ema_x = (1 - k) * self.ema_x + k * np.asarray(ix, float)
        self.ema_r = (1 - k) * self.ema_r + k * np.asarray(ir, float)
        if self.frames >= 2:
            if self.yaw_lever > 0:  # roa13: the rotation about the optical axis at ℓ
                m = est.gain * (est.d_star * float(np.linalg.norm(self.ema_x)) +
                                rotation_speed(self.ema_r, est.d_star, self.yaw_lever)) / T
            else:
                m = est.d_star * est.gain * (float(np.linalg.norm(self.ema_x)) +
                                             float(np.linalg.norm(self.ema_r))) / T
            held = self.mismatch * math.exp(-T / self.lim.mismatch_hold_s) \
                if math.isfinite(self.mismatch) else 0.0
            self.agree = self.agree + 1 if m < self.lim.mismatch_full_m_s else 0
            if self.recovery_frames > 0 and self.agree >= self.recovery_frames:
                self.mismatch = m  # the innovation test passed: no hold
            else:
                self.mismatch = max(m, held)  # peak, held and decaying

    def update(self, est, t: float, R_I_C):
        """(v̂_L^I m/s, ω̂_IL^I rad/s, c) at time t; ``R_I_C`` camera → inertial now."""
        if est is None or not est.valid or R_I_C is None:
            self.weight = 0.0
            return self.v_L_I, self.w_L_I, 0.0
        src = est
        if self.observer_gains is not None:
            if self.obs is None or self._src is not est:  # first, or a fresh estimator
                self.obs, self._src = Observer(est.d_star, *self.observer_gains,
                                               accel_max=self.accel_max), est
            self.obs.follow(est, learn=accel_gate_open(self.weight, self.accel_gate))
            src = self.obs.est
            if not src.valid:
                self.weight = 0.0
                return self.v_L_I, self.w_L_I, 0.0
        if src.t_meas is not None and src.t_meas != self.t_frame:
            self._on_frame(src, src.t_meas)
        if self.drive_estimator > 0 and src is not est and self.frames >= self.lim.frames_full \
                and accel_gate_open(self.weight, self.drift_gate):
            drive_drift(est, src, t, self.drive_estimator)
        R_I_C = np.asarray(R_I_C, dtype=float)
        self.v_L_I = R_I_C @ (src.d_star * np.asarray(src.x_drift, float))
        self.w_L_I = R_I_C @ np.asarray(src.w_drift, float)
        self.weight = confidence(est.age(t), self.frames, self.mismatch, self.lim)
        return self.v_L_I, self.w_L_I, self.weight
