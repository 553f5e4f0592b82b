"""The seed's pan-tilt unit in MAVLink's gimbal protocol v2 frame — a fixed mapping shared
by the vehicle (simulator/flight_control/gimbal_manager.py) and the companion.
How the seed's pan and tilt map onto MAVLink's gimbal frame (a fixed mapping, stated
once here and in docs/MAVLINK.md):

- Angular velocity.  MAVLink's gimbal angular velocity (x, y, z) = (roll, pitch, yaw
  rate), in the vehicle's FRD frame, is read as ω_FC^F, the camera's angular velocity
  relative to the body, eq. (9): ω_FC^F = J_c θ̇_c = [θ̇_p, cos θ_p θ̇_t, sin θ_p θ̇_t].
  So pan is the gimbal's roll axis and tilt its pitch axis at θ_p = 0; a companion
  commanding θ̇_c sends J_c θ̇_c, and the unit applies the least-squares inverse
  θ̇_p = ω_x, θ̇_t = cos θ_p ω_y + sin θ_p ω_z (exact for any ω in the range of J_c).
  Positive pan rolls the camera right, positive tilt pitches it up (towards forward).
- Attitude.  MAVLink's gimbal frame G has x along the optical axis (neutral = forward).
  The seed's camera C (OpenCV axes) has z along the optical axis, so
  R_F_G = R_F_C R_C_G with R_C_G = [[0,1,0],[0,0,1],[1,0,0]]: at θ_p = θ_t = 0 the
  gimbal reports pitch −90° (pointing down); image-right is body forward, so the
  reported quaternion also carries a 90° turn about the optical axis.
- Pitch/yaw angle commands (GIMBAL_MANAGER_SET_PITCHYAW, MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
  GIMBAL_MANAGER_SET_ATTITUDE with a quaternion) ask for an optical-axis direction
  d = [cos α cos β, cos α sin β, −sin α] (α pitch up, β yaw right, vehicle frame); a
  two-axis unit reaches it with θ_t = asin(d_x), θ_p = atan2(−d_y, d_z).  The roll about
  the optical axis is what the two axes leave, not commanded.
"""

from __future__ import annotations

import math

import numpy as np

from .pantilt import J_c, R_F_C

__all__ = ["R_C_G", "pan_tilt_rates_from_mavlink", "mavlink_rates_from_pan_tilt",
           "pan_tilt_from_pitch_yaw", "pitch_yaw_from_pan_tilt", "quat_from_R", "quat_from_R4",
           "R_from_quat", "gimbal_quaternion", "gimbal_quaternion4", "pan_tilt_from_quaternion"]

R_C_G = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def pan_tilt_rates_from_mavlink(pan: float, wx: float, wy: float, wz: float):
    """(θ̇_p, θ̇_t) from MAVLink's gimbal angular velocity (vehicle frame)."""
    return wx, math.cos(pan) * wy + math.sin(pan) * wz


def mavlink_rates_from_pan_tilt(pan: float, pan_rate: float, tilt_rate: float):
    """MAVLink gimbal angular velocity (x, y, z) for commanded (θ̇_p, θ̇_t): J_c θ̇_c."""
    w = J_c(pan) @ np.array([pan_rate, tilt_rate])
    return float(w[0]), float(w[1]), float(w[2])


def pan_tilt_from_pitch_yaw(pitch: float, yaw: float):
    d = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                  -math.sin(pitch)])
    tilt = math.asin(max(-1.0, min(1.0, d[0])))
    pan = math.atan2(-d[1], d[2])
    return pan, tilt


def pitch_yaw_from_pan_tilt(pan: float, tilt: float):
    d = R_F_C(pan, tilt)[:, 2]  # optical axis in F
    pitch = math.asin(max(-1.0, min(1.0, -d[2])))
    yaw = math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > 1e-9 else 0.0
    return pitch, yaw


def quat_from_R(R: np.ndarray):
    """(w, x, y, z) of a rotation matrix, w ≥ 0, as an array: :func:`quat_from_R4`."""
    return np.array(quat_from_R4(*np.asarray(R).ravel().tolist()))


def quat_from_R4(r00: float, r01: float, r02: float, r10: float, r11: float, r12: float,
                 r20: float, r21: float, r22: float) -> tuple:
    """(w, x, y, z) of a rotation matrix given row-major as 9 floats, w ≥ 0, as 4 floats.
    The same double operations as on NumPy scalars and arrays, without their overhead
    (the vehicle calls it for every ODOMETRY and gimbal status, issue 12): the norm as
    ``vnorm``'s √(q·q) (a 4-element ddot sums in order: tests/test_float_paths.py), the
    division and the sign flip element by element, as NumPy does them."""
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q0, q1, q2, q3 = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        q0, q1, q2, q3 = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        q0, q1, q2, q3 = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        q0, q1, q2, q3 = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    q0, q1, q2, q3 = q0 / n, q1 / n, q2 / n, q3 / n
    return (q0, q1, q2, q3) if q0 >= 0 else (-q0, -q1, -q2, -q3)


def R_from_quat(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def gimbal_quaternion(pan: float, tilt: float):
    """Quaternion of R_F_G (gimbal frame → vehicle FRD) for GIMBAL_DEVICE_ATTITUDE_STATUS."""
    return quat_from_R(R_F_C(pan, tilt) @ R_C_G)


def gimbal_quaternion4(pan: float, tilt: float) -> tuple:
    """:func:`gimbal_quaternion` on floats, the same bits (tests/test_float_paths.py).
    R_C_G permutes columns: (R_F_C R_C_G)[:, j] is R_F_C[:, (2, 0, 1)[j]], each element
    its product's single term added to a zero accumulator, as OpenBLAS's dgemm does
    (``0.0 + a``: a −0.0 comes out +0.0; every other product is by 0 or 1, exact)."""
    cp, sp = math.cos(pan), math.sin(pan)
    ct, st = math.cos(tilt), math.sin(tilt)
    # R_F_C of (8), row-major: [ct, 0, st], [sp st, cp, −sp ct], [−cp st, sp, cp ct]
    a10, a20 = sp * st, -cp * st
    a12, a22 = -sp * ct, cp * ct
    return quat_from_R4(0.0 + st, 0.0 + ct, 0.0 + 0.0,
                        0.0 + a12, 0.0 + a10, 0.0 + cp,
                        0.0 + a22, 0.0 + a20, 0.0 + sp)


def pan_tilt_from_quaternion(q):
    """(θ_p, θ_t) from the gimbal quaternion of GIMBAL_DEVICE_ATTITUDE_STATUS."""
    R = R_from_quat(q) @ R_C_G.T  # R_C^F of (8)
    return math.atan2(R[2, 1], R[1, 1]), math.atan2(R[0, 2], R[0, 0])
