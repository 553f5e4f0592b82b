"""The vehicle's own flight controller: cascaded position → attitude → rate loops.

Pure functions and one small stateful class; the vehicle process (and the single-process
model) wire them to the physics.  Frames: I is NED, F is FRD (docs/CONVENTIONS.md).

Rate loop — the seed's torque law (58) less the cross term −Π B̄ᵀ r that only the
companion could compute (DESIGN.md, "why the split falls where it does"):

    τ = M ω̇_n  +  S(ω) M ω  +  k_η η  +  η ζ2² / ε2,      η = ω_n − ω   (47), (58)
    ζ2 = g_v ‖v‖ + g_ω ‖ω‖                                                 (76)

with ω̇_n a finite difference of the setpoint (the feed-forward M Π U̇_n1 of (58)).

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
    ex, ey, ez = (float(x_sp[i]) - float(x_I[i]) for i in range(3))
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
    R = R_I_F
    r = [[float(R[i][j]) for j in range(3)] for i in range(3)]
    u1 = fx * r[0][2] + fy * r[1][2] + fz * r[2][2]  # on the current body z: < 0 lifts
    u1 = max(-thrust_max, min(0.0, u1))
    # e_R = ½ vee(R_dᵀR − RᵀR_d), R_d = [b1 b2 b3]: with M = R_dᵀR, e_R = ½ vee(M − Mᵀ).
    d = (b1, b2, b3)
    M = [[sum(d[i][k] * r[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    e = (0.5 * (M[2][1] - M[1][2]), 0.5 * (M[0][2] - M[2][0]), 0.5 * (M[1][0] - M[0][1]))
    lim = g.max_rate
    w_n = np.array([max(-lim, min(lim, -g.k_att * c)) for c in e])
    return u1, w_n


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class RateController:
    """Body-rate loop, (58) less the cross term; see the module docstring."""

    def __init__(self, inertia, k_eta: float = 100.0, eps2: float = 0.1,
                 zeta2_v_gain: float = 0.1, zeta2_w_gain: float = 0.1):
        self.M = np.asarray(inertia, dtype=float)  # diagonal
        self.k_eta = k_eta
        self.eps2 = eps2
        self.gv, self.gw = zeta2_v_gain, zeta2_w_gain
        self.reset()

    def reset(self):
        self._prev = None  # the last distinct setpoint ...
        self._since = 0.0  # ... and the time since it came
        self._wdot = np.zeros(3)

    def torque(self, w_n, w, v, dt: float) -> np.ndarray:
        """``w_n`` is sampled every step; an offboard setpoint changes only when a new one
        arrives (every 10 ms at 100 Hz) and is held in between.  The feed-forward M ω̇_n
        of (58) is therefore the slope between successive *distinct* setpoints over the
        time between them, held until the next one: a first-order hold.  (Differencing
        the held samples every step instead turns each 10 ms update into a one-step
        torque spike: measured, ±5 N·m chatter on every axis in the SITL rung.)"""
        w_n = np.asarray(w_n, dtype=float)
        self._since += dt
        if self._prev is None:
            self._prev, self._since = w_n.copy(), 0.0
        elif np.any(w_n != self._prev):
            self._wdot = (w_n - self._prev) / self._since
            self._prev, self._since = w_n.copy(), 0.0
        elif self._since > 0.1:  # no new setpoint for 0.1 s: nothing to feed forward
            self._wdot = np.zeros(3)
        wdot_n = self._wdot
        eta = w_n - w  # (47)
        zeta2 = self.gv * float(np.linalg.norm(v)) + self.gw * float(np.linalg.norm(w))  # (76)
        Mw = self.M * w
        SwMw = np.array([w[1] * Mw[2] - w[2] * Mw[1], w[2] * Mw[0] - w[0] * Mw[2],
                         w[0] * Mw[1] - w[1] * Mw[0]])
        return self.M * wdot_n + SwMw + self.k_eta * eta + eta * (zeta2 ** 2 / self.eps2)  # (58)
