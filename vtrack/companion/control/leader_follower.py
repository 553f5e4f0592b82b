"""The seed's leader-follower controller, eqs. (23)-(58) and Appendix II, as pure functions.

Frames and signals (docs/CONVENTIONS.md): R̄ = R_L^C (R_{L*}^C)ᵀ (14, erratum), x̄_h =
x̄/d* (30), v = v_IF^F and ω = ω_IF^F in the body frame F, R_F^C = (R_C^F)ᵀ with R_C^F of
(8) (``R_F_C`` in code is R_C^F: camera → body), θ_c = [θ_p, θ_t].

    e_θ = μ φ = log(R̄)                                                        (23)-(24)
    L_ω = I − (φ/2) S(μ) + (1 − sinc φ / sinc²(φ/2)) S(μ)²                          (26)
    r_p = k_p x̄_h − R_F^C v + R_F^C δ,   r = [r_p; e_θ]                            (35)-(36)
    B̄ = B1 B2,  B1 = diag(−R_F^C, −L_ω R_F^C)                                    (41)-(43)
    U = −k_r r − [x̄_h; 0] − r ζ1²/ε1,   ζ1 = g1 ‖v‖_s,  ‖y‖_s = √(yᵀy + σ)     (57), (75), (56)
    Ū_n = B̄⁻¹ U = [u1, ω_n, θ̇_c]                                                   (50)
    F_t = M Π U̇_n1 + S(ω) M ω + k_η η − Π B̄ᵀ r + η ζ2²/ε2,   η = ω_n − ω      (58), (47)
    ζ2 = g_v ‖v‖ + g_ω ‖ω‖                                                           (76)

Erratum (docs/ERRATA.md E2): (51) prints + B̄ Πᵀ η; from (48) it is − B̄ Πᵀ η, and only then does
−Π B̄ᵀ r in (58) cancel the cross term of V̇ (61).  U̇_n1 is the measurable part of dŪ_n/dt
(Appendix II): here it is computed as the directional derivative of Ū_n along the
measurable part of the state's motion — (27) without ω_IL^C, (34) without the leader's
terms and without the d*-scaled R_F^C v term (d* is unknown to the seed's controller),
(2) without N1, and the commanded θ̇_c — which is what (117)-(130) expand analytically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtrack.geometry.pantilt import J_c, R_F_C
from vtrack.geometry.so3 import exp_so3, log_so3, skew, vnorm

__all__ = ["Gains", "L_omega", "L_omega_inv", "B2_matrix", "check_remark6", "LFState",
           "auxiliary", "robust_U", "solve_B2", "solve_Bbar", "control_inputs", "command_limits", "torque", "Un_dot_known", "lyapunov"]

PI = np.zeros((3, 6))
PI[0, 1] = PI[1, 2] = PI[2, 3] = 1.0  # (49)
_I3 = np.eye(3)  # read only (np.eye costs ≈ 6 µs a call on the control thread)


@dataclass(frozen=True)
class Gains:
    kp: float = 20.0
    kr: float = 10.0
    k_eta: float = 100.0
    eps1: float = 1.0
    eps2: float = 0.1
    delta: tuple = (0.1, 0.0, 0.5)
    zeta1_gain: float = 0.1
    zeta2_v_gain: float = 0.1
    zeta2_w_gain: float = 0.1
    sigma: float = 1e-3
    mass: float = 0.6
    inertia: tuple = (0.4, 0.4, 0.6)
    body_rate_limit: float = 0.0  # rad/s per axis on ω_n; 0 = none (see command_limits)
    gimbal_rate_limit: float = 0.0  # rad/s per axis on θ̇_c; 0 = none
    gravity_feedforward: bool = False  # trajectory tracker only (trajectory_tracker.py)
    gravity: float = 9.81
    feedforward: str = "none"  # controller.feedforward: feedforward.py (not in the seed)
    disturbance_observer_tau: float = 0.0  # controller.disturbance_observer_tau_s (0 = off)
    position_error_limit: float = 0.0  # controller.position_error_limit: ‖x̄_h‖ seen (0 = none)
    # controller.position_error_limit_speed_m_s: the limit widened while the feed-forward
    # is faded (seen_error; 0 = off)
    position_error_limit_speed: float = 0.0
    # controller.feedforward_fade_mismatch_m_s: [full, zero] of the fade on the mismatch
    fade_mismatch: tuple = (0.05, 0.25)
    # controller.feedforward_fade_down_m_s2: the fed velocity's fade while frames are fresh
    fade_down_seen: float = 0.5
    # controller.rate_limit_shape == "vector": command_limits scales ω_n and θ̇_c together
    rate_limit_vector: bool = False
    # controller.feedforward_fade_up_m_s2, _velocity_observer, _recovery_frames (roa11)
    fade_up: float = 0.25
    velocity_observer: tuple = ()
    recovery_frames: int = 0
    observer_drift: float = 0.0  # controller.feedforward_observer_drift_s τ (roa12; 0 = off)
    # controller.leader_accel_max_m_s2, feedforward_accel_gate,
    # feedforward_fade_confident_m_s2 (roa13; 0 = off)
    leader_accel_max: float = 0.0
    accel_gate: float = 0.0
    fade_confident: float = 0.0
    mismatch_yaw_lever: float = 0.0  # controller.feedforward_mismatch_yaw_lever_m (roa13)
    drift_gate: float = 0.0  # controller.feedforward_observer_drift_gate (roa13; 0 = off)

    @classmethod
    def from_scenario(cls, sc) -> "Gains":
        c, v = sc.controller, sc.vehicle
        return cls(c.kp, c.kr, c.k_eta, c.eps1, c.eps2, tuple(c.delta), c.zeta1_gain,
                   c.zeta2_v_gain, c.zeta2_w_gain, c.sigma, v.mass_kg, tuple(v.inertia_kg_m2),
                   c.body_rate_limit_rad_s,
                   sc.gimbal.rate_limit_rad_s if c.body_rate_limit_rad_s > 0 else 0.0,
                   c.gravity_feedforward, v.gravity_m_s2, c.feedforward,
                   c.disturbance_observer_tau_s, c.position_error_limit,
                   c.position_error_limit_speed_m_s,
                   tuple(c.feedforward_fade_mismatch_m_s), c.feedforward_fade_down_m_s2,
                   c.rate_limit_shape == "vector", c.feedforward_fade_up_m_s2,
                   tuple(c.feedforward_velocity_observer), c.feedforward_recovery_frames,
                   c.feedforward_observer_drift_s, c.leader_accel_max_m_s2,
                   c.feedforward_accel_gate, c.feedforward_fade_confident_m_s2,
                   c.feedforward_mismatch_yaw_lever_m, c.feedforward_observer_drift_gate)


def _sinc(x):
    return 1.0 - x * x / 6.0 + x ** 4 / 120.0 if abs(x) < 1e-4 else math.sin(x) / x


_SKEW_PARTS = (None, None)  # (e_θ's bytes, (φ, S, S²)) of the last call


def _skew_parts(e_theta: np.ndarray):
    """(φ = ‖e_θ‖, S = S(e_θ), S²) shared by L_ω and L_ω⁻¹ of the same e_θ (a control
    period computes both: the same operations once, the same bits)."""
    global _SKEW_PARTS
    key = e_theta.tobytes() if isinstance(e_theta, np.ndarray) else None
    last = _SKEW_PARTS  # one tuple, read once: another thread may replace it
    if key is not None and last[0] == key:
        return last[1]
    S = skew(e_theta)
    parts = (vnorm(np.asarray(e_theta, dtype=float)), S, S @ S)
    if key is not None:
        _SKEW_PARTS = (key, parts)
    return parts


def L_omega(e_theta: np.ndarray) -> np.ndarray:
    """L_ω of (26), the inverse left Jacobian of SO(3), from e_θ = μφ.
    Series form near φ = 0: the S(μ)² coefficient over φ² tends to 1/12."""
    phi, S, SS = _skew_parts(e_theta)  # S = φ S(μ)
    if phi < 1e-3:
        c = 1.0 / 12.0 + phi * phi / 720.0
    else:
        c = (1.0 - _sinc(phi) / _sinc(phi / 2) ** 2) / (phi * phi)
    return _I3 - 0.5 * S + c * SS


def L_omega_inv(e_theta: np.ndarray) -> np.ndarray:
    """L_ω⁻¹ of (122): I + (φ/2) sinc²(φ/2) S(μ) + (1 − sinc φ) S(μ)²."""
    phi, S, SS = _skew_parts(e_theta)
    a = 0.5 * _sinc(phi / 2) ** 2
    b = 1.0 / 6.0 - phi * phi / 120.0 if phi < 1e-3 else (1.0 - _sinc(phi)) / (phi * phi)
    return _I3 + a * S + b * SS


def B2_matrix(delta, pan: float, mass: float) -> np.ndarray:
    """B2 of (43)."""
    d1, d2, d3 = delta
    c, s = math.cos(pan), math.sin(pan)
    return np.array([
        [0.0, 0.0, -d3, d2, 0.0, 0.0],
        [0.0, d3, 0.0, -d1, 0.0, 0.0],
        [1.0 / mass, -d2, d1, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0, c],
        [0.0, 0.0, 0.0, 1.0, 0.0, s]])


def check_remark6(delta, pan_limit: float = math.pi / 2) -> None:
    """Invertibility of B̄ (41)-(43), checked at configuration time.

    Expanding (43): det B2 = δ3 α1 / m with α1 = cos θ_p δ3 − sin θ_p δ2 of (121), so B2
    is singular exactly when δ3 = 0 or α1 = 0, i.e. at θ_p = atan(δ3/δ2).  Remark 6 also
    asks for δ1 or δ2 ≠ 0; that is not needed (δ1 does not enter det B2, and Remark 9
    says as much for Appendix I) — what is needed is α1 ≠ 0 over the pan range used.
    """
    d1, d2, d3 = (float(v) for v in delta)
    if d3 == 0:
        raise ValueError(f"δ = {list(delta)}: B̄ of (41)-(43) is singular for δ3 = 0 "
                         "(Remark 6; det B2 = δ3 α1 / m)")
    if d2 != 0:
        p_sing = math.atan(d3 / d2)
        if abs(p_sing) < pan_limit:
            raise ValueError(f"δ = {list(delta)}: B̄ is singular at pan θ_p = {p_sing:.3f} rad "
                             f"(α1 = cos θ_p δ3 − sin θ_p δ2 = 0, (121)), inside the pan "
                             f"range ±{pan_limit:.3f}")


@dataclass
class LFState:
    """What the controller knows (Assumptions 1, 3, 5): measured or estimated signals."""

    R_bar: np.ndarray  # R̄ (14)
    xbar_h: np.ndarray  # x̄/d* (30)
    v: np.ndarray  # v_IF^F
    w: np.ndarray  # ω_IF^F
    pan: float  # θ_p
    tilt: float  # θ_t
    ff: object = None  # FeedForward (feedforward.py): known terms of (36'), (57'); None = none
    R_I_F: np.ndarray | None = None  # attitude (body → inertial), for gravity feed-forward


def auxiliary(s: LFState, g: Gains, with_B: bool = True):
    """(e_θ, L_ω, R_F^C, r_p, r, B̄): the error signals and input matrix of (23)-(43)
    (B̄ None unless ``with_B``: (50) is solved in closed form, :func:`solve_Bbar`)."""
    e = log_so3(s.R_bar)  # (23)
    L = L_omega(e)  # (26)
    R_FC = R_F_C(s.pan, s.tilt).T  # R_F^C = (R_C^F)ᵀ: body → camera
    delta = np.asarray(g.delta, dtype=float)
    r_p = g.kp * seen_error(s.xbar_h, g, fed_weight(s, g)) + R_FC @ (delta - s.v)  # (36)
    if s.ff is not None:
        r_p = r_p + s.ff.a  # (36'): the known leader velocity (and δ̄), feedforward.py
    r = np.concatenate((r_p, e))  # (35)
    Bbar = None
    if with_B:
        B1 = np.zeros((6, 6))
        B1[:3, :3] = -R_FC
        B1[3:, 3:] = -L @ R_FC  # (42)
        Bbar = B1 @ B2_matrix(delta, s.pan, g.mass)  # (41)
    return e, L, R_FC, r_p, r, Bbar


def solve_B2(z, delta, pan: float, mass: float) -> np.ndarray:
    """y = B2⁻¹ z for B2 of (43), by elimination (no 6×6 solve): with y = [u1, ω_n, θ̇_c]
    the rows of (43) read z0 = −δ3 ω2 + δ2 ω3, z1 = δ3 ω1 − δ1 ω3, z2 = u1/m − δ2 ω1 + δ1 ω2,
    z3 = ω1 + θ̇_p, z4 = ω2 + cos θ_p θ̇_t, z5 = ω3 + sin θ_p θ̇_t, so
    θ̇_t = (z0 + δ3 z4 − δ2 z5) / α1 with α1 = cos θ_p δ3 − sin θ_p δ2 of (121) (Remark 6:
    B2 is invertible iff δ3 α1 ≠ 0, check_remark6)."""
    d1, d2, d3 = delta
    c, sn = math.cos(pan), math.sin(pan)
    z0, z1, z2, z3, z4, z5 = (float(v) for v in z)
    tt = (z0 + d3 * z4 - d2 * z5) / (c * d3 - sn * d2)
    w2 = z4 - c * tt
    w3 = z5 - sn * tt
    w1 = (z1 + d1 * w3) / d3
    return np.array([mass * (z2 + d2 * w1 - d1 * w2), w1, w2, w3, z3 - w1, tt])


def solve_Bbar(U, R_FC, e_theta, delta, pan: float, mass: float, upper=None) -> np.ndarray:
    """Ū_n = B̄⁻¹ U of (50) with B̄ = B1 B2 (41): B1⁻¹ = diag(−R_C^F, −R_C^F L_ω⁻¹) of (42)
    (L_ω⁻¹ in closed form, (122)), then :func:`solve_B2`.  ``upper`` overrides B1's upper
    block inverse applied to U[:3] (the tracker's B1 of (97) has I there)."""
    R_CF = R_FC.T
    top = -(R_CF @ U[:3]) if upper is None else upper
    bot = -(R_CF @ (L_omega_inv(e_theta) @ U[3:]))
    return solve_B2(np.concatenate((top, bot)), delta, pan, mass)


def fed_weight(s: "LFState", g: Gains) -> float:
    """c ∈ [0, 1]: how much of the leader's velocity the law is fed now (the feed-forward's
    confidence; 0 with ``feedforward = "none"`` or before it runs)."""
    if g.feedforward == "none" or s.ff is None:
        return 0.0
    return float(min(1.0, max(0.0, s.ff.weight)))


def seen_error(pos_err: np.ndarray, g: Gains, fed: float = 1.0) -> np.ndarray:
    """The position error the law acts on: x̄_h (or e_p) itself, or, with
    ``controller.position_error_limit`` L > 0 (not in the seed, issue 15), scaled down to
    ‖·‖ ≤ L.  Far from the goal the seed's k_p x̄_h in r_p (36) asks for k_p ‖x̄_h‖ of
    relative velocity at once (5 m of a 10 m d* at k_p = 20: 10 m/s through k_r/δ3 into
    ω_n and θ̇_c): the rates saturate, the gimbal swings to its stop and the pattern leaves
    the view within 0.5 s (the 15 m starts of bench/region_of_attraction.py).  Limited,
    the far start is approached at ≤ k_p L d* m/s; within L the law is the seed's.

    ``fed`` (c of :func:`fed_weight`) with ``controller.position_error_limit_speed_m_s``
    V > 0: L' = L + (1 − c) V / k_p.  The law's r_p → 0 asks a follower velocity of
    ≈ k_p s(x̄_h) + (the fed leader velocity); unfed, L alone capped the follower's own
    speed at k_p L (1 m/s for the defaults), so a leader at 0.9 m/s whose velocity was
    faded out (a start, a stop, a turn, a fresh estimate after a search) was never caught
    (model rung, figure-eight: x̄_h,x at 0.1-0.28 for 15 s).  L' keeps the relative ask at
    ≤ k_p L beyond a leader up to V.  Still a bounded, continuous scaling of x̄_h: the
    argument of docs/FEEDFORWARD.md is unchanged (L' ∈ [L, L + V/k_p])."""
    L = g.position_error_limit
    if L <= 0:
        return pos_err
    if g.position_error_limit_speed > 0:
        L = L + (1.0 - min(1.0, max(0.0, fed))) * g.position_error_limit_speed / g.kp
    n = vnorm(pos_err)
    return pos_err * (L / n) if n > L else pos_err


def robust_U(r: np.ndarray, pos_err: np.ndarray, v: np.ndarray, g: Gains) -> np.ndarray:
    """U = −k_r r − [pos_err; 0] − r ζ1²/ε1, ζ1 = g1 ‖v‖_s: (57), and (103) with e_p."""
    vs = math.sqrt(float(v @ v) + g.sigma)  # (56)
    zeta1 = g.zeta1_gain * vs  # (75)
    # element by element on floats, each the IEEE operation NumPy's vector form did
    # (−k_r r_i − p_i − r_i k with p = [pos_err; 0]: the same bits, ≈ 4 → 1.5 µs)
    kr, k = -g.kr, zeta1 ** 2 / g.eps1
    r0, r1, r2, r3, r4, r5 = r.tolist()
    p0, p1, p2 = pos_err.tolist() if isinstance(pos_err, np.ndarray) else \
        (float(pos_err[0]), float(pos_err[1]), float(pos_err[2]))
    return np.array((kr * r0 - p0 - r0 * k, kr * r1 - p1 - r1 * k, kr * r2 - p2 - r2 * k,
                     kr * r3 - 0.0 - r3 * k, kr * r4 - 0.0 - r4 * k, kr * r5 - 0.0 - r5 * k))


def control_inputs(s: LFState, g: Gains, with_B: bool = True):
    """Ū_n = B̄⁻¹ U of (50), with U of (57).  Returns (Ū_n, U, r, B̄); B̄ is None unless
    ``with_B`` (only (58)'s −Π B̄ᵀ r needs the matrix)."""
    e, L, R_FC, r_p, r, Bbar = auxiliary(s, g, with_B)
    U = robust_U(r, seen_error(s.xbar_h, g, fed_weight(s, g)), s.v, g)  # (57)
    if g.gravity_feedforward and s.R_I_F is not None:
        # not in the seed (issue 15, as the tracker's): N11 of (39) carries −(1/m) R_F^C N1,
        # whose known part is gravity, −g R_F^C R_I^F e3; cancelled here.  Without it the
        # law settles where (k_r k_p + 1) x̄_h,z = g (0.49 m low for the defaults)
        U[:3] += g.gravity * (R_FC @ np.asarray(s.R_I_F)[2])
    if s.ff is not None:
        U[3:] -= L @ s.ff.w  # (57'): cancels the known part L_ω ω_IL^C of N12 (40)
        if s.ff.d is not None:  # (57''): N11 ∋ −(1/m) R_F^C N1 (39), N1/m observed as d̂
            U[:3] += R_FC @ s.ff.d
    Un = command_limits(solve_Bbar(U, R_FC, e, g.delta, s.pan, g.mass), g)  # (50)
    return Un, U, r, Bbar


def command_limits(Un: np.ndarray, g: Gains) -> np.ndarray:
    """Clip ω_n and θ̇_c of Ū_n (50) per axis to what the actuators can follow.

    Not in the seed.  Why (measured on the ladder, bench/ladder_leader_follow.py --body-rate-limit): with k_p = 20, k_r = 10
    and B2's lateral rows dividing by δ3 = 0.5, a lateral x̄_h error of 0.01 (0.1 m at
    d* = 10 m) asks Δω_n ≈ 4 rad/s at once, while 5 N·m on M = 0.4 kg·m² gives 12.5 rad/s²;
    the rate loop's η then saturates, the backstepping premise (η small) fails and whether
    the flight recovers depends on millimetres of the start: the seed's law samples at
    30 Hz diverged for 2-3 of 5 starts perturbed by ±0.3 m even with perfect, undelayed
    frames.  With ω_n clipped to ±1 rad/s (reached in 0.08 s) all five converge.  Near
    the goal the commands are far inside the limits, so the law there is the seed's.
    U̇_n1 (Un_dot_known) differentiates this clipped Ū_n, so (58) stays consistent.

    ``controller.rate_limit_shape = "vector"`` (``g.rate_limit_vector``; not in the seed,
    issue 17): ω_n and θ̇_c are scaled by one factor, the largest that keeps every axis
    within its limit, instead of each axis clipped alone.  Clipping per axis turns the
    5-vector: the camera's rate ω_C = R_C^F (ω_n + J_c θ̇_c) of (8)-(9) is then not the
    one the law asked, the body and the gimbal no longer cancel where the law has them
    cancel, and at a saturated start (5 m below d*, 90° off in yaw, the pattern filling
    400 of 480 px) the view swings off the pattern in 0.1 s.  Scaled together, the camera
    turns the way the law asks, slower.  Inside the limits both are the seed's law.
    """
    if g.body_rate_limit <= 0 and g.gimbal_rate_limit <= 0:
        return Un
    u = Un.tolist()
    if g.rate_limit_vector:
        k = 1.0
        for i, lim in ((1, g.body_rate_limit), (2, g.body_rate_limit), (3, g.body_rate_limit),
                       (4, g.gimbal_rate_limit), (5, g.gimbal_rate_limit)):
            if lim > 0 and abs(u[i]) * k > lim:
                k = lim / abs(u[i])
        if k < 1.0:
            for i in range(1, 6):
                u[i] *= k
        return np.array(u)
    for i, lim in ((1, g.body_rate_limit), (2, g.body_rate_limit), (3, g.body_rate_limit),
                   (4, g.gimbal_rate_limit), (5, g.gimbal_rate_limit)):
        if lim > 0:
            u[i] = min(lim, max(-lim, u[i]))
    return np.array(u)


def _measurable_rates(s: LFState, Un: np.ndarray, g: Gains):
    """Measurable parts of the state's time derivative (Appendix II's split)."""
    u1, thc = Un[0], Un[4:6]
    R_FC = R_F_C(s.pan, s.tilt).T
    w_FC_F = J_c(s.pan) @ thc  # (9)
    w_CL_C = -R_FC @ s.w - R_FC @ w_FC_F  # (25) without ω_IL^C
    w_IC_C = R_FC @ (s.w + w_FC_F)  # camera rate in C
    xh_dot = -skew(w_IC_C) @ s.xbar_h  # (34) without leader terms and without R v / d*
    lead = getattr(s.ff, "leader", None)
    if lead is not None:
        # not in the seed (issue 15): with the leader's terms estimated (and d* with them),
        # U̇_n1 follows the whole of (25) and (34)
        v_L_C, d_s = lead
        w_CL_C = w_CL_C + s.ff.w  # (25): + ω_IL^C
        xh_dot = xh_dot + (v_L_C - R_FC @ s.v) / d_s  # (34)
    v_dot = -np.cross(s.w, s.v) + np.array([0.0, 0.0, u1 / g.mass])  # (2) without N1
    if g.gravity_feedforward and s.R_I_F is not None:
        v_dot = v_dot + g.gravity * np.asarray(s.R_I_F)[2]  # its known part: gravity
    return w_CL_C, xh_dot, v_dot, thc


def Un_dot_known(s: LFState, g: Gains, h: float = 1e-6) -> np.ndarray:
    """U̇_n1 (Appendix II, (117)): dŪ_n/dt along the measurable motion, by a central
    difference of (50) along it (R̄ moves on SO(3) by (27), the rest linearly)."""
    Un, *_ = control_inputs(s, g, False)
    w_CL, xh_dot, v_dot, thc = _measurable_rates(s, Un, g)

    def moved(k):
        return LFState(exp_so3(k * h * w_CL) @ s.R_bar, s.xbar_h + k * h * xh_dot,
                       s.v + k * h * v_dot, s.w, s.pan + k * h * thc[0], s.tilt + k * h * thc[1],
                       s.ff, s.R_I_F)  # the feed-forward held: its derivative is in N22 (53)

    return (control_inputs(moved(1), g, False)[0] -
            control_inputs(moved(-1), g, False)[0]) / (2 * h)


def torque(s: LFState, g: Gains, Un=None, Bbar=None, r=None, Un_dot1=None):
    """F_t of (58) and η of (47)."""
    if Un is None:
        Un, _, r, Bbar = control_inputs(s, g)
    if Un_dot1 is None:
        Un_dot1 = Un_dot_known(s, g)
    M = np.diag(np.asarray(g.inertia, dtype=float))
    eta = Un[1:4] - s.w  # (47)
    zeta2 = g.zeta2_v_gain * float(np.linalg.norm(s.v)) + g.zeta2_w_gain * float(np.linalg.norm(s.w))
    Ft = (M @ (PI @ Un_dot1) + skew(s.w) @ (M @ s.w) + g.k_eta * eta - PI @ (Bbar.T @ r)
          + eta * (zeta2 ** 2 / g.eps2))  # (58)
    return Ft, eta


def lyapunov(s: LFState, g: Gains, d_star: float) -> float:
    """V of (61): ½ d* x̄_hᵀx̄_h + ½ rᵀr + ½ ηᵀMη."""
    Un, _, r, _ = control_inputs(s, g)
    eta = Un[1:4] - s.w
    M = np.asarray(g.inertia, dtype=float)
    return 0.5 * d_star * float(s.xbar_h @ s.xbar_h) + 0.5 * float(r @ r) + \
        0.5 * float(eta @ (M * eta))
