"""Quadrotor rigid-body dynamics, seed section 2.1, eqs. (1)-(7).

State (frames per docs/CONVENTIONS.md; I is NED with z down, F is the body FRD):
- ``x``  x_IF^I, position of the body origin in I (m)
- ``v``  v_IF^F, velocity of F relative to I, expressed in F (m/s)
- ``R``  R_F^I, body → inertial (written ``R_I_F`` in code)
- ``w``  ω_IF^F, body rates (rad/s)

Inputs: ``u1`` thrust along body z (N, negative lifts, eq. (5)) and torques
``tau = [u2, u3, u4]`` (N·m, eq. (6)), saturated as in seed section 5 (|u1| ≤ 20 N with
u1 ≤ 0, |u_i| ≤ 5 N·m).

    (1) ẋ = R v                (2) m v̇ = −m S(ω) v + N1 + [0, 0, u1]
    (3) Ṙ = R S(ω)             (4) M ω̇ = −S(ω) M ω + N2 + τ

N1 = m g Rᵀ e3 + f_d(v) (gravity plus disturbance), N2 = τ_d(ω); the seed's (73)-(74)
disturbances −0.5 tanh(·) are the default, with the gains configurable (0 turns them off).

The integrator is classical RK4 on (x, v, R, ω) with inputs held over the step, followed
by one Newton polar step that puts R back on SO(3) to round-off (see
:func:`vtrack.geometry.so3.orthonormalize`).  It runs at a fixed rate (default 1 kHz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vtrack.geometry.so3 import orthonormalize

__all__ = [
    "QuadParams",
    "QuadState",
    "saturate",
    "saturate4",
    "derivatives",
    "step",
    "step_saturated",
    "rotor_matrix",
    "rotor_speeds_to_inputs",
    "inputs_to_rotor_speeds",
]


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters (SI units).  Defaults are the seed's (68)-(69), (73)-(74)."""

    mass: float = 0.6
    inertia: tuple = (0.4, 0.4, 0.6)  # diagonal of M, kg·m² (69)
    gravity: float = 9.81
    thrust_max: float = 20.0  # |u1| ≤ thrust_max, u1 ≤ 0 (section 5)
    torque_max: float = 5.0  # |u2..u4| ≤ torque_max (section 5)
    force_disturbance_gain: float = 0.5  # N1 disturbance: −g_f tanh(v)   (73)
    torque_disturbance_gain: float = 0.5  # N2: −g_t tanh(ω)              (74)
    # Rotor map (7): thrust coefficient b (N·s²), arm d (m), drag coefficient k (N·m·s²).
    rotor_b: float = 9.2e-6
    rotor_d: float = 0.2
    rotor_k: float = 1.5e-7

    @property
    def M(self) -> np.ndarray:
        return np.diag(np.asarray(self.inertia, dtype=float))


@dataclass
class QuadState:
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> "QuadState":
        return QuadState(self.x.copy(), self.v.copy(), self.R.copy(), self.w.copy())

    @property
    def v_I(self) -> np.ndarray:
        """Velocity in I: ẋ of eq. (1)."""
        return self.R @ self.v


def saturate(u1: float, tau, p: QuadParams):
    """Actuator limits of seed section 5: u1 in [−thrust_max, 0], each torque ±torque_max."""
    u1 = min(0.0, max(-p.thrust_max, float(u1)))
    t = p.torque_max
    tau = np.array([min(t, max(-t, float(tau[0]))), min(t, max(-t, float(tau[1]))),
                    min(t, max(-t, float(tau[2])))])
    return u1, tau


def saturate4(u1: float, t0: float, t1: float, t2: float, p: QuadParams) -> tuple:
    """:func:`saturate` on floats: ``(u1, t0, t1, t2)`` limited, the same numbers (the
    vehicle's 1 kHz path: no array made)."""
    t = p.torque_max
    return (min(0.0, max(-p.thrust_max, float(u1))), min(t, max(-t, float(t0))),
            min(t, max(-t, float(t1))), min(t, max(-t, float(t2))))


