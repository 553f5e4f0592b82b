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

from vtrack.companion.control.feedforward import FadeLimits, confidence

__all__ = ["LeaderVelocity"]


class LeaderVelocity:
    """Reads a :class:`RelativePoseEstimator` each control period: (v̂_L^I, ω̂_IL^I, c)."""

    def __init__(self, lim: FadeLimits = FadeLimits(), ema_frames: float = 8.0):
        self.lim = lim
        self.k_ema = 2.0 / (ema_frames + 1.0)
        self.frames = 0  # frames used since the pattern was (re)acquired
        self.t_frame = None  # exposure time of the last frame seen
        self.ema_x = np.zeros(3)
        self.ema_r = np.zeros(3)
        self.mismatch = math.inf  # m/s; inf until a frame has been compared
        self.v_L_I = np.zeros(3)
        self.w_L_I = np.zeros(3)
        self.weight = 0.0

    def reset(self):
        self.__init__(self.lim, 2.0 / self.k_ema - 1.0)

    def _on_frame(self, est, t_exp: float):
        gap = math.inf if self.t_frame is None else t_exp - self.t_frame
        if gap > self.lim.age_zero_s:  # first frame, or re-acquired after a loss
            self.frames = 0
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
            m = est.d_star * est.gain * (float(np.linalg.norm(self.ema_x)) +
                                         float(np.linalg.norm(self.ema_r))) / T
            held = self.mismatch * math.exp(-T / self.lim.mismatch_hold_s) \
                if math.isfinite(self.mismatch) else 0.0
            self.mismatch = max(m, held)  # peak, held and decaying

    def update(self, est, t: float, R_I_C):
        """(v̂_L^I m/s, ω̂_IL^I rad/s, c) at time t; ``R_I_C`` camera → inertial now."""
        if est is None or not est.valid or R_I_C is None:
            self.weight = 0.0
            return self.v_L_I, self.w_L_I, 0.0
        if est.t_meas is not None and est.t_meas != self.t_frame:
            self._on_frame(est, est.t_meas)
        R_I_C = np.asarray(R_I_C, dtype=float)
        self.v_L_I = R_I_C @ (est.d_star * np.asarray(est.x_drift, float))
        self.w_L_I = R_I_C @ np.asarray(est.w_drift, float)
        self.weight = confidence(est.age(t), self.frames, self.mismatch, self.lim)
        return self.v_L_I, self.w_L_I, self.weight
