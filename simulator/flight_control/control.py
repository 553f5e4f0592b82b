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

from geometry.so3 import vee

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
    """
    e = np.asarray(x_sp, dtype=float) - x_I
    v_dem = np.asarray(v_sp, dtype=float).copy()
    kxy = g.kp_xy / g.kd_xy
    kz = g.kp_z / g.kd_z
    vxy = kxy * e[:2]
    n = math.hypot(vxy[0], vxy[1])
    if n > g.max_speed_xy:
        vxy *= g.max_speed_xy / n
    v_dem[:2] += vxy
    v_dem[2] += max(-g.max_speed_z, min(g.max_speed_z, kz * e[2]))
    a = np.array([g.kd_xy, g.kd_xy, g.kd_z]) * (v_dem - v_I)
    # Tilt limit: horizontal acceleration at most tan(max_tilt) of the vertical.
    az = gravity - a[2]  # upward specific force needed (> 0)
    az = max(az, 0.2 * gravity)
    ah = math.hypot(a[0], a[1])
    amax = az * math.tan(g.max_tilt)
    if ah > amax:
        a[:2] *= amax / ah
    f = mass * np.array([a[0], a[1], -az])  # thrust force in I (gravity added separately)
    fn = float(np.linalg.norm(f))
    b3 = -f / fn  # desired body z (thrust along −z)
    b1c = np.array([math.cos(yaw_sp), math.sin(yaw_sp), 0.0])
    b2 = np.cross(b3, b1c)
    b2 /= np.linalg.norm(b2)
    b1 = np.cross(b2, b3)
    R_d = np.column_stack((b1, b2, b3))
    u1 = float(f @ R_I_F[:, 2])  # projection on the current body z: negative lifts
    u1 = max(-thrust_max, min(0.0, u1))
    e_R = 0.5 * vee(R_d.T @ R_I_F - R_I_F.T @ R_d)
    w_n = np.clip(-g.k_att * e_R, -g.max_rate, g.max_rate)
    return u1, w_n


class RateController:
    """Body-rate loop, (58) less the cross term; see the module docstring."""

    def __init__(self, inertia, k_eta: float = 100.0, eps2: float = 0.1,
                 zeta2_v_gain: float = 0.1, zeta2_w_gain: float = 0.1):
        self.M = np.asarray(inertia, dtype=float)  # diagonal
        self.k_eta = k_eta
        self.eps2 = eps2
        self.gv, self.gw = zeta2_v_gain, zeta2_w_gain
        self._prev = None

    def reset(self):
        self._prev = None

    def torque(self, w_n, w, v, dt: float) -> np.ndarray:
        w_n = np.asarray(w_n, dtype=float)
        wdot_n = np.zeros(3) if self._prev is None else (w_n - self._prev) / dt
        self._prev = w_n.copy()
        eta = w_n - w  # (47)
        zeta2 = self.gv * float(np.linalg.norm(v)) + self.gw * float(np.linalg.norm(w))  # (76)
        Mw = self.M * w
        SwMw = np.array([w[1] * Mw[2] - w[2] * Mw[1], w[2] * Mw[0] - w[0] * Mw[2],
                         w[0] * Mw[1] - w[1] * Mw[0]])
        return self.M * wdot_n + SwMw + self.k_eta * eta + eta * (zeta2 ** 2 / self.eps2)  # (58)