def derivatives(v, R, w, u1, tau, p: QuadParams):
    """Right-hand sides of (1)-(4) on NumPy arrays.  Returns (ẋ, v̇, Ṙ, ω̇).

    Reference form, used by tests; :func:`step` evaluates the same equations on floats.
    """
    Mdiag = np.asarray(p.inertia, dtype=float)
    # N1 = m g Rᵀ e3 (gravity in F) + disturbance (73); N2 = disturbance (74).
    N1 = p.mass * p.gravity * R[2] - p.force_disturbance_gain * np.tanh(v)
    N2 = -p.torque_disturbance_gain * np.tanh(w)
    F_f = np.array([0.0, 0.0, u1])  # (5)
    xdot = R @ v  # (1)
    vdot = (-p.mass * np.cross(w, v) + N1 + F_f) / p.mass  # (2)
    Rdot = R @ np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])  # (3)
    wdot = (-np.cross(w, Mdiag * w) + N2 + np.asarray(tau, dtype=float)) / Mdiag  # (4)
    return xdot, vdot, Rdot, wdot


def _rhs(v0, v1, v2, r, w0, w1, w2, u1, t0, t1, t2, c):
    """(1)-(4) on plain floats (NumPy's per-call overhead dominates for 3-vectors).

    ``r`` is R row-major (9 floats); ``c`` packs the constants (see :func:`step`).
    """
    m, g, kf, kt, J0, J1, J2 = c
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
    # (1) ẋ = R v
    xd = (r0 * v0 + r1 * v1 + r2 * v2, r3 * v0 + r4 * v1 + r5 * v2, r6 * v0 + r7 * v1 + r8 * v2)
    # (2) v̇ = −ω×v + g Rᵀe3 + (f_d + F_f)/m
    a0 = -(w1 * v2 - w2 * v1) + g * r6
    a1 = -(w2 * v0 - w0 * v2) + g * r7
    a2 = -(w0 * v1 - w1 * v0) + g * r8 + u1 / m
    if kf:
        a0 -= kf / m * math.tanh(v0)
        a1 -= kf / m * math.tanh(v1)
        a2 -= kf / m * math.tanh(v2)
    # (3) Ṙ = R S(ω)
    Rd = (r1 * w2 - r2 * w1, r2 * w0 - r0 * w2, r0 * w1 - r1 * w0,
          r4 * w2 - r5 * w1, r5 * w0 - r3 * w2, r3 * w1 - r4 * w0,
          r7 * w2 - r8 * w1, r8 * w0 - r6 * w2, r6 * w1 - r7 * w0)
    # (4) M ω̇ = −ω×Mω + N2 + τ
    h0, h1, h2 = J0 * w0, J1 * w1, J2 * w2
    q0 = t0 - (w1 * h2 - w2 * h1)
    q1 = t1 - (w2 * h0 - w0 * h2)
    q2 = t2 - (w0 * h1 - w1 * h0)
    if kt:
        q0 -= kt * math.tanh(w0)
        q1 -= kt * math.tanh(w1)
        q2 -= kt * math.tanh(w2)
    return xd, (a0, a1, a2), Rd, (q0 / J0, q1 / J1, q2 / J2)


def step(s: QuadState, u1: float, tau, dt: float, p: QuadParams) -> QuadState:
    """Advance the state by ``dt`` with RK4, inputs held (after saturation) over the step."""
    u1, tau = saturate(u1, tau, p)
    return step_saturated(s, u1, float(tau[0]), float(tau[1]), float(tau[2]), dt, p)


_3I = 3.0 * np.eye(3)  # orthonormalize's constant, made once (the same values)


