"""Feed-forward of the seed's known-but-unused terms (issue 15; not in the seed: the
scenario key ``controller.feedforward``, docs/FEEDFORWARD.md for the Lyapunov argument).

The seed's laws treat the leader's motion (34), (40) and the desired trajectory's
velocity (90), (101) as unknown and only bound them with the robust term, and δ of
(36)/(93) leaves a standing offset (docs/ERRATA.md E4).  Both can be measured, so the
modified laws add *known* terms:

    r_p' = r_p + a                                              (36') / (93')
    U'   = U − [0; L_ω w]                                       (57') / (103')

``a`` (m/s) is in r_p's frame (C for leader-following, F for tracking) and ``w``
(rad/s, in C) is the known part of the angular-velocity term of (40)/(101):

=================  ========================================  =====================================
mode               leader-follow (36), (40)                  tracking (93), (101)
=================  ========================================  =====================================
``none``           a = 0, w = 0 (the law as printed)         a = 0, w = 0
``velocity``       a = c R_I^C v̂_L  (leader velocity)        a = −c R_I^F ẋ_IF_d (desired velocity)
                   w = c R_I^C ω̂_IL                          w = c ω̂_IC_d^C
``velocity+delta`` also a −= R_I^C δ̄_I                       also a −= R_I^F δ̄_I
=================  ========================================  =====================================

c ∈ [0, 1] is the estimate's confidence (:func:`confidence`): the feed-forward fades
out when the pattern is lost, in the first frames after an acquisition, and when the
frames disagree with the estimate (a leader that stops or turns sharply), so a stale
velocity is never fed.  δ̄_I is R_F^I δ low-passed *in the inertial frame*
(:func:`lowpass`, time constant ``DELTA_TAU_S``): at rest it cancels R_F^C δ of (36)
(R_I^F δ̄_I = δ of (93)), so x̄_h → 0 (e_p → 0) instead of −R_F^C δ / k_p.  Why in I and
low-passed, not simply a = −R_F^C δ: the coupling that makes B̄ of (41)/(96) invertible
*is* the −S(ω) r_p regrouping acting on that offset (docs/ERRATA.md E4/E5); a term fixed
in the body frame would cancel it and leave the lateral loop a double integrator.
Every term of ``a`` is (nearly) an inertial vector seen from the moving frame, so
ȧ + S(ω) a is small (the leader's or the path's acceleration, the filter's slow drift)
and stays in the bound (docs/FEEDFORWARD.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MODES", "FeedForward", "FadeLimits", "ramp", "confidence", "clip_norm",
           "lowpass", "slew", "leader_follow_terms", "tracking_terms", "DELTA_TAU_S",
           "known_acceleration", "dob_step"]

MODES = ("none", "velocity", "velocity+delta")
# δ̄_I's low-pass time constant (s): slow against the loop's ω (the coupling survives),
# and, started from zero at engagement, δ's cancellation comes in over a few seconds
DELTA_TAU_S = 2.0


@dataclass(frozen=True)
class FeedForward:
    """The known terms of the modified law: ``a`` added to r_p (36')/(93') (m/s, in r_p's
    frame), ``w`` the known angular velocity of (40)/(101) (rad/s, in C), ``d`` the
    disturbance observer's N̂1/m (m/s², body frame F) cancelled in U's translational block
    (57'')/(103''), ``weight`` the confidence c the velocity parts were scaled by."""

    a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    weight: float = 0.0
    d: np.ndarray | None = None
    # tracking: the desired camera's known motion (R_I^{C_d} ẋ_IF_d m/s, ω_IC_d^{C_d} rad/s,
    # d* m), faded as ``a`` is, for U̇_n1 of (104) (trajectory_tracker.Un_dot_known)
    desired: tuple | None = None
    # leader-following: the leader's known term of (34) (d*·, m/s in C) and d* (m), faded
    # as ``a``, for U̇_n1 of (58) (leader_follower.Un_dot_known)
    leader: tuple | None = None


@dataclass(frozen=True)
class FadeLimits:
    """When the feed-forward fades (each a linear ramp between its two values)."""

    age_full_s: float = 0.1  # last frame this old: full weight ...
    age_zero_s: float = 0.4  # ... this old: none (the pattern is lost: no stale velocity)
    frames_zero: int = 5  # frames since (re)acquisition: none up to this many ...
    frames_full: int = 30  # ... full from this many (≈1 s at 30 Hz: the drift re-learnt)
    mismatch_full_m_s: float = 0.05  # unexplained relative speed: full weight below ...
    mismatch_zero_m_s: float = 0.25  # ... none above (a stop, a sharp turn)
    # the mismatch is held at its peak, decaying with this time constant (s): right after a
    # stop or a re-acquisition the drift rates ring for a second or two while innovations
    # pass through zero, and the weight must not come back before they settle
    mismatch_hold_s: float = 1.0
    max_speed_m_s: float = 3.0  # the velocity fed is clipped to this norm
    max_rate_rad_s: float = 0.5  # the angular velocity fed is clipped to this norm
    # The fed velocity (in I) moves toward c·v̂ at most this fast (m/s²): a step of r_p of
    # (36) is a step of ω_n through k_r/δ3 (≈ 20 s/m), and feeding the full leader speed
    # in 0.3 s tilted the follower until the pattern left the view (model rung, measured).
    # Fading out is faster: a stale velocity goes within ≈ 0.3 s.
    accel_up_m_s2: float = 0.25
    accel_down_m_s2: float = 2.0
    # ... but only once the frames are ageing (the pattern is being lost, ``age_full_s``):
    # while they are fresh the law acts on every change of what is fed, and a fade (the
    # mismatch ramp dithering with the innovations' noise, a stop) moves at most this fast
    # (m/s², ``controller.feedforward_fade_down_m_s2``).  At 2 m/s² each dip of c was a
    # 0.02 m/s step of r_p per 10 ms tick, 0.4 rad/s of ω_n through k_r/δ3 = 20 s/m, where
    # 5 N·m on 0.4 kg·m² follows 0.125: τ_y saturated, the body lagged its ω_n, the
    # gimbal (following its own command) turned the camera by −η, the innovations and so
    # the mismatch grew, c dipped again (SITL re-acquire flight, 13.8-14.3 s, issue 15).
    # 0.5 m/s² asks ≤ 10 rad/s² of ω_n, inside the 12.5 the torque gives.
    accel_down_seen_m_s2: float = 0.5
    rate_up_rad_s2: float = 0.05  # the same for the fed angular velocity
    rate_down_rad_s2: float = 0.5


def ramp(x: float, full: float, zero: float) -> float:
    """1 for x on ``full``'s side, 0 on ``zero``'s, linear between (full ≠ zero)."""
    if not math.isfinite(x):
        return 0.0
    u = (x - full) / (zero - full)
    return float(min(1.0, max(0.0, 1.0 - u)))


def confidence(age_s: float, frames: int, mismatch_m_s: float,
               lim: FadeLimits = FadeLimits()) -> float:
    """c ∈ [0, 1]: the product of three ramps, on the last frame's age (s), the frames
    used since the pattern was (re)acquired, and the relative speed the frames show and
    the estimate does not explain (m/s)."""
    return (ramp(age_s, lim.age_full_s, lim.age_zero_s)
            * ramp(float(frames), float(lim.frames_full), float(lim.frames_zero))
            * ramp(mismatch_m_s, lim.mismatch_full_m_s, lim.mismatch_zero_m_s))


def clip_norm(v, vmax: float) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if not math.isfinite(n):
        return np.zeros_like(v)
    return v * (vmax / n) if n > vmax > 0 else v


def lowpass(y, target, dt: float, tau: float = DELTA_TAU_S) -> np.ndarray:
    """One exact step of ẏ = (target − y)/τ (target held over dt); None starts from 0."""
    target = np.asarray(target, dtype=float)
    if y is None:
        y = np.zeros_like(target)
    k = 1.0 - math.exp(-max(dt, 0.0) / tau)
    return y + k * (target - y)


def slew(y, target, dt: float, up: float, down: float) -> np.ndarray:
    """y moved toward ``target`` by at most ``up``·dt (when that grows ‖y‖) or
    ``down``·dt (when it shrinks it), in norm; None starts from 0."""
    target = np.asarray(target, dtype=float)
    y = np.zeros_like(target) if y is None else np.asarray(y, dtype=float)
    step = target - y
    rate = up if float(np.linalg.norm(target)) > float(np.linalg.norm(y)) else down
    return y + clip_norm(step, rate * max(dt, 0.0))


def leader_follow_terms(mode: str, v_L_I, w_L_I, weight: float, R_I_C, delta_bar_I,
                        lim: FadeLimits = FadeLimits()) -> FeedForward:
    """(a, w) of (36'), (57') for leader-following.

    ``v_L_I`` (m/s) and ``w_L_I`` (rad/s): the leader's terms of (34), (25) estimated and
    expressed in I — d*·(leader term of ẋ_h) = v_IL − S(ω_IL) R̄ x_CL* and ω_IL; ``R_I_C``
    camera → inertial (the current attitude and pan-tilt); ``delta_bar_I`` = δ̄_I.
    """
    if mode == "none":
        return FeedForward()
    R_CI = np.asarray(R_I_C, dtype=float).T  # R_I^C: inertial → camera
    c = float(weight)
    a = c * (R_CI @ clip_norm(v_L_I, lim.max_speed_m_s))  # (36'): the leader's velocity
    w = c * (R_CI @ clip_norm(w_L_I, lim.max_rate_rad_s))  # (40): L_ω ω_IL^C, known part
    if mode == "velocity+delta" and delta_bar_I is not None:
        a = a - R_CI @ np.asarray(delta_bar_I, dtype=float)  # cancels R_F^C δ at rest
    return FeedForward(a, w, c)


def tracking_terms(mode: str, v_d_F, w_d_C, weight: float, R_I_F, delta_bar_I,
                   lim: FadeLimits = FadeLimits()) -> FeedForward:
    """(a, w) of (93'), (103') for trajectory tracking.

    ``v_d_F`` = R_I^F ẋ_IF_d (m/s, body frame F), ``w_d_C`` = ω_IC_d^C (rad/s), both from
    the recorded sequence (vtrack/companion/estimator/desired_rates.py); ``R_I_F`` body →
    inertial (code convention), for δ̄_I.
    """
    if mode == "none":
        return FeedForward()
    c = float(weight)
    a = -c * clip_norm(v_d_F, lim.max_speed_m_s)  # (93'): R_I^F ẋ_IF_d of (90), known
    w = c * clip_norm(w_d_C, lim.max_rate_rad_s)  # (101): L_ω ω_IC_d^C, known
    if mode == "velocity+delta" and delta_bar_I is not None and R_I_F is not None:
        a = a - np.asarray(R_I_F, dtype=float).T @ np.asarray(delta_bar_I, dtype=float)
    return FeedForward(a, w, c)


def known_acceleration(v, w, u1: float, R_I_F, mass: float, gravity: float | None):
    """The known part of v̇_IF^F of (2), m/s² in F: −S(ω) v + (u1/m) e3 (+ g R_I^F e3 when
    gravity is cancelled on its own, ``controller.gravity_feedforward``; None: left to the
    observer)."""
    f = -np.cross(np.asarray(w, float), np.asarray(v, float)) + np.array([0.0, 0.0, u1 / mass])
    if gravity is not None and R_I_F is not None:
        f = f + gravity * np.asarray(R_I_F, float)[2]
    return f


def dob_step(z, d, f_known, v_now, dt: float, tau: float):
    """A disturbance observer on (2): ż = f_known + d̂, d̂ = (v − z)/τ, so that
    d/dt (v − z) = N1/m − d̂ and d̂ follows N1/m with a first-order lag τ (s).  One Euler
    step over dt with the previous period's f_known and d̂; z None starts at v.
    Returns (z, d̂) now.  Not in the seed (``controller.disturbance_observer_tau_s``)."""
    v_now = np.asarray(v_now, dtype=float)
    if z is None:
        return v_now.copy(), np.zeros(3)
    z = z + max(dt, 0.0) * (np.asarray(f_known, float) + d)
    return z, (v_now - z) / tau
