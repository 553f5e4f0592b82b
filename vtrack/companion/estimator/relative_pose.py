"""Propagate R̄ and x̄_h between frames; correct at each frame's exposure time.

docs/DESIGN.md records that the seed's gains diverge with a 30 Hz camera when commands are
held between frames, and hold when the controller runs at telemetry rate on a
propagated estimate.  Open-loop dynamics, leader terms set to zero (the follower cannot
know them, Assumption 6):

    ω_CL^C = −R_F^C ω − R_F^C J_c θ̇_c                  (25), leader term ω_IL^C = 0
    Ṙ̄ = S(ω_CL^C) R̄                                     (27)
    ẋ_h = −R_F^C v / d* − S(ω_IC^C) x̄_h,  ω_IC^C = R_F^C (ω + J_c θ̇_c)
                                                         (34), leader terms = 0

with v = v_IF^F, ω = ω_IF^F from ODOMETRY and θ_c, θ̇_c from the gimbal, each telemetry
sample held until the next (zero-order hold).  R̄ moves on SO(3) by the exponential map.
A frame's measurement replaces the estimate *at its exposure time*; the telemetry
buffered since then is replayed up to now, so camera latency is compensated.
d* comes from the scenario or the reference (the distance at which it was taken).
How wrong it may be, measured on the vision rung (bench/ladder_leader_follow.py
--d-star-scale): 20 % or 40 % too large is harmless (0.788, 0.785 m RMS against 0.796 m),
20 % too small makes 1 of 5 perturbed starts diverge and 40 % too small the nominal one,
because after engaging the flight runs ~1 s on propagation alone while the pattern is
out of view.  When unsure, err high.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from vtrack.geometry.pantilt import J_c, R_F_C
from vtrack.geometry.so3 import exp_so3, log_so3, skew

__all__ = ["Telemetry", "propagate", "propagate_reference", "RelativePoseEstimator"]


@dataclass(frozen=True)
class Telemetry:
    t: float  # s (sim time of the sample)
    v: np.ndarray  # v_IF^F (m/s)
    w: np.ndarray  # ω_IF^F (rad/s)
    pan: float
    tilt: float
    pan_rate: float = 0.0
    tilt_rate: float = 0.0


def propagate(R_bar, xbar_h, tel: Telemetry, dt: float, d_star: float,
              w_extra=None, x_extra=None):
    """One zero-order-hold step of (25)/(27) and (34) with the leader's terms zero.

    ``w_extra`` (rad, C) and ``x_extra`` (C), when given, are added after the step as
    ``R̄ ← exp(S(w_extra)) R̄``, ``x̄_h ← x̄_h + x_extra`` (the estimator's drift rates and
    correction share over the interval, :meth:`RelativePoseEstimator._prop`).

    On plain floats (NumPy's per-call cost dominates on 3-vectors: 12 µs here against
    ~100 µs); ``tests/test_estimator.py`` checks it against the matrix form below.

        R_F^C = R_F_C(θ_p, θ_t)ᵀ (body → camera, (8)),  ω_FC^F = J_c θ̇_c (9)
        ω_IC^C = R_F^C (ω + ω_FC^F),  ω_CL^C = −ω_IC^C                       (25)
        R̄(dt) = exp(S(ω_CL^C dt)) R̄                                          (27)
        x̄_h(dt) = E x̄_h + dt J_l b,  E = exp(S(−ω_IC^C dt)),  b = −R_F^C v / d*  (34)

    (34) is linear in x̄_h: exact for the held inputs; the integral of exp(A s) b is the
    closed form of the left Jacobian J_l of SO(3) at −ω_IC^C dt.
    """
    if dt <= 0:
        return R_bar, xbar_h
    cp, sp = math.cos(tel.pan), math.sin(tel.pan)
    ct, st = math.cos(tel.tilt), math.sin(tel.tilt)
    w0, w1, w2 = _floats3(tel.w)
    v0, v1, v2 = _floats3(tel.v)
    # ω + ω_FC^F in F, then its components in C: R_F^C = (R_C^F)ᵀ, R_C^F of (8) =
    # [[ct, 0, st], [sp st, cp, −sp ct], [−cp st, sp, cp ct]]
    W0, W1, W2 = w0 + tel.pan_rate, w1 + cp * tel.tilt_rate, w2 + sp * tel.tilt_rate
    c0 = ct * W0 + sp * st * W1 - cp * st * W2
    c1 = cp * W1 + sp * W2
    c2 = st * W0 - sp * ct * W1 + cp * ct * W2
    # a = ω_CL^C dt = −ω_IC^C dt: the rotation vector of E (the same for (27) and (34))
    a0, a1, a2 = -c0 * dt, -c1 * dt, -c2 * dt
    th2 = a0 * a0 + a1 * a1 + a2 * a2
    if th2 < 1e-12:
        A, B, C = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        sn, cs = math.sin(th), math.cos(th)
        A, B, C = sn / th, (1.0 - cs) / th2, (th - sn) / (th2 * th)
    # E = I + A S(a) + B S(a)²  (Rodrigues)
    E = ((1.0 - B * (a1 * a1 + a2 * a2), -A * a2 + B * a0 * a1, A * a1 + B * a0 * a2),
         (A * a2 + B * a0 * a1, 1.0 - B * (a0 * a0 + a2 * a2), -A * a0 + B * a1 * a2),
         (-A * a1 + B * a0 * a2, A * a0 + B * a1 * a2, 1.0 - B * (a0 * a0 + a1 * a1)))
    # b = −R_F^C v / d*
    k = -1.0 / d_star
    b0 = k * (ct * v0 + sp * st * v1 - cp * st * v2)
    b1 = k * (cp * v1 + sp * v2)
    b2 = k * (st * v0 - sp * ct * v1 + cp * ct * v2)
    # J_l b = b + B (a × b) + C a × (a × b)
    q0, q1, q2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    r0, r1, r2 = a1 * q2 - a2 * q1, a2 * q0 - a0 * q2, a0 * q1 - a1 * q0
    j0, j1, j2 = b0 + B * q0 + C * r0, b1 + B * q1 + C * r1, b2 + B * q2 + C * r2
    x0, x1, x2 = _floats3(xbar_h)
    E0, E1, E2 = E
    xn0 = E0[0] * x0 + E0[1] * x1 + E0[2] * x2 + dt * j0
    xn1 = E1[0] * x0 + E1[1] * x1 + E1[2] * x2 + dt * j1
    xn2 = E2[0] * x0 + E2[1] * x1 + E2[2] * x2 + dt * j2
    R = np.array(E) @ R_bar
    if w_extra is not None:
        R = exp_so3(w_extra) @ R
    if x_extra is not None:  # x̄_h + x_extra element by element: NumPy's sum, the same bits
        e0, e1, e2 = _floats3(x_extra)
        xn0, xn1, xn2 = xn0 + e0, xn1 + e1, xn2 + e2
    return R, np.array((xn0, xn1, xn2))


def _floats3(v):
    """The three components of a 3-vector (a NumPy array, a list or a tuple) as floats."""
    return v.tolist() if isinstance(v, np.ndarray) else (float(v[0]), float(v[1]), float(v[2]))


def propagate_reference(R_bar, xbar_h, tel: Telemetry, dt: float, d_star: float):
    """:func:`propagate` in its matrix form (the equations as written; tests only)."""
    if dt <= 0:
        return R_bar, xbar_h
    R_FC = R_F_C(tel.pan, tel.tilt).T  # R_F^C: body → camera
    w_FC_F = J_c(tel.pan) @ np.array([tel.pan_rate, tel.tilt_rate])  # (9)
    w_CL_C = -R_FC @ (tel.w + w_FC_F)  # (25)
    w_IC_C = R_FC @ (tel.w + w_FC_F)
    R_new = exp_so3(w_CL_C * dt) @ R_bar  # (27)
    b = -R_FC @ tel.v / d_star
    E = exp_so3(-w_IC_C * dt)  # = exp(A dt)
    th = float(np.linalg.norm(w_IC_C * dt))
    K = skew(-w_IC_C * dt)
    if th < 1e-6:
        Jl = np.eye(3) + 0.5 * K
    else:
        Jl = np.eye(3) + (1 - np.cos(th)) / th ** 2 * K + (th - np.sin(th)) / th ** 3 * (K @ K)
    x_new = E @ xbar_h + dt * (Jl @ b)
    return R_new, x_new


class RelativePoseEstimator:
    """The controller's R̄, x̄_h at any time from the frames plus telemetry.

    ``gain`` α in (0, 1] chooses how a frame corrects the estimate:
    - α = 1: the frame replaces the estimate at its exposure time and the buffered
      telemetry is replayed up to now (exact latency compensation);
    - α < 1: the innovation against the estimate *at the exposure time* (kept in a short
      history), scaled by α, is applied to the current estimate: a complementary filter
      whose propagation carries the fast motion while frames correct its drift.
    Why it matters: each frame's correction is a step in R̄, which the seed's torque law
    (58) (k_η = 100, 5 N·m limits) turns into a torque kick; measured, from the seed's
    start the vision rung holds for α = 0.08-0.15 and diverges for α ≥ 0.2.

    ``drift_gain`` β ≥ 0 estimates the leader's terms that the propagation leaves out
    (ω_IL^C of (25), R_I^C v_L / d* of (34)) as two drift rates in C, each frame adding β
    times its innovation per second since the previous frame.  Without them, a leader
    driving at 0.5 m/s makes the propagated x̄_h run away at v_L / d* = 0.05 /s between
    frames; k_p k_r / δ3 turns that into a 20 rad/s² ramp of ω_n in pitch (more than
    5 N·m / 0.4 kg·m² can follow) that each frame snaps back: a 30 Hz sawtooth that kept
    the SITL and vision rungs' τ_y at its limit 80 % of the time (docs/ERRATA.md, options).
    ``spread_s`` > 0 applies each frame's correction as a rate over the next ``spread_s``
    instead of as a step (a step of R̄ or x̄_h is a step of ω_n, which the rate loop turns
    into a torque kick).  Measured (bench/effort.py, leader-follow 60 s, after
    20 s): with α = 0.04, β = 0.005, spread_s = two frame periods, the SITL rung has no
    torque sample at a limit (80 % before), torque RMS 0.13 / 0.13 / 0.026 N·m (1.96 /
    4.65 / 1.13 before; the model rung 0.001 / 0.00003 / 0.025) and the position error
    1.01× the model rung's; one frame period gives 0.18 / 0.17; α = 0.12 with the drift
    states alone still 17 % at a limit.  The vision rung (one frame period), 5 perturbed
    starts: none diverged, position 1.01× the model's, orientation 0.0057 rad.
    """

    def __init__(self, d_star: float, history_s: float = 2.0, gain: float = 1.0,
                 drift_gain: float = 0.0, spread_s: float = 0.0):
        if not 0.0 < gain <= 1.0:
            raise ValueError("gain must be in (0, 1]")
        self.d_star = float(d_star)
        self.history_s = history_s
        self.gain = float(gain)
        self.drift_gain = float(drift_gain)
        self.spread_s = float(spread_s)
        self.w_drift = np.zeros(3)  # leader term of (25)/(27), ω_IL^C estimate (rad/s, C)
        self.x_drift = np.zeros(3)  # leader term of (34), R_I^C v_L / d* estimate (1/s, C)
        self._spread = None  # (t_end, rotation rate, x̄_h rate) of the correction in flight
        self._t_prev_meas = None
        self.tel: list[Telemetry] = []  # time-ordered
        self._t: list[float] = []
        self.R_bar = None
        self.xbar_h = None
        self.t = None  # time of the estimate
        self.t_meas = None  # exposure time of the last frame used
        self._hist: list = []  # (t, R̄, x̄_h) after each propagation step
        # the last frame's (t_exposure, rotation innovation, x̄_h innovation, frame
        # interval s): what the propagation did not explain (leader_velocity.py reads it)
        self.innovation = None
        self.last_measurement = None  # the last frame's (t_exposure, R̄, x̄_h) as measured
        # the exposure-time uncertainty (s) of the frames now coming (the standard link
        # sets it from its clock map; 0: exact) and the last frame's (w_R, w_x) from it
        self.t_sigma_s = 0.0
        self.timing_weights = (1.0, 1.0)

    @property
    def valid(self) -> bool:
        return self.R_bar is not None

    def age(self, t: float) -> float:
        return float("inf") if self.t_meas is None else t - self.t_meas

    def on_telemetry(self, tel: Telemetry):
        """Record a sample and carry the estimate forward to its time."""
        if self._t and tel.t < self._t[-1]:
            return  # out of order: ignored
        if self.valid and self.t < tel.t:
            self._advance(tel.t)
        self.tel.append(tel)
        self._t.append(tel.t)
        cut = bisect.bisect_left(self._t, tel.t - self.history_s)
        if cut > 0:
            del self.tel[:cut], self._t[:cut]
        while self._hist and self._hist[0][0] < tel.t - self.history_s:
            self._hist.pop(0)

    def _advance(self, t_to: float):
        """Propagate from self.t to t_to over the buffered samples (zero-order hold)."""
        i = max(0, bisect.bisect_right(self._t, self.t) - 1)
        t = self.t
        while t < t_to - 1e-12 and i < len(self.tel):
            seg_end = self._t[i + 1] if i + 1 < len(self._t) else t_to
            seg_end = min(seg_end, t_to)
            if seg_end > t:
                self.R_bar, self.xbar_h = self._prop(self.R_bar, self.xbar_h, self.tel[i],
                                                     seg_end - t, t)
                t = seg_end
                self._hist.append((t, self.R_bar, self.xbar_h))
            i += 1
        self.t = t_to

    def _at(self, t):
        """The estimate at a past time t, from the history (nearest step at or before)."""
        k = bisect.bisect_right([h[0] for h in self._hist], t) - 1
        if k < 0:
            return None
        return self._hist[k][1], self._hist[k][2]

    def on_measurement(self, t_exposure: float, R_bar, xbar_h):
        """A frame exposed at ``t_exposure`` corrects the estimate (see the class doc)."""
        now = self._t[-1] if self._t else t_exposure
        R_m, x_m = np.array(R_bar, float), np.array(xbar_h, float)
        self.t_meas = t_exposure
        self.last_measurement = (t_exposure, R_m, x_m)  # as measured (leader_velocity.py)
        past = self._at(t_exposure) if self.valid else None
        if past is None or self.gain == 1.0:
            self.R_bar, self.xbar_h, self.t = R_m, x_m, t_exposure
            self._hist = [h for h in self._hist if h[0] < t_exposure]
            if now > t_exposure:
                self._advance(now)
            return
        Rp, xp = past
        ir, ix = log_so3(R_m @ Rp.T), x_m - xp  # innovations at the exposure time
        if self.t_sigma_s > 0:  # an uncertain exposure time: keep less (estimator/timing.py)
            ir, ix = self._timing_weighted(t_exposure, xp, ir, ix)
        T_prev = t_exposure - self._t_prev_meas if self._t_prev_meas is not None else 0.0
        self.innovation = (t_exposure, ir, ix, T_prev)
        if self.drift_gain > 0 and self._t_prev_meas is not None and \
                t_exposure > self._t_prev_meas:
            T = t_exposure - self._t_prev_meas
            self.w_drift = self.w_drift + self.drift_gain * ir / T
            self.x_drift = self.x_drift + self.drift_gain * ix / T
        self._t_prev_meas = t_exposure
        dr, dx = self.gain * ir, self.gain * ix
        if self.spread_s > 0:
            if self._spread is not None and self._spread[0] > now:  # carry what is left
                left = self._spread[0] - now
                dr, dx = dr + self._spread[1] * left, dx + self._spread[2] * left
            self._spread = (now + self.spread_s, dr / self.spread_s, dx / self.spread_s)
            return
        self.R_bar = exp_so3(dr) @ self.R_bar
        self.xbar_h = self.xbar_h + dx

    def _timing_weighted(self, t_exposure, xp, ir, ix):
        from vtrack.companion.estimator.timing import estimate_rates, timing_weight

        k = max(0, bisect.bisect_right(self._t, t_exposure) - 1)
        wR, wx = timing_weight(*estimate_rates(self.tel[k], xp, self.d_star), self.t_sigma_s)
        self.timing_weights = (wR, wx)
        return wR * ir, wx * ix

    def estimate(self, t: float):
        """(R̄, x̄_h) at time t ≥ the estimate's time, the last telemetry sample held
        beyond it.  Does not move the stored estimate."""
        if not self.valid:
            return None
        if t <= self.t or not self.tel:
            return self.R_bar, self.xbar_h
        return self._prop(self.R_bar, self.xbar_h, self.tel[-1], t - self.t, self.t)

    def _prop(self, R_bar, xbar_h, tel, dt, t0):
        """:func:`propagate` over [t0, t0 + dt], plus the drift rates and the share of
        the correction in flight that falls in the interval."""
        # on floats, element by element as NumPy's vector operations were (the same bits:
        # one IEEE operation each); a call a telemetry sample and one a control period
        w0, w1, w2 = _floats3(self.w_drift)
        x0, x1, x2 = _floats3(self.x_drift)
        wd = (w0 * dt, w1 * dt, w2 * dt)
        xd = (x0 * dt, x1 * dt, x2 * dt)
        if self._spread is not None:
            t_end, wr, xr = self._spread
            f = max(0.0, min(t0 + dt, t_end) - t0)
            r0, r1, r2 = _floats3(wr)
            q0, q1, q2 = _floats3(xr)
            wd = (wd[0] + r0 * f, wd[1] + r1 * f, wd[2] + r2 * f)
            xd = (xd[0] + q0 * f, xd[1] + q1 * f, xd[2] + q2 * f)
        if not (any(wd) or any(xd)):
            return propagate(R_bar, xbar_h, tel, dt, self.d_star)
        return propagate(R_bar, xbar_h, tel, dt, self.d_star, wd, xd)
