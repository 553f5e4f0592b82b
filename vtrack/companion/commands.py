"""From the controller's Ū_n = [u1, ω_n, θ̇_c] of (50) to what a real autopilot takes.

- SET_ATTITUDE_TARGET, type_mask 128 (attitude ignored): body rates ω_n (FRD, rad/s) and
  ``thrust`` = −u1 / thrust_max in 0..1 (the vehicle maps it linearly back to |u1|).
- GIMBAL_MANAGER_SET_ATTITUDE with a NaN quaternion: angular velocity J_c θ̇_c, the
  camera's rate relative to the body in the vehicle frame (docs/MAVLINK.md).
- Hold: zero rates, hover thrust m g / thrust_max, gimbal still.
"""

from __future__ import annotations

import math

import numpy as np

from vtrack.config.schema import OFFBOARD_MAX_BODY_RATE_RAD_S
from vtrack.wire.mav import mavlink

__all__ = ["rates_and_thrust", "hold_setpoint", "attitude_target_msg", "gimbal_rate_msg",
           "pan_tilt_from_status", "pan_tilt_of_quaternion"]

NAN = math.nan


def rates_and_thrust(Un: np.ndarray, thrust_max: float,
                     max_rate: float = OFFBOARD_MAX_BODY_RATE_RAD_S):
    """(ω_n clipped to ±max_rate, thrust 0..1) from Ū_n (u1 ≤ 0 lifts).  The clip is the
    vehicle's acceptance limit (VT_OF_MAX_RATE's default, one constant for both sides),
    so a setpoint is never refused; the law's own limit, controller.body_rate_limit_rad_s,
    is applied before, in the law (command_limits)."""
    thrust = min(1.0, max(0.0, -float(Un[0]) / thrust_max))
    u = Un.tolist() if isinstance(Un, np.ndarray) else [float(x) for x in Un]
    # np.clip's result element by element (a NaN stays NaN, as np.clip keeps it)
    rates = np.array([x if x != x else min(max_rate, max(-max_rate, x)) for x in u[1:4]])
    return rates, thrust


def hold_setpoint(mass: float, gravity: float, thrust_max: float):
    return np.zeros(3), mass * gravity / thrust_max


def attitude_target_msg(sysid: int, t_boot_ms: int, rates, thrust):
    return mavlink.MAVLink_set_attitude_target_message(
        int(t_boot_ms) & 0xFFFFFFFF, sysid, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        [1.0, 0.0, 0.0, 0.0], float(rates[0]), float(rates[1]), float(rates[2]), float(thrust))


def gimbal_rate_msg(sysid: int, pan: float, pan_rate: float, tilt_rate: float,
                    max_rate: float = 3.0):
    pr = max(-max_rate, min(max_rate, float(pan_rate)))
    tr = max(-max_rate, min(max_rate, float(tilt_rate)))
    # w = J_c(θ_p) [θ̇_p, θ̇_t]ᵀ of (9) on floats, in the order NumPy's 3×2 product sums
    # (from 0, left to right: the same bits, signed zeros included; tests/test_float_paths.py)
    cp, sp = math.cos(pan), math.sin(pan)
    return mavlink.MAVLink_gimbal_manager_set_attitude_message(
        sysid, 1, 0, 0, [NAN, NAN, NAN, NAN], 0.0 + 1.0 * pr + 0.0 * tr,
        0.0 + 0.0 * pr + cp * tr, 0.0 + 0.0 * pr + sp * tr)


def pan_tilt_from_status(msg):
    """(θ_p, θ_t, θ̇_p, θ̇_t) from GIMBAL_DEVICE_ATTITUDE_STATUS (docs/MAVLINK.md)."""
    return pan_tilt_from_fields(msg.q, msg.angular_velocity_x, msg.angular_velocity_y,
                                msg.angular_velocity_z)


def pan_tilt_from_fields(q, wx: float, wy: float, wz: float):
    """:func:`pan_tilt_from_status` of the message's fields: the quaternion ``q`` and the
    angular velocity (rad/s, vehicle frame)."""
    pan, tilt = pan_tilt_of_quaternion(q)
    return pan, tilt, wx, math.cos(pan) * wy + math.sin(pan) * wz


def pan_tilt_of_quaternion(q):
    """:func:`vtrack.geometry.mavlink_gimbal.pan_tilt_from_quaternion` on floats, the same
    bits (a status a telemetry sample: ≈ 10 → 3 µs): R_C^F = R_F^G R_C_Gᵀ of the gimbal's
    quaternion (``R_from_quat``'s arithmetic), of which the angles need four entries; with
    R_C_G's 0/1 entries each is one entry of R_F^G plus exact zeros, summed in the 3×3
    product's order (tests/test_companion_float_paths.py, signed zeros included)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    m00, m01 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z)
    m02, m10 = 2 * (x * z + w * y), 2 * (x * y + w * z)
    m11, m12 = 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    m20, m21, m22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    # R_C^F[2,1], [1,1], [0,2], [0,0] (R_C_G = [[0,1,0],[0,0,1],[1,0,0]])
    r21 = m20 * 0.0 + m21 * 0.0 + m22 * 1.0
    r11 = m10 * 0.0 + m11 * 0.0 + m12 * 1.0
    r02 = m00 * 1.0 + m01 * 0.0 + m02 * 0.0
    r00 = m00 * 0.0 + m01 * 1.0 + m02 * 0.0
    return math.atan2(r21, r11), math.atan2(r02, r00)
