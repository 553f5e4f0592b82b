"""The seed's trajectory tracker, Appendix I eqs. (83)-(104), as pure functions.

Signals (docs/CONVENTIONS.md; frames read with docs/ERRATA.md E3 for (78)-(81)):
R̄ = R_F^C R_I^F R_{F*}^I R_{C*}^{F*} (current camera C against the reference camera C*),
R̄_d the same for the desired camera C_d, x̄_h = x̄/d* (87), x̄_dh = x̄_d/d* (86) with
x̄ = R_F^C R_I^F (x_IF* − x_IF) and x̄_d = R_{F_d}^{C_d} R_I^{F_d} (x_IF* − x_IF_d) (80)-(81),
v = v_IF^F, ω = ω_IF^F (body frame F), R_F_C(pan, tilt) in code = R_C^F (camera → body).

    R_e = R̄ R̄_dᵀ  (= R_{C_d}^C, desired camera → current camera)             (85)
    e_p = R_C^F R_e x̄_dh − R_C^F x̄_h  (= R_I^F (x_IF − x_IF_d) / d*, in F)     (84) = (83)
    e_θ = μφ = log(R_e)                                                        (88)-(89)
    ė_θ = −L_ω R_F^C ω − L_ω R_F^C J_c θ̇_c + L_ω ω_{IC_d}^C                       (91)
    r_p = k_p e_p + v + δ,   r = [r_p; e_θ]                                     (92)-(93)
    B̄ = B1 B2,  B1 = diag(I, −L_ω R_F^C),  B2 as (43)                          (96)-(98)
    U = −k_r r − [e_p; 0] − r ζ1²/ε1                                           (103)
    Ū_n = B̄⁻¹ U = [u1, ω_n, θ̇_c],  then the torque law (104) = the form of (58)

The leader-follower module's ``L_omega``, ``B2_matrix``, ``command_limits`` and
``torque`` are reused (the torque law (104) is (58) with this B̄ and r).  U̇_n1 of (104)
is again the directional derivative of Ū_n along the measurable motion: e_θ by (91)
without ω_{IC_d}^C, e_p by (90) without v/d* (d* unknown) and without the desired
velocity, v by (2) without N1, θ_c by the commanded θ̇_c.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtrack.geometry.pantilt import J_c, R_F_C
from vtrack.geometry.so3 import exp_so3, log_so3

from .leader_follower import (B2_matrix, Gains, L_omega, command_limits, robust_U, solve_Bbar,
                              torque)

__all__ = ["TTState", "errors", "auxiliary", "control_inputs", "Un_dot_known",
           "tracking_torque", "lyapunov", "truth_signals", "Gains"]


@dataclass
class TTState:
    """What the tracker knows: vision (current and desired against F*) and telemetry."""

    R_bar: np.ndarray  # R̄ (78)
    xbar_h: np.ndarray  # x̄/d* (87), in C
    R_bar_d: np.ndarray  # R̄_d (79)
    xbar_dh: np.ndarray  # x̄_d/d* (86), in C_d
    v: np.ndarray  # v_IF^F
    w: np.ndarray  # ω_IF^F
    pan: float
    tilt: float
    R_I_F: np.ndarray | None = None  # attitude (body → inertial), for gravity feed-forward
    ff: object = None  # FeedForward (feedforward.py): known terms of (93'), (103'); None = none


def errors(s: TTState):
    """(R_e, e_p, e_θ) of (85), (84), (88)."""
    R_CF = R_F_C(s.pan, s.tilt)  # R_C^F: camera → body
    R_e = s.R_bar @ s.R_bar_d.T  # (85)
    e_p = R_CF @ (R_e @ s.xbar_dh) - R_CF @ s.xbar_h  # (84)
    return R_e, e_p, log_so3(R_e)  # (88)


def auxiliary(s: TTState, g: Gains, with_B: bool = True):
    """(e_p, e_θ, L_ω, R_F^C, r, B̄) of (84)-(98) (B̄ None unless ``with_B``)."""
    _, e_p, e = errors(s)
    L = L_omega(e)
    R_FC = R_F_C(s.pan, s.tilt).T  # R_F^C: body → camera
    delta = np.asarray(g.delta, dtype=float)
    r_p = g.kp * e_p + s.v + delta  # (93)
    if s.ff is not None:
        r_p = r_p + s.ff.a  # (93'): minus the desired velocity R_I^F ẋ_IF_d (and δ̄)
    r = np.concatenate((r_p, e))  # (92)
    Bbar = None
    if with_B:
        B1 = np.zeros((6, 6))
        B1[:3, :3] = np.eye(3)
        B1[3:, 3:] = -L @ R_FC  # (97)
        Bbar = B1 @ B2_matrix(delta, s.pan, g.mass)  # (96)
    return e_p, e, L, R_FC, r, Bbar


def control_inputs(s: TTState, g: Gains, with_B: bool = True):
    """Ū_n = B̄⁻¹ U with U of (103).  Returns (Ū_n, U, r, B̄); B̄ None unless ``with_B``."""
    e_p, e, L, R_FC, r, Bbar = auxiliary(s, g, with_B)
    U = robust_U(r, e_p, s.v, g)  # (103), ζ1 like (75)
    if s.ff is not None:
        U[3:] -= L @ s.ff.w  # (103'): cancels the known L_ω ω_IC_d^C of N12 (101)
        if s.ff.d is not None:  # (103''): N11 ∋ (1/m) N1 (100), N1/m observed as d̂
            U[:3] -= s.ff.d
    if g.gravity_feedforward and s.R_I_F is not None:
        # not in the seed: cancel the known part of N1/m in (100), gravity g R_I^F e3 in F
        # (B1's upper block is I, so it enters U directly).  Without it the tracker
        # settles where (k_r k_p + 1) e_p,z = g − k_r δ3: 0.215, i.e. 12.9 m below the
        # path for the survey reference's d* = 60 m (measured 13.6 m: tests/test_control_trajectory.py).
        U = U - np.concatenate((g.gravity * np.asarray(s.R_I_F)[2], np.zeros(3)))
    # B1 of (97) has I in its upper block: B1⁻¹ U = [U_p; −R_C^F L_ω⁻¹ U_θ], then B2⁻¹
    Un = command_limits(solve_Bbar(U, R_FC, e, g.delta, s.pan, g.mass, upper=U[:3]), g)
    return Un, U, r, Bbar


def Un_dot_known(s: TTState, g: Gains, h: float = 1e-6) -> np.ndarray:
    """U̇_n1 of (104): dŪ_n/dt along the measurable motion (module docstring)."""
    Un, *_ = control_inputs(s, g, False)
    u1, thc = Un[0], Un[4:6]
    R_FC = R_F_C(s.pan, s.tilt).T
    w_CdC_C = R_FC @ (s.w + J_c(s.pan) @ thc)  # (91) without ω_IC_d^C
    _, e_p, _ = errors(s)
    ep_dot = -np.cross(s.w, e_p)  # (90) without v/d* and the desired velocity
    v_dot = -np.cross(s.w, s.v) + np.array([0.0, 0.0, u1 / g.mass])  # (2) without N1
    if g.gravity_feedforward and s.R_I_F is not None:
        v_dot = v_dot + g.gravity * np.asarray(s.R_I_F)[2]  # its known part: gravity
    des = getattr(s.ff, "desired", None)  # the feed-forward's known desired motion
    if des is not None:
        # not in the seed (issue 15): with the desired rates known from the sequence (and
        # d* with them), U̇_n1 also follows them: R̄_d by −S(ω_d) R̄_d, x̄_dh by (ERRATA E3)
        # −S(ω_d) x̄_dh − R_I^{C_d} ẋ_IF_d / d*, e_p by the whole of (90)
        v_Cd, w_Cd, d_s = des
        R_e = s.R_bar @ s.R_bar_d.T
        ep_dot = ep_dot + (s.v - R_F_C(s.pan, s.tilt) @ (R_e @ v_Cd)) / d_s  # (90)
        xdh_dot = -np.cross(w_Cd, s.xbar_dh) - v_Cd / d_s
    else:
        w_Cd, xdh_dot = np.zeros(3), np.zeros(3)
    if s.ff is not None and s.ff.d is not None:
        v_dot = v_dot + s.ff.d  # N1/m as observed
    # move R̄ (hence R_e = R̄ R̄_dᵀ) by Ṙ_e = −S(ω_CdC^C) R_e; keep x̄_dh, and move x̄_h so
    # that e_p = R_C^F (R_e x̄_dh − x̄_h) moves by ep_dot

    def moved(k):
        dt = k * h
        Rb = exp_so3(-dt * w_CdC_C) @ s.R_bar
        Rbd = exp_so3(-dt * w_Cd) @ s.R_bar_d if des is not None else s.R_bar_d
        xdh = s.xbar_dh + dt * xdh_dot
        pan, tilt = s.pan + dt * thc[0], s.tilt + dt * thc[1]
        R_CF2 = R_F_C(pan, tilt)
        ep_new = e_p + dt * ep_dot
        xh = (Rb @ Rbd.T) @ xdh - R_CF2.T @ ep_new
        return TTState(Rb, xh, Rbd, xdh, s.v + dt * v_dot, s.w, pan, tilt,
                       s.R_I_F, s.ff)  # the feed-forward held: its derivative is in N22

    return (control_inputs(moved(1), g, False)[0] -
            control_inputs(moved(-1), g, False)[0]) / (2 * h)


def tracking_torque(s: TTState, g: Gains, Un=None, Bbar=None, r=None):
    """F_t of (104) (the form of (58)) and η."""
    if Un is None:
        Un, _, r, Bbar = control_inputs(s, g)
    return torque(s, g, Un, Bbar, r, Un_dot_known(s, g))


def lyapunov(s: TTState, g: Gains, d_star: float) -> float:
    """V of (106): ½ d* e_pᵀe_p + ½ rᵀr + ½ ηᵀMη."""
    Un, _, r, _ = control_inputs(s, g)
    _, e_p, _ = errors(s)
    eta = Un[1:4] - s.w
    M = np.asarray(g.inertia, dtype=float)
    return 0.5 * d_star * float(e_p @ e_p) + 0.5 * float(r @ r) + 0.5 * float(eta @ (M * eta))


def truth_signals(x_IF, R_I_F, pan, tilt, x_IFd, R_I_Fd, pan_d, tilt_d, x_ICs, R_I_Cs,
                  d_star):
    """(R̄, x̄_h, R̄_d, x̄_dh) from poses in I (ideal features: the model rung), by (78)-(81)
    with docs/ERRATA.md E3.  ``R_I_F`` etc. map body → inertial (code convention)."""
    R_I_C = R_I_F @ R_F_C(pan, tilt)
    R_I_Cd = R_I_Fd @ R_F_C(pan_d, tilt_d)
    R_bar = R_I_C.T @ R_I_Cs  # R_I^C R_{C*}^I
    R_bar_d = R_I_Cd.T @ R_I_Cs
    xbar = R_I_C.T @ (x_ICs - x_IF)  # (80): camera at the body origin
    xbar_d = R_I_Cd.T @ (x_ICs - x_IFd)  # (81)
    return R_bar, xbar / d_star, R_bar_d, xbar_d / d_star

