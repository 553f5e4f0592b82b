"""Flight modes of :class:`.px4.FlightController` beyond hold/take-off/land/offboard:
AUTO.MISSION, AUTO.RTL, POSCTL, DO_REPOSITION, legacy SET_MODE, and the geofence (a
mixin; PX4 behaviours tools rely on, docs/MAVLINK.md).  No I/O."""

from __future__ import annotations

import math

import numpy as np

from vtrack.geometry.so3 import R_to_rpy
from vtrack.wire.mav import PX4, mavlink
from .gimbal_manager import pan_tilt_from_pitch_yaw
from .mission import Guidance, MissionRunner, fence_breached
from .px4_params import COMP_AUTOPILOT, Mode, _finite

A = mavlink  # short alias for constants

__all__ = ["AutoModes"]


class AutoModes:
    """Missions, RTL, POSCTL, reposition, geofence; state set up by
    :meth:`.px4_services.Services._init_px4_extras`."""

    # ------------------------------------------------------------------ modes
    def _mode_entered(self, mode, t, q):
        """Set up the mode just entered (called by set_mode)."""
        self.reposition = None
        self.auto_land = None
        if mode == Mode.POSCTL:
            self.hold_sp = q.x.copy()
            self.hold_yaw = float(R_to_rpy(q.R)[2])
        if mode == Mode.RTL:
            self.rtl = {"phase": "climb"}
        else:
            self.rtl = None
        if mode == Mode.MISSION:
            self._start_runner(q)
        else:
            self.runner, self._mission_takeoff, self._mission_state = None, None, None

    def _start_runner(self, q):
        items = self.mission.lists[A.MAV_MISSION_TYPE_MISSION]
        if self._mission_finished or self.mission.current >= len(items):
            self.mission.current = 0
        self._mission_finished = False
        self.runner = MissionRunner(items, self.home_global, self.params.get("NAV_ACC_RAD"),
                                    start=self.mission.current)
        self._runner_version = self.mission.version
        self._mission_takeoff = None
        self._mission_state = A.MISSION_STATE_ACTIVE
        self.statustext(A.MAV_SEVERITY_INFO, f"Executing mission from item "
                        f"{self.mission.current}")

    def _set_mode_more(self, msg, cmd, want, t, q, on_ground) -> bool:
        """DO_SET_MODE (and SET_MODE) for the modes added here; True if answered."""
        if want == Mode.MISSION:
            if not self.mission.lists[A.MAV_MISSION_TYPE_MISSION]:
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Mission mode denied: no mission")
                self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
                return True
            self.set_mode(Mode.MISSION, t, q)
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
            return True
        if want == Mode.RTL:
            self.set_mode(Mode.RTL, t, q)
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
            return True
        if want == Mode.POSCTL:
            self.set_mode(Mode.POSCTL, t, q)
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
            return True
        return False

    def _on_set_mode(self, msg, t, q, g, on_ground):
        """The legacy SET_MODE message (MAVROS): as DO_SET_MODE, acknowledged as PX4
        does (COMMAND_ACK for MAV_CMD_DO_SET_MODE)."""
        main, sub = PX4.decode(int(msg.custom_mode))
        self._set_mode_cmd(msg, A.MAV_CMD_DO_SET_MODE, [float(msg.base_mode), float(main),
                                                         float(sub), 0, 0, 0, 0], t, q,
                           on_ground)

    def _command_more(self, msg, cmd, p, t, q, g, on_ground) -> bool:
        """Commands of missions, RTL, reposition, gimbal manager, ROI; True if answered."""
        if cmd == A.MAV_CMD_MISSION_START:
            items = self.mission.lists[A.MAV_MISSION_TYPE_MISSION]
            if not items:
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Mission start denied: no mission")
                self.ack(msg, cmd, A.MAV_RESULT_DENIED)
                return True
            first = int(p[0]) if _finite(p[0]) and 0 <= p[0] < len(items) else None
            if first is not None:
                self.mission.current = first
                self._mission_finished = False
            if self.mode == Mode.MISSION:
                self._start_runner(q)
            self.set_mode(Mode.MISSION, t, q)
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
            return True
        if cmd == A.MAV_CMD_DO_SET_MISSION_CURRENT:
            items = self.mission.lists[A.MAV_MISSION_TYPE_MISSION]
            if not _finite(p[0]) or not 0 <= int(p[0]) < max(1, len(items)):
                self.ack(msg, cmd, A.MAV_RESULT_DENIED)
                return True
            self.mission.current = int(p[0]) if items else 0
            self._mission_finished = False
            if self.mode == Mode.MISSION:
                self._start_runner(q)
            self.outbox.append((COMP_AUTOPILOT, self.mission_current_msg()))
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
            return True
        if cmd == A.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
                return True
            self.set_mode(Mode.RTL, t, q)
            self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
            return True
        if cmd == A.MAV_CMD_DO_REPOSITION:
            self._do_reposition(msg, cmd, p, t, q, on_ground)
            return True
        return False

    def _global_to_ned(self, msg, lat, lon, alt, default_frame=A.MAV_FRAME_GLOBAL):
        """lat/lon/alt of a command (COMMAND_INT: degE7 and its frame; COMMAND_LONG:
        degrees, altitude AMSL) → NED, or None if not finite."""
        if msg.get_type() == "COMMAND_INT":
            frame = int(msg.frame)
            lat, lon = float(lat) * 1e-7, float(lon) * 1e-7
        else:
            frame = default_frame
        if not _finite(lat, lon, alt) or abs(lat) > 90 or abs(lon) > 180:
            return None
        n, e = self.home_global.to_local(lat, lon)
        if frame in (A.MAV_FRAME_GLOBAL_RELATIVE_ALT, A.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            d = (self.home[2] if self.home is not None else 0.0) - float(alt)
        else:
            d = -(float(alt) - self.home_global.alt_m)
        return np.array([n, e, d])

    def _do_reposition(self, msg, cmd, p, t, q, on_ground):
        """MAV_CMD_DO_REPOSITION ("Go to location"): PX4 flies there in Hold (AUTO.LOITER)
        and holds; lat/lon NaN keep the present horizontal position, alt NaN the
        present altitude; param4 yaw (deg, NaN = keep), param1 ground speed (< 0 default)."""
        if not self.armed or on_ground:
            self.statustext(A.MAV_SEVERITY_CRITICAL, "Reposition denied: not flying")
            return self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
        lat, lon, alt = p[4], p[5], p[6]
        is_int = msg.get_type() == "COMMAND_INT"
        here_lat_ok = _finite(lat, lon) and not (is_int and lat == 0 and lon == 0)
        tgt = q.x.copy()
        if here_lat_ok or _finite(alt):
            pt = self._global_to_ned(msg, lat if here_lat_ok else 0.0,
                                     lon if here_lat_ok else 0.0,
                                     alt if _finite(alt) else 0.0)
            if pt is None:
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
            if here_lat_ok:
                tgt[:2] = pt[:2]
            if _finite(alt):
                tgt[2] = pt[2]
        if float(np.linalg.norm(tgt - q.x)) > 1e5:
            return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
        yaw = math.radians(p[3]) if _finite(p[3]) else float(R_to_rpy(q.R)[2])
        speed = float(p[0]) if _finite(p[0]) and p[0] > 0 else None
        self.set_mode(Mode.LOITER, t, q)
        self.hold_sp, self.hold_yaw = tgt, yaw
        self.reposition = (tgt, yaw, speed)
        self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)

    # ------------------------------------------------------------------ missions
    def _mission_message(self, msg, t, q, g, on_ground):
        if getattr(msg, "target_component", 0) not in (0, COMP_AUTOPILOT):
            return
        before = self.mission.version
        for m in self.mission.handle(msg, t):
            self.outbox.append((COMP_AUTOPILOT, m))
        if self.mission.version != before and self.mode == Mode.MISSION:
            self._mission_finished = True  # a new mission: start it from its first item
            self._start_runner(q)
        if msg.get_type() == "MISSION_SET_CURRENT" and self.mode == Mode.MISSION:
            self._mission_finished = False
            self._start_runner(q)

    _on_mission_count = _on_mission_item_int = _on_mission_item = _mission_message
    _on_mission_request_list = _on_mission_request_int = _on_mission_request = _mission_message
    _on_mission_clear_all = _on_mission_set_current = _on_mission_ack = _mission_message

    def mission_current_msg(self):
        n = len(self.mission.lists[A.MAV_MISSION_TYPE_MISSION])
        if n == 0:
            state = A.MISSION_STATE_NO_MISSION
        elif self.mode == Mode.MISSION and self._mission_state is not None:
            state = self._mission_state
        elif self._mission_finished:
            state = A.MISSION_STATE_COMPLETE
        else:
            state = A.MISSION_STATE_NOT_STARTED if self.mission.current == 0 else \
                A.MISSION_STATE_PAUSED
        return A.MAVLink_mission_current_message(self.mission.current, n, state, 0)

    def _mission_step(self, t, q, on_ground):
        """Advance the mission; returns nothing, sets self.runner's guidance."""
        if self.runner is None or self.mission.version != self._runner_version:
            self._start_runner(q)
        if not self.armed:
            self._guidance = None
            return
        r = self.runner
        # From the ground, PX4 first climbs to the first item's altitude (at least
        # MIS_TAKEOFF_ALT) unless that item is a NAV_TAKEOFF itself.
        if on_ground and self._mission_takeoff is None and not r.done and \
                r.items[r.seq].command not in (A.MAV_CMD_NAV_TAKEOFF, A.MAV_CMD_NAV_LAND):
            alt = self.params.get("MIS_TAKEOFF_ALT")
            for it in r.items[r.seq:]:
                if it.command in (A.MAV_CMD_NAV_WAYPOINT, A.MAV_CMD_NAV_LOITER_TIME):
                    alt = max(alt, -float(self.home_global.item_position(it, q.x)[2]))
                    break
            base = self.home if self.home is not None else np.zeros(3)
            self._mission_takeoff = np.array([q.x[0], q.x[1], base[2] - alt])
        if self._mission_takeoff is not None:
            if abs(q.x[2] - self._mission_takeoff[2]) > 0.3:
                self._guidance = Guidance(self._mission_takeoff.copy(),
                                          float(R_to_rpy(q.R)[2]))
                return
            self._mission_takeoff = np.array([math.nan] * 3)  # done; never again this run
        g = r.step(t, q.x, on_ground)
        self._guidance = g
        items = r.items
        for seq in g.reached:
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_mission_item_reached_message(seq)))
            it = items[seq]
            if it.command == A.MAV_CMD_DO_SET_ROI_LOCATION:
                self.roi = self.home_global.item_position(it, q.x)
                self._roi_t = None
            elif it.command == A.MAV_CMD_DO_SET_ROI_NONE:
                self.roi = None
        if g.gimbal_pitch_yaw_deg is not None and _finite(*g.gimbal_pitch_yaw_deg):
            self.roi = None
            self._set_gimbal_angles(t, *pan_tilt_from_pitch_yaw(
                math.radians(g.gimbal_pitch_yaw_deg[0]), math.radians(g.gimbal_pitch_yaw_deg[1])))
        self.mission.current = r.seq
        if g.rtl:
            self._mission_finished = True
            self.set_mode(Mode.RTL, t, q, "mission item")
            return
        if g.land and self.auto_land is None and g.target is not None:
            self.auto_land = (float(g.target[0]), float(g.target[1]),
                              g.yaw if g.yaw is not None else float(R_to_rpy(q.R)[2]))
            self.t_touchdown = None
        if g.finished and self._mission_state == A.MISSION_STATE_ACTIVE:
            self._mission_state = A.MISSION_STATE_COMPLETE
            self._mission_finished = True
            if not on_ground:
                self.statustext(A.MAV_SEVERITY_INFO, "Mission finished, loitering", t)
                self.outbox.append((COMP_AUTOPILOT, self.mission_current_msg()))
                self.set_mode(Mode.LOITER, t, q, None)
                if g.target is not None:
                    self.hold_sp = np.array(g.target, dtype=float)
            else:
                self.statustext(A.MAV_SEVERITY_INFO, "Mission finished, landed", t)

    # ------------------------------------------------------------------ auto logic
    def _auto_logic(self, t, q, on_ground):
        """Per step, before the mode logic: the mission protocol's timers, mission
        sequencing, RTL phases, automatic landings, the geofence, ROI pointing."""
        self._q = q
        for m in self.mission.tick(t):
            self.outbox.append((COMP_AUTOPILOT, m))
        self._guidance = None
        if self.mode == Mode.MISSION:
            self._mission_step(t, q, on_ground)
        if self.mode == Mode.RTL:
            self._rtl_step(t, q, on_ground)
        if self.auto_land is not None and self.mode in (Mode.MISSION, Mode.RTL) and self.armed:
            self._touchdown(t, on_ground)
        cur = (self.mission.current, len(self.mission.lists[A.MAV_MISSION_TYPE_MISSION]),
               self._mission_state)
        if cur != self._last_current:
            if self._last_current is not None:
                self.outbox.append((COMP_AUTOPILOT, self.mission_current_msg()))
            self._last_current = cur
        self._fence_check(t, q, on_ground)
        self._roi_step(t, q)

    def _rtl_step(self, t, q, on_ground):
        r = self.rtl
        if r is None:
            r = self.rtl = {"phase": "climb"}
        home = self.home if self.home is not None else np.zeros(3)
        if "z" not in r:
            r["z"] = min(float(q.x[2]), float(home[2]) - self.params.get("RTL_RETURN_ALT"))
            r["xy"] = q.x[:2].copy()
            if on_ground:
                r["phase"] = "land"
                self.auto_land = (float(q.x[0]), float(q.x[1]), float(R_to_rpy(q.R)[2]))
                self.t_touchdown = None
                return
            self.statustext(A.MAV_SEVERITY_INFO, f"RTL: climbing to "
                            f"{float(home[2]) - r['z']:.1f} m, then return", t)
        if r["phase"] == "climb" and abs(q.x[2] - r["z"]) < 0.3:
            r["phase"] = "return"
            self.statustext(A.MAV_SEVERITY_INFO, "RTL: return to home", t)
        if r["phase"] == "return" and math.hypot(q.x[0] - home[0], q.x[1] - home[1]) < 0.5 \
                and math.hypot(*(q.R @ q.v)[:2]) < 0.5:
            r["phase"] = "land"
            self.auto_land = (float(home[0]), float(home[1]), float(R_to_rpy(q.R)[2]))
            self.t_touchdown = None
            self.statustext(A.MAV_SEVERITY_INFO, "RTL: land at home", t)

    def _carrot(self, x, target, speed):
        """A position setpoint towards ``target`` that makes the position loop fly at
        ``speed`` (m/s) horizontally: its velocity demand is kp/kd × the error."""
        tgt = np.array(target, dtype=float)
        if speed is None:
            return tgt
        k = self.gains.kp_xy / self.gains.kd_xy
        e = tgt[:2] - x[:2]
        d = float(np.linalg.norm(e))
        if d * k > speed:
            tgt[:2] = x[:2] + e / d * (speed / k)
        return tgt

    def _auto_target(self, q, yaw_now):
        """(x_sp, v_sp, yaw) for AUTO.MISSION, AUTO.RTL, a reposition; None otherwise."""
        if self.mode not in (Mode.MISSION, Mode.RTL) and self.reposition is None:
            return None
        cruise = self.params.get("MPC_XY_CRUISE")
        if self.auto_land is not None and self.mode in (Mode.MISSION, Mode.RTL):
            x, y, yaw = self.auto_land
            vz = self.params.get("MPC_LAND_SPEED")
            if math.hypot(q.x[0] - x, q.x[1] - y) > 1.0:  # get over the point first
                return self._carrot(q.x, [x, y, q.x[2]], cruise), np.zeros(3), yaw
            return (np.array([x, y, q.x[2] + 0.3 * vz]), np.array([0.0, 0.0, vz]), yaw)
        if self.mode == Mode.RTL and self.rtl is not None and "z" in self.rtl:
            r = self.rtl
            home = self.home if self.home is not None else np.zeros(3)
            if r["phase"] == "climb":
                return np.array([r["xy"][0], r["xy"][1], r["z"]]), np.zeros(3), yaw_now
            return self._carrot(q.x, [home[0], home[1], r["z"]], cruise), np.zeros(3), yaw_now
        if self.mode == Mode.MISSION:
            g = self._guidance
            if g is None or g.target is None or not np.all(np.isfinite(g.target)):
                return None  # hold where it is
            yaw = g.yaw if g.yaw is not None else (self.hold_yaw if self.hold_sp is not None
                                                   else yaw_now)
            self.hold_sp, self.hold_yaw = np.array(g.target, dtype=float), yaw
            return self._carrot(q.x, g.target, g.speed or cruise), np.zeros(3), yaw
        if self.reposition is not None and self.mode == Mode.LOITER:
            tgt, yaw, speed = self.reposition
            return self._carrot(q.x, tgt, speed or self.params.get("MPC_XY_VEL_MAX")), \
                np.zeros(3), yaw
        return None

    # ------------------------------------------------------------------ geofence
    def _fence_check(self, t, q, on_ground):
        fence = self.mission.lists[A.MAV_MISSION_TYPE_FENCE]
        if not self.armed or on_ground or (not fence and self.params.get("GF_MAX_VER_DIST") <= 0):
            self.fence_state = None
            return
        why = fence_breached(fence, self.home_global, q.x, self.params.get("GF_MAX_VER_DIST"))
        if why is None:
            self.fence_state = None
            return
        if self.fence_state is not None:
            return  # acted on already, once per breach
        self.fence_state = why
        act = int(self.params.get("GF_ACTION"))
        what = {0: "", 1: "", 2: ", holding", 3: ", returning", 4: ", landing (no "
                "termination in simulation)", 5: ", landing"}.get(act, "")
        self.statustext(A.MAV_SEVERITY_CRITICAL, f"Geofence breached{what}", t)
        self.events.append((t, f"geofence: {why}"))
        self.reposition = None
        if act == 2:
            self.set_mode(Mode.LOITER, t, q, "geofence")
            self.hold_sp = q.x.copy()
        elif act == 3:
            self.set_mode(Mode.RTL, t, q, "geofence")
        elif act in (4, 5):
            self.set_mode(Mode.LAND, t, q, "geofence")
