"""Gimbal protocol v2 for the seed's pan-tilt unit (component MAV_COMP_ID_GIMBAL = 154):
what the gimbal manager was last asked for.  The pan/tilt ↔ MAVLink gimbal-frame
mapping is stated once, in :mod:`vtrack.geometry.mavlink_gimbal` (and docs/MAVLINK.md)."""

from __future__ import annotations

import math

from vtrack.geometry.mavlink_gimbal import (R_C_G, R_from_quat, gimbal_quaternion,  # noqa: F401
                                     mavlink_rates_from_pan_tilt, pan_tilt_from_pitch_yaw,
                                     pan_tilt_rates_from_mavlink, pitch_yaw_from_pan_tilt,
                                     quat_from_R)

__all__ = ["R_C_G", "pan_tilt_rates_from_mavlink", "mavlink_rates_from_pan_tilt",
           "pan_tilt_from_pitch_yaw", "pitch_yaw_from_pan_tilt", "quat_from_R", "R_from_quat",
           "gimbal_quaternion", "GimbalCommand"]


class GimbalCommand:
    """What the gimbal manager was last asked for: rates, or angles to servo to.

    Rates time out after ``rate_timeout`` s (the unit then holds still), like a
    streamed setpoint.  Angles are reached with a proportional law at the rate limit.
    """

    def __init__(self, rate_timeout: float = 1.0, k_angle: float = 4.0):
        self.mode = "hold"
        self.rates = (0.0, 0.0)
        self.angles = (0.0, 0.0)
        self.t_cmd = -math.inf
        self.rate_timeout = rate_timeout
        self.k = k_angle

    def set_rates(self, t, pan_rate, tilt_rate):
        self.mode, self.rates, self.t_cmd = "rate", (pan_rate, tilt_rate), t

    def set_angles(self, t, pan, tilt):
        self.mode, self.angles, self.t_cmd = "angle", (pan, tilt), t

    def rates_now(self, t, pan, tilt):
        if self.mode == "rate":
            if t - self.t_cmd > self.rate_timeout:
                self.mode = "hold"
                return 0.0, 0.0
            return self.rates
        if self.mode == "angle":
            return self.k * (self.angles[0] - pan), self.k * (self.angles[1] - tilt)
        return 0.0, 0.0
