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
    t0, t1, t2 = float(tau[0]), float(tau[1]), float(tau[2])
    J = p.inertia
    c = (p.mass, p.gravity, p.force_disturbance_gain, p.torque_disturbance_gain,
         float(J[0]), float(J[1]), float(J[2]))
    x = s.x.tolist()
    v = s.v.tolist()
    r = s.R.ravel().tolist()
    w = s.w.tolist()
    h = 0.5 * dt
    k1 = _rhs(*v, r, *w, u1, t0, t1, t2, c)
    k2 = _rhs(*[v[i] + h * k1[1][i] for i in range(3)], [r[i] + h * k1[2][i] for i in range(9)],
              *[w[i] + h * k1[3][i] for i in range(3)], u1, t0, t1, t2, c)
    k3 = _rhs(*[v[i] + h * k2[1][i] for i in range(3)], [r[i] + h * k2[2][i] for i in range(9)],
              *[w[i] + h * k2[3][i] for i in range(3)], u1, t0, t1, t2, c)
    k4 = _rhs(*[v[i] + dt * k3[1][i] for i in range(3)], [r[i] + dt * k3[2][i] for i in range(9)],
              *[w[i] + dt * k3[3][i] for i in range(3)], u1, t0, t1, t2, c)
    e = dt / 6.0

    def comb(j, y, n):
        a, b, cc, d = k1[j], k2[j], k3[j], k4[j]
        return [y[i] + e * (a[i] + 2.0 * (b[i] + cc[i]) + d[i]) for i in range(n)]

    R = orthonormalize(np.array(comb(2, r, 9)).reshape(3, 3))
    return QuadState(np.array(comb(0, x, 3)), np.array(comb(1, v, 3)), R, np.array(comb(3, w, 3)))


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