def step_saturated(s: QuadState, u1: float, t0: float, t1: float, t2: float, dt: float,
                   p: QuadParams) -> QuadState:
    """:func:`step` for inputs already saturated (:func:`saturate`), on floats: classical
    RK4 of (1)-(4) unrolled, then the Newton polar step of
    :func:`vtrack.geometry.so3.orthonormalize`.

    Each stage is :func:`_rhs` written out in place (the same operations, in the same
    order: ``kf / m`` and ``u1 / m`` made once, as ``_rhs`` makes them each time, the same
    doubles), so a step makes no Python call but ``tanh`` (issue 12, turn 12: 4 calls of
    12 arguments and their tuples were ≈ 4-8 µs of a 1 kHz step; tests/test_float_paths.py
    holds it to the listwise RK4 on ``_rhs`` bit for bit).  Stage k's derivatives: ẋ in
    ``Xk*`` (I), v̇ in ``Ak*`` (F), Ṙ row-major in ``Bk*``, ω̇ in ``Ck*`` (F); its state
    ``V*`` (F), ``S*`` (R, row-major), ``W*`` (F)."""
    m, g, kf, kt = p.mass, p.gravity, p.force_disturbance_gain, p.torque_disturbance_gain
    J0, J1, J2 = p.inertia
    J0, J1, J2 = float(J0), float(J1), float(J2)
    kfm, um = kf / m, u1 / m
    tanh = math.tanh
    x0, x1, x2 = s.x.tolist()
    v0, v1, v2 = s.v.tolist()
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = s.R.ravel().tolist()
    w0, w1, w2 = s.w.tolist()
    h = 0.5 * dt
    # stage 1: (1)-(4) at (v0, v1, v2), R, (w0, w1, w2)
    X10 = r0 * v0 + r1 * v1 + r2 * v2
    X11 = r3 * v0 + r4 * v1 + r5 * v2
    X12 = r6 * v0 + r7 * v1 + r8 * v2
    A10 = -(w1 * v2 - w2 * v1) + g * r6
    A11 = -(w2 * v0 - w0 * v2) + g * r7
    A12 = -(w0 * v1 - w1 * v0) + g * r8 + um
    if kf:
        A10 -= kfm * tanh(v0)
        A11 -= kfm * tanh(v1)
        A12 -= kfm * tanh(v2)
    B10 = r1 * w2 - r2 * w1
    B11 = r2 * w0 - r0 * w2
    B12 = r0 * w1 - r1 * w0
    B13 = r4 * w2 - r5 * w1
    B14 = r5 * w0 - r3 * w2
    B15 = r3 * w1 - r4 * w0
    B16 = r7 * w2 - r8 * w1
    B17 = r8 * w0 - r6 * w2
    B18 = r6 * w1 - r7 * w0
    H0, H1, H2 = J0 * w0, J1 * w1, J2 * w2
    Q0 = t0 - (w1 * H2 - w2 * H1)
    Q1 = t1 - (w2 * H0 - w0 * H2)
    Q2 = t2 - (w0 * H1 - w1 * H0)
    if kt:
        Q0 -= kt * tanh(w0)
        Q1 -= kt * tanh(w1)
        Q2 -= kt * tanh(w2)
    C10, C11, C12 = Q0 / J0, Q1 / J1, Q2 / J2
    # the state at stage 2
    V0, V1, V2 = v0 + h * A10, v1 + h * A11, v2 + h * A12
    S0 = r0 + h * B10
    S1 = r1 + h * B11
    S2 = r2 + h * B12
    S3 = r3 + h * B13
    S4 = r4 + h * B14
    S5 = r5 + h * B15
    S6 = r6 + h * B16
    S7 = r7 + h * B17
    S8 = r8 + h * B18
    W0, W1, W2 = w0 + h * C10, w1 + h * C11, w2 + h * C12
    # stage 2: (1)-(4) at (V0, V1, V2), R, (W0, W1, W2)
    X20 = S0 * V0 + S1 * V1 + S2 * V2
    X21 = S3 * V0 + S4 * V1 + S5 * V2
    X22 = S6 * V0 + S7 * V1 + S8 * V2
    A20 = -(W1 * V2 - W2 * V1) + g * S6
    A21 = -(W2 * V0 - W0 * V2) + g * S7
    A22 = -(W0 * V1 - W1 * V0) + g * S8 + um
    if kf:
        A20 -= kfm * tanh(V0)
        A21 -= kfm * tanh(V1)
        A22 -= kfm * tanh(V2)
    B20 = S1 * W2 - S2 * W1
    B21 = S2 * W0 - S0 * W2
    B22 = S0 * W1 - S1 * W0
    B23 = S4 * W2 - S5 * W1
    B24 = S5 * W0 - S3 * W2
    B25 = S3 * W1 - S4 * W0
    B26 = S7 * W2 - S8 * W1
    B27 = S8 * W0 - S6 * W2
    B28 = S6 * W1 - S7 * W0
    H0, H1, H2 = J0 * W0, J1 * W1, J2 * W2
    Q0 = t0 - (W1 * H2 - W2 * H1)
    Q1 = t1 - (W2 * H0 - W0 * H2)
    Q2 = t2 - (W0 * H1 - W1 * H0)
    if kt:
        Q0 -= kt * tanh(W0)
        Q1 -= kt * tanh(W1)
        Q2 -= kt * tanh(W2)
    C20, C21, C22 = Q0 / J0, Q1 / J1, Q2 / J2
    # the state at stage 3
    V0, V1, V2 = v0 + h * A20, v1 + h * A21, v2 + h * A22
    S0 = r0 + h * B20
    S1 = r1 + h * B21
    S2 = r2 + h * B22
    S3 = r3 + h * B23
    S4 = r4 + h * B24
    S5 = r5 + h * B25
    S6 = r6 + h * B26
    S7 = r7 + h * B27
    S8 = r8 + h * B28
    W0, W1, W2 = w0 + h * C20, w1 + h * C21, w2 + h * C22
    # stage 3: (1)-(4) at (V0, V1, V2), R, (W0, W1, W2)
    X30 = S0 * V0 + S1 * V1 + S2 * V2
    X31 = S3 * V0 + S4 * V1 + S5 * V2
    X32 = S6 * V0 + S7 * V1 + S8 * V2
    A30 = -(W1 * V2 - W2 * V1) + g * S6
    A31 = -(W2 * V0 - W0 * V2) + g * S7
    A32 = -(W0 * V1 - W1 * V0) + g * S8 + um
    if kf:
        A30 -= kfm * tanh(V0)
        A31 -= kfm * tanh(V1)
        A32 -= kfm * tanh(V2)
    B30 = S1 * W2 - S2 * W1
    B31 = S2 * W0 - S0 * W2
    B32 = S0 * W1 - S1 * W0
    B33 = S4 * W2 - S5 * W1
    B34 = S5 * W0 - S3 * W2
    B35 = S3 * W1 - S4 * W0
    B36 = S7 * W2 - S8 * W1
    B37 = S8 * W0 - S6 * W2
    B38 = S6 * W1 - S7 * W0
    H0, H1, H2 = J0 * W0, J1 * W1, J2 * W2
    Q0 = t0 - (W1 * H2 - W2 * H1)
    Q1 = t1 - (W2 * H0 - W0 * H2)
    Q2 = t2 - (W0 * H1 - W1 * H0)
    if kt:
        Q0 -= kt * tanh(W0)
        Q1 -= kt * tanh(W1)
        Q2 -= kt * tanh(W2)
    C30, C31, C32 = Q0 / J0, Q1 / J1, Q2 / J2
    # the state at stage 4
    V0, V1, V2 = v0 + dt * A30, v1 + dt * A31, v2 + dt * A32
    S0 = r0 + dt * B30
    S1 = r1 + dt * B31
    S2 = r2 + dt * B32
    S3 = r3 + dt * B33
    S4 = r4 + dt * B34
    S5 = r5 + dt * B35
    S6 = r6 + dt * B36
    S7 = r7 + dt * B37
    S8 = r8 + dt * B38
    W0, W1, W2 = w0 + dt * C30, w1 + dt * C31, w2 + dt * C32
    # stage 4: (1)-(4) at (V0, V1, V2), R, (W0, W1, W2)
    X40 = S0 * V0 + S1 * V1 + S2 * V2
    X41 = S3 * V0 + S4 * V1 + S5 * V2
    X42 = S6 * V0 + S7 * V1 + S8 * V2
    A40 = -(W1 * V2 - W2 * V1) + g * S6
    A41 = -(W2 * V0 - W0 * V2) + g * S7
    A42 = -(W0 * V1 - W1 * V0) + g * S8 + um
    if kf:
        A40 -= kfm * tanh(V0)
        A41 -= kfm * tanh(V1)
        A42 -= kfm * tanh(V2)
    B40 = S1 * W2 - S2 * W1
    B41 = S2 * W0 - S0 * W2
    B42 = S0 * W1 - S1 * W0
    B43 = S4 * W2 - S5 * W1
    B44 = S5 * W0 - S3 * W2
    B45 = S3 * W1 - S4 * W0
    B46 = S7 * W2 - S8 * W1
    B47 = S8 * W0 - S6 * W2
    B48 = S6 * W1 - S7 * W0
    H0, H1, H2 = J0 * W0, J1 * W1, J2 * W2
    Q0 = t0 - (W1 * H2 - W2 * H1)
    Q1 = t1 - (W2 * H0 - W0 * H2)
    Q2 = t2 - (W0 * H1 - W1 * H0)
    if kt:
        Q0 -= kt * tanh(W0)
        Q1 -= kt * tanh(W1)
        Q2 -= kt * tanh(W2)
    C40, C41, C42 = Q0 / J0, Q1 / J1, Q2 / J2

    e = dt / 6.0
    R = np.array([
        r0 + e * (B10 + 2.0 * (B20 + B30) + B40), r1 + e * (B11 + 2.0 * (B21 + B31) + B41),
        r2 + e * (B12 + 2.0 * (B22 + B32) + B42), r3 + e * (B13 + 2.0 * (B23 + B33) + B43),
        r4 + e * (B14 + 2.0 * (B24 + B34) + B44), r5 + e * (B15 + 2.0 * (B25 + B35) + B45),
        r6 + e * (B16 + 2.0 * (B26 + B36) + B46), r7 + e * (B17 + 2.0 * (B27 + B37) + B47),
        r8 + e * (B18 + 2.0 * (B28 + B38) + B48)]).reshape(3, 3)
    # orthonormalize (so3.py), the constant made once.  (NumPy's 3×3 products are
    # OpenBLAS's, with fused multiply-adds: on floats they would differ in the last bit)
    R = R @ (_3I - R.T @ R) * 0.5
    return QuadState(
        np.array([x0 + e * (X10 + 2.0 * (X20 + X30) + X40),
                  x1 + e * (X11 + 2.0 * (X21 + X31) + X41),
                  x2 + e * (X12 + 2.0 * (X22 + X32) + X42)]),
        np.array([v0 + e * (A10 + 2.0 * (A20 + A30) + A40),
                  v1 + e * (A11 + 2.0 * (A21 + A31) + A41),
                  v2 + e * (A12 + 2.0 * (A22 + A32) + A42)]),
        R,
        np.array([w0 + e * (C10 + 2.0 * (C20 + C30) + C40),
                  w1 + e * (C11 + 2.0 * (C21 + C31) + C41),
                  w2 + e * (C12 + 2.0 * (C22 + C32) + C42)]))


