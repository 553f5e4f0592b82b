"""Gimbal manager of :class:`.px4.FlightController` (gimbal protocol v2): the
GIMBAL_MANAGER_SET_* messages, DO_GIMBAL_MANAGER_PITCHYAW/CONFIGURE, ROI (a mixin).
No I/O."""

from __future__ import annotations

import math

import numpy as np

from vtrack.wire.mav import mavlink
from .gimbal_manager import (R_from_quat, pan_tilt_from_pitch_yaw,
                             pan_tilt_rates_from_mavlink)
from .px4_params import COMP_AUTOPILOT, COMP_GIMBAL, _finite

A = mavlink  # short alias for constants

__all__ = ["GimbalManager", "GIMBAL_MANAGER_COMMANDS"]


class GimbalManager:
    # ------------------------------------------------------------------ gimbal protocol v2
    def _on_gimbal_manager_set_attitude(self, msg, t, q, g, on_ground):
        if not self.gimbal_control_allowed(msg):
            return self._reject("gimbal: another client has control")
        wx, wy, wz = msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z
        mq = msg.q
        # rates only (the companion's case, each control period): q is NaN, no NumPy
        if all(math.isfinite(v) for v in mq) and \
                abs(np.linalg.norm(qq := np.array(mq, dtype=float)) - 1) < 0.05:
            d = R_from_quat(qq)[:, 0]  # gimbal x = optical axis, in the vehicle frame
            pitch = math.asin(max(-1.0, min(1.0, -d[2])))
            yaw = math.atan2(d[1], d[0])
            pan, tilt = pan_tilt_from_pitch_yaw(pitch, yaw)
            return self._set_gimbal_angles(t, pan, tilt)
        if not _finite(wx if math.isfinite(wx) else 0.0):
            return self._reject("gimbal")
        w = [v if math.isfinite(v) else 0.0 for v in (wx, wy, wz)]
        if all(not math.isfinite(v) for v in (wx, wy, wz)):
            return self._reject("gimbal: nothing to do")
        if max(abs(v) for v in w) > 10.0:
            return self._reject("gimbal rate out of range")
        pr, tr = pan_tilt_rates_from_mavlink(g.pan, *w)
        self.gimbal_cmd.set_rates(t, pr, tr)

    def _set_gimbal_angles(self, t, pan, tilt):
        lim_p, lim_t = self.gp.pan_limit, self.gp.tilt_limit
        self.gimbal_cmd.set_angles(t, max(-lim_p, min(lim_p, pan)), max(-lim_t, min(lim_t, tilt)))

    def _on_gimbal_manager_set_pitchyaw(self, msg, t, q, g, on_ground):
        if not self.gimbal_control_allowed(msg):
            return self._reject("gimbal: another client has control")
        if _finite(msg.pitch, msg.yaw):
            return self._set_gimbal_angles(t, *pan_tilt_from_pitch_yaw(msg.pitch, msg.yaw))
        if _finite(msg.pitch_rate, msg.yaw_rate):
            # rates of the optical axis' pitch and yaw: about body y and z at θ_p = 0
            pr, tr = pan_tilt_rates_from_mavlink(g.pan, 0.0, msg.pitch_rate, msg.yaw_rate)
            return self.gimbal_cmd.set_rates(t, pr, tr)
        self._reject("pitchyaw")

    def _gimbal_pitchyaw(self, msg, cmd, pitch_deg, yaw_deg, pitch_rate, yaw_rate, t):
        comp = COMP_AUTOPILOT if getattr(msg, "target_component", 0) in (0, 1) else COMP_GIMBAL
        if not self.gimbal_control_allowed(msg):
            return self.ack(msg, cmd, A.MAV_RESULT_DENIED, comp)
        if _finite(pitch_deg, yaw_deg):
            self._set_gimbal_angles(t, *pan_tilt_from_pitch_yaw(math.radians(pitch_deg),
                                                                math.radians(yaw_deg)))
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED, comp)
        if _finite(pitch_rate, yaw_rate):
            self.gimbal_cmd.set_rates(t, 0.0, math.radians(pitch_rate))
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED, comp)
        return self.ack(msg, cmd, A.MAV_RESULT_DENIED, comp)

    # ------------------------------------------------------------------ gimbal manager
    def gimbal_control_allowed(self, msg) -> bool:
        """Gimbal protocol v2: when a primary control is set, only it and the secondary
        may command the gimbal; with none set, anyone may (as before)."""
        if self.gimbal_primary == (0, 0):
            return True
        return (msg.get_srcSystem(), msg.get_srcComponent()) in (self.gimbal_primary,
                                                                  self.gimbal_secondary)

    def _gimbal_manager_command(self, msg, cmd, p, t, q):
        comp = COMP_AUTOPILOT if getattr(msg, "target_component", 0) in (0, 1) else COMP_GIMBAL
        if cmd == A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            if not _finite(*p[:4]) or (_finite(p[6]) and int(p[6]) not in (0, 1, COMP_GIMBAL)):
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED, comp)
            who = (msg.get_srcSystem(), msg.get_srcComponent())

            def pick(cur, s, c):
                s, c = int(s), int(c)
                if s == -1 or c == -1:
                    return cur
                if s == -2 or c == -2:
                    return who
                if s == -3 or c == -3:
                    return (0, 0) if cur == who else cur
                if 0 <= s <= 255 and 0 <= c <= 255:
                    return (s, c)
                return None
            prim = pick(self.gimbal_primary, p[0], p[1])
            sec = pick(self.gimbal_secondary, p[2], p[3])
            if prim is None or sec is None:
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED, comp)
            self.gimbal_primary, self.gimbal_secondary = prim, sec
            self.events.append((t, f"gimbal control: primary {prim}, secondary {sec}"))
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED, comp)
            self.outbox.append((COMP_AUTOPILOT, self.gimbal_manager_status_msg(t)))  # on change
            return
        if not self.gimbal_control_allowed(msg):
            return self.ack(msg, cmd, A.MAV_RESULT_DENIED, comp)
        if cmd == A.MAV_CMD_DO_SET_ROI_LOCATION:
            pt = self._global_to_ned(msg, p[4], p[5], p[6])
            if pt is None:
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED, comp)
            self.roi, self._roi_t = pt, None
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED, comp)
        if cmd == A.MAV_CMD_DO_SET_ROI_NONE:
            self.roi = None
            self.gimbal_cmd.set_rates(t, 0.0, 0.0)  # stop where it is
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED, comp)
        return self.ack(msg, cmd, A.MAV_RESULT_UNSUPPORTED, comp)

    def _roi_step(self, t, q):
        if self.roi is None:
            return
        if self._roi_t is not None and self.gimbal_cmd.t_cmd != self._roi_t:
            self.roi = None  # someone commanded the gimbal since: the ROI is cancelled
            return
        d = q.R.T @ (self.roi - q.x)  # in the body frame F (FRD)
        if float(np.linalg.norm(d)) < 0.5:
            return
        pitch = math.atan2(-d[2], math.hypot(d[0], d[1]))
        yaw = math.atan2(d[1], d[0])
        self._set_gimbal_angles(t, *pan_tilt_from_pitch_yaw(pitch, yaw))
        self._roi_t = self.gimbal_cmd.t_cmd

    def gimbal_manager_status_msg(self, t):
        flags = A.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | A.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        return A.MAVLink_gimbal_manager_status_message(
            int(t * 1000), flags, COMP_GIMBAL, *self.gimbal_primary, *self.gimbal_secondary)


GIMBAL_MANAGER_COMMANDS = (A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, A.MAV_CMD_DO_SET_ROI_LOCATION,
                           A.MAV_CMD_DO_SET_ROI_NONE)
