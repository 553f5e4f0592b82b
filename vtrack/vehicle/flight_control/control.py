"""The vehicle's own flight controller: cascaded position → attitude → rate loops.

Pure functions and one small stateful class; the vehicle process (and the single-process
model) wire them to the physics.  Frames: I is NED, F is FRD (docs/CONVENTIONS.md).

Rate loop — the seed's torque law (58) less the cross term −Π B̄ᵀ r that only the
companion could compute (docs/DESIGN.md, "why the split falls where it does"):

    τ = M ω̇_r  +  S(ω) M ω  +  k_η η  +  η ζ2² / ε2,      η = ω_r − ω   (47), (58)
    ζ2 = g_v ‖v‖ + g_ω ‖ω‖                                                 (76)

where ω_r is the setpoint ω_n through a first-order reference filter,
ω̇_r = (ω_n − ω_r) / τ_r, and ω̇_r its exact derivative (the feed-forward M Π U̇_n1 of
(58)).  Why a filter: an offboard setpoint arrives as a staircase (250 Hz here), and the
seed's law wants a continuous ω_n with a known derivative.  Fed the raw staircase, a step
Δ makes η jump by Δ, i.e. a k_η Δ torque kick (5 N·m for Δ = 0.05 rad/s at k_η = 100),
and any slope estimated from the steps is a pulse train of height M Δ / T on top.  The
filter is what PX4's rate loop does in spirit (its D-term and setpoint paths are
low-passed, it never differentiates a raw setpoint step): ω_r is continuous, its
derivative is known exactly, and a step Δ asks at most M Δ / τ_r of the feed-forward
while η stays small, at the cost of τ_r of lag (5.3 ms at the default 30 Hz).  τ_r ≤ 0
passes the setpoint through unfiltered with no feed-forward (the law without M ω̇_n).

Position loop (hold, takeoff, land, position setpoints): a PD law on position gives the
desired acceleration in I; the thrust vector m(a − g e3) fixes the desired body z axis
(thrust acts along −z_F) and |u1|; the desired yaw completes R_d; a proportional law on
the attitude error e_R = ½ vee(R_dᵀR − RᵀR_d) gives the body-rate setpoint ω_n.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np



__all__ = ["PositionGains", "position_control", "RateController"]


@dataclass(frozen=True)
class PositionGains:
    kp_xy: float = 1.0  # 1/s²
    kd_xy: float = 1.6  # 1/s
    kp_z: float = 2.0
    kd_z: float = 2.6
    k_att: float = 6.0  # rad/s per rad
    max_tilt: float = 0.6  # rad
    max_rate: float = 3.0  # rad/s, each body axis
    max_speed_xy: float = 5.0  # m/s, velocity demanded by the position error
    max_speed_z: float = 2.0  # m/s


def position_control(x_I, v_I, R_I_F, x_sp, v_sp, yaw_sp: float, mass: float,
                     gravity: float, thrust_max: float, g: PositionGains = PositionGains()):
    """Thrust u1 (N, ≤ 0) and body-rate setpoint ω_n (rad/s, F) to reach ``x_sp``.

    ``v_sp`` is a feed-forward velocity (I).  The position error is first turned into a
    bounded velocity demand, so a far setpoint is approached at ``max_speed_*``.
    Written on floats: it runs every physics step, and NumPy's per-call overhead on
    3-vectors cost more than the arithmetic.
    """
    s0, s1, s2 = x_sp[0], x_sp[1], x_sp[2]
    ex, ey, ez = float(s0) - float(x_I[0]), float(s1) - float(x_I[1]), float(s2) - float(x_I[2])
    kxy, kz = g.kp_xy / g.kd_xy, g.kp_z / g.kd_z
    vx, vy = kxy * ex, kxy * ey
    n = math.hypot(vx, vy)
    if n > g.max_speed_xy:
        vx, vy = vx * g.max_speed_xy / n, vy * g.max_speed_xy / n
    vz = max(-g.max_speed_z, min(g.max_speed_z, kz * ez))
    ax = g.kd_xy * (float(v_sp[0]) + vx - float(v_I[0]))
    ay = g.kd_xy * (float(v_sp[1]) + vy - float(v_I[1]))
    az_dem = g.kd_z * (float(v_sp[2]) + vz - float(v_I[2]))
    # Tilt limit: horizontal acceleration at most tan(max_tilt) of the vertical.
    az = max(gravity - az_dem, 0.2 * gravity)  # upward specific force needed (> 0)
    ah = math.hypot(ax, ay)
    amax = az * math.tan(g.max_tilt)
    if ah > amax:
        ax, ay = ax * amax / ah, ay * amax / ah
    fx, fy, fz = mass * ax, mass * ay, -mass * az  # thrust force in I (NED)
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    b3 = (-fx / fn, -fy / fn, -fz / fn)  # desired body z: thrust acts along −z
    c1 = (math.cos(yaw_sp), math.sin(yaw_sp), 0.0)
    b2 = _cross(b3, c1)
    nb2 = math.sqrt(b2[0] ** 2 + b2[1] ** 2 + b2[2] ** 2)
    b2 = (b2[0] / nb2, b2[1] / nb2, b2[2] / nb2)
    b1 = _cross(b2, b3)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R_I_F, dtype=float).tolist()
    u1 = fx * r02 + fy * r12 + fz * r22  # on the current body z: < 0 lifts
    u1 = max(-thrust_max, min(0.0, u1))
    # e_R = ½ vee(R_dᵀR − RᵀR_d), R_d = [b1 b2 b3]: with M = R_dᵀR, e_R = ½ vee(M − Mᵀ);
    # only the off-diagonal M_ij = b_i · R[:, j] are needed (summed from 0.0, in order)
    M21 = 0.0 + b3[0] * r01 + b3[1] * r11 + b3[2] * r21
    M12 = 0.0 + b2[0] * r02 + b2[1] * r12 + b2[2] * r22
    M02 = 0.0 + b1[0] * r02 + b1[1] * r12 + b1[2] * r22
    M20 = 0.0 + b3[0] * r00 + b3[1] * r10 + b3[2] * r20
    M10 = 0.0 + b2[0] * r00 + b2[1] * r10 + b2[2] * r20
    M01 = 0.0 + b1[0] * r01 + b1[1] * r11 + b1[2] * r21
    lim, k = g.max_rate, g.k_att
    w_n = np.array([max(-lim, min(lim, -k * (0.5 * (M21 - M12)))),
                    max(-lim, min(lim, -k * (0.5 * (M02 - M20)))),
                    max(-lim, min(lim, -k * (0.5 * (M10 - M01))))])
    return u1, w_n


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class RateController:
    """Body-rate loop, (58) less the cross term; see the module docstring.

    ``inertia``: diag M (kg·m²), body FRD; ``k_eta`` (N·m·s/rad), ``eps2``, ζ2 gains of
    (58), (76); ``ref_tau``: τ_r of the reference filter (s)."""

    def __init__(self, inertia, k_eta: float = 100.0, eps2: float = 0.1,
                 zeta2_v_gain: float = 0.1, zeta2_w_gain: float = 0.1,
                 ref_tau: float = 1.0 / (2.0 * math.pi * 30.0)):
        self.M = np.asarray(inertia, dtype=float)  # diagonal
        self._M = tuple(self.M.tolist())
        self._a_for, self._a = None, 0.0  # the filter's 1 − e^(−dt/τ_r), for (dt, τ_r)
        self.k_eta = k_eta
        self.eps2 = eps2
        self.gv, self.gw = zeta2_v_gain, zeta2_w_gain
        self.ref_tau = ref_tau
        self.reset()

    def reset(self):
        self._ref = None  # ω_r (rad/s, F), 3 floats; None: start from the next setpoint

    def torque(self, w_n, w, v, dt: float) -> np.ndarray:
        """Torque (N·m, F) for the setpoint ``w_n`` (rad/s, F, sampled every step and held
        between offboard updates), the body rate ``w`` (rad/s, F) and velocity ``v``
        (m/s, F), over a step of ``dt`` s: :meth:`torque3` as an array."""
        w0, w1, w2 = np.asarray(w, dtype=float).tolist()
        v0, v1, v2 = np.asarray(v, dtype=float).tolist()
        return np.array(self.torque3(float(w_n[0]), float(w_n[1]), float(w_n[2]),
                                     w0, w1, w2, v0, v1, v2, dt))

    def torque3(self, n0: float, n1: float, n2: float, w0: float, w1: float, w2: float,
                v0: float, v1: float, v2: float, dt: float) -> tuple:
        """:meth:`torque` on floats: ω_n = (n0, n1, n2), ω = (w0, w1, w2), v = (v0, v1, v2),
        the torque as 3 floats (the vehicle's 1 kHz path: no array made or read).

        Element by element in the order NumPy would (the same numbers); the norms of (76)
        as NumPy's ``v @ v`` (a 3-element ddot sums in order, no fused multiply-add:
        tests/test_float_paths.py holds the two to the same bits)."""
        ref = self._ref
        if ref is None or self.ref_tau <= 0.0:
            self._ref = (n0, n1, n2)
            d0 = d1 = d2 = 0.0
            e0, e1, e2 = n0 - w0, n1 - w1, n2 - w2  # (47)
        else:
            f0, f1, f2 = ref
            e0, e1, e2 = f0 - w0, f1 - w1, f2 - w2  # (47): ω_r and ω both at the start
            if self._a_for != (dt, self.ref_tau):
                self._a_for = (dt, self.ref_tau)
                self._a = 1.0 - math.exp(-dt / self.ref_tau)  # exact for w_n held over dt
            a = self._a
            k = a / dt
            d0, d1, d2 = (n0 - f0) * k, (n1 - f1) * k, (n2 - f2) * k  # mean ω̇_r over the step
            self._ref = (f0 + (n0 - f0) * a, f1 + (n1 - f1) * a, f2 + (n2 - f2) * a)
        # (76): ‖v‖, ‖ω‖ as vnorm's √(x·x), the dot summed in order
        zeta2 = self.gv * math.sqrt(v0 * v0 + v1 * v1 + v2 * v2) + \
            self.gw * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        M0, M1, M2 = self._M
        h0, h1, h2 = M0 * w0, M1 * w1, M2 * w2
        c = zeta2 ** 2 / self.eps2
        ke = self.k_eta
        return (  # (58)
            M0 * d0 + (w1 * h2 - w2 * h1) + ke * e0 + e0 * c,
            M1 * d1 + (w2 * h0 - w0 * h2) + ke * e1 + e1 * c,
            M2 * d2 + (w0 * h1 - w1 * h0) + ke * e2 + e2 * c)