def rotor_matrix(p: QuadParams) -> np.ndarray:
    """The 4×4 matrix of eq. (7): [u1, u2, u3, u4] = Γ [ϖ1², ϖ2², ϖ3², ϖ4²]."""
    b, d, k = p.rotor_b, p.rotor_d, p.rotor_k
    return np.array(
        [
            [-b, -b, -b, -b],
            [0.0, d * b, 0.0, -d * b],
            [d * b, 0.0, -d * b, 0.0],
            [k, -k, k, -k],
        ]
    )


def rotor_speeds_to_inputs(omega_rotors, p: QuadParams) -> np.ndarray:
    """Eq. (7) forward: rotor speeds ϖ_i (rad/s) → [u1, u2, u3, u4]."""
    w = np.asarray(omega_rotors, dtype=float)
    return rotor_matrix(p) @ (w * w)


def inputs_to_rotor_speeds(u, p: QuadParams):
    """Eq. (7) inverse: [u1, u2, u3, u4] → rotor speeds ϖ_i ≥ 0 (rad/s).

    Returns ``(speeds, feasible)``; an input needing a negative ϖ² for some rotor is not
    realisable by fixed-pitch rotors: that ϖ² is clipped to 0 and ``feasible`` is False.
    """
    w2 = np.linalg.solve(rotor_matrix(p), np.asarray(u, dtype=float))
    feasible = bool(np.all(w2 >= -1e-12))
    return np.sqrt(np.clip(w2, 0.0, None)), feasible


def kinetic_energy_rot(w: np.ndarray, p: QuadParams) -> float:
    """½ ωᵀ M ω."""
    return 0.5 * float(np.sum(np.asarray(p.inertia) * w * w))


def hover_thrust(p: QuadParams) -> float:
    """u1 that balances gravity when level: −m g."""
    return -p.mass * p.gravity


