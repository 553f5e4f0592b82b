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
    RK4 of (1)-(4) unrolled (the same operations, in the same order, as the reference
    form), then the Newton polar step of :func:`vtrack.geometry.so3.orthonormalize`."""
    J = p.inertia
    c = (p.mass, p.gravity, p.force_disturbance_gain, p.torque_disturbance_gain,
         float(J[0]), float(J[1]), float(J[2]))
    x0, x1, x2 = s.x.tolist()
    v0, v1, v2 = s.v.tolist()
    r = s.R.ravel().tolist()
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
    w0, w1, w2 = s.w.tolist()
    h = 0.5 * dt
    d1, a1, b1, c1 = _rhs(v0, v1, v2, r, w0, w1, w2, u1, t0, t1, t2, c)
    _, a2, b2, c2 = k2 = _rhs(
        v0 + h * a1[0], v1 + h * a1[1], v2 + h * a1[2],
        (r0 + h * b1[0], r1 + h * b1[1], r2 + h * b1[2], r3 + h * b1[3], r4 + h * b1[4],
         r5 + h * b1[5], r6 + h * b1[6], r7 + h * b1[7], r8 + h * b1[8]),
        w0 + h * c1[0], w1 + h * c1[1], w2 + h * c1[2], u1, t0, t1, t2, c)
    _, a3, b3, c3 = k3 = _rhs(
        v0 + h * a2[0], v1 + h * a2[1], v2 + h * a2[2],
        (r0 + h * b2[0], r1 + h * b2[1], r2 + h * b2[2], r3 + h * b2[3], r4 + h * b2[4],
         r5 + h * b2[5], r6 + h * b2[6], r7 + h * b2[7], r8 + h * b2[8]),
        w0 + h * c2[0], w1 + h * c2[1], w2 + h * c2[2], u1, t0, t1, t2, c)
    _, a4, b4, c4 = k4 = _rhs(
        v0 + dt * a3[0], v1 + dt * a3[1], v2 + dt * a3[2],
        (r0 + dt * b3[0], r1 + dt * b3[1], r2 + dt * b3[2], r3 + dt * b3[3], r4 + dt * b3[4],
         r5 + dt * b3[5], r6 + dt * b3[6], r7 + dt * b3[7], r8 + dt * b3[8]),
        w0 + dt * c3[0], w1 + dt * c3[1], w2 + dt * c3[2], u1, t0, t1, t2, c)
    d2, d3, d4 = k2[0], k3[0], k4[0]
    e = dt / 6.0
    R = np.array([r[i] + e * (b1[i] + 2.0 * (b2[i] + b3[i]) + b4[i]) for i in range(9)])
    R = R.reshape(3, 3)
    R = R @ (_3I - R.T @ R) * 0.5  # orthonormalize (so3.py), the constant made once
    return QuadState(
        np.array([x0 + e * (d1[0] + 2.0 * (d2[0] + d3[0]) + d4[0]),
                  x1 + e * (d1[1] + 2.0 * (d2[1] + d3[1]) + d4[1]),
                  x2 + e * (d1[2] + 2.0 * (d2[2] + d3[2]) + d4[2])]),
        np.array([v0 + e * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0]),
                  v1 + e * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1]),
                  v2 + e * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])]),
        R,
        np.array([w0 + e * (c1[0] + 2.0 * (c2[0] + c3[0]) + c4[0]),
                  w1 + e * (c1[1] + 2.0 * (c2[1] + c3[1]) + c4[1]),
                  w2 + e * (c1[2] + 2.0 * (c2[2] + c3[2]) + c4[2])]))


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


