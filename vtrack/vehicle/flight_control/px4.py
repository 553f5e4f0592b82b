"""A flight controller that looks like PX4 on MAVLink: modes, arming, commands, offboard
rules and failsafes, parameters.  No I/O: :meth:`FlightController.handle` takes a decoded
pymavlink message, :meth:`FlightController.control` runs once per physics step and
returns actuator commands; replies and events go to ``self.outbox`` as
``(component_id, message)`` for the process shell to send.

Modes (PX4's custom_mode layout, docs/DESIGN.md): AUTO.LOITER (hold), AUTO.TAKEOFF (to
MIS_TAKEOFF_ALT, then hold), AUTO.LAND (auto-disarm COM_DISARM_LAND s after touchdown),
OFFBOARD (SET_ATTITUDE_TARGET body rates + thrust, or SET_POSITION_TARGET_LOCAL_NED).
Offboard is accepted as soon as a setpoint arrived within COM_OF_LOSS_T s (PX4's
``offboardCheck.cpp``: ``data_is_recent``); after COM_OF_LOSS_T s without setpoints it
falls back to hold, and after a further VT_OBL_LAND_T s to land; each fallback is
reported in STATUSTEXT.  Also AUTO.MISSION (the mission protocol of
:mod:`.mission`), AUTO.RTL, POSCTL (position hold), DO_REPOSITION, a geofence, a
simulated battery with PX4's low-battery failsafe, and the gimbal manager's control
(DO_GIMBAL_MANAGER_CONFIGURE, ROI): the methods after "PX4 behaviours tools rely on" below.

Bad input never changes state: messages for another system are ignored, non-finite or
out-of-range setpoints and commands are refused (COMMAND_ACK or STATUSTEXT) and counted
in ``self.rejected``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vtrack.config.schema import OFFBOARD_MAX_BODY_RATE_RAD_S
from vtrack.geometry.so3 import R_to_rpy, vee
from vtrack.wire.mav import PX4, mavlink
from .control import PositionGains, RateController, position_control
from .gimbal_manager import (GimbalCommand, R_from_quat, pan_tilt_from_pitch_yaw,
                             pan_tilt_rates_from_mavlink)
from .mission import Geo, Guidance, MissionProtocol, MissionRunner, fence_breached
from ..physics.battery import Battery, BatteryParams, warning_level

__all__ = ["Params", "scenario_params", "FlightController", "COMP_AUTOPILOT", "COMP_GIMBAL", "Mode"]

COMP_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMP_GIMBAL = mavlink.MAV_COMP_ID_GIMBAL  # 154

A = mavlink  # short alias for constants


class Mode:
    LOITER = (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
    TAKEOFF = (PX4.MAIN_AUTO, PX4.AUTO_TAKEOFF)
    LAND = (PX4.MAIN_AUTO, PX4.AUTO_LAND)
    OFFBOARD = (PX4.MAIN_OFFBOARD, 0)
    MISSION = (PX4.MAIN_AUTO, PX4.AUTO_MISSION)
    RTL = (PX4.MAIN_AUTO, PX4.AUTO_RTL)
    POSCTL = (PX4.MAIN_POSCTL, 0)
    NAMES = {LOITER: "AUTO.LOITER", TAKEOFF: "AUTO.TAKEOFF", LAND: "AUTO.LAND",
             OFFBOARD: "OFFBOARD"}
    NAMES.update({MISSION: "AUTO.MISSION", RTL: "AUTO.RTL", POSCTL: "POSCTL"})


# name: (default, min, max, description) — the parameters the controller really uses.
PARAM_SPEC = {
    "MIS_TAKEOFF_ALT": (2.5, 0.5, 100.0, "take-off altitude above home (m)"),
    "COM_OF_LOSS_T": (1.0, 0.1, 60.0, "offboard setpoint timeout before hold (s)"),
    "VT_OBL_LAND_T": (5.0, 0.0, 600.0, "time in offboard-loss hold before landing (s)"),
    "COM_DISARM_LAND": (2.0, 0.0, 20.0, "auto-disarm delay after landing (s)"),
    "MPC_LAND_SPEED": (0.7, 0.1, 3.0, "landing descent speed (m/s)"),
    "MPC_XY_VEL_MAX": (5.0, 0.5, 20.0, "horizontal speed limit (m/s)"),
    "MPC_Z_VEL_MAX_UP": (2.0, 0.2, 8.0, "climb speed limit (m/s)"),
    "MPC_TILTMAX_AIR": (35.0, 5.0, 60.0, "tilt limit in position modes (deg)"),
    "VT_RATE_K_ETA": (100.0, 1.0, 1000.0, "rate loop gain k_eta of (58) (N·m·s/rad)"),
    "VT_RATE_ZETA2_V": (0.1, 0.0, 10.0, "zeta2 velocity gain of (76)"),
    "VT_RATE_ZETA2_W": (0.1, 0.0, 10.0, "zeta2 rate gain of (76)"),
    "VT_RATE_EPS2": (0.1, 1e-3, 100.0, "epsilon2 of (58)"),
    "VT_RATE_SP_CUTOFF": (30.0, 0.0, 500.0, "rate loop: cutoff of the setpoint's reference "
                          "filter, whose derivative is the feed-forward of (58) (Hz; 0 = no "
                          "filter and no feed-forward)"),
    "VT_OF_MAX_RATE": (OFFBOARD_MAX_BODY_RATE_RAD_S, 0.1, 20.0,
                       "largest accepted offboard body rate (rad/s)"),
    "SIM_CAM_FAIL": (0.0, 0.0, 2.0, "camera fault injection: 0 none, 1 no frames, 2 corrupt "
                     "JPEG (as PX4 SITL's SIM_* parameters)"),
}


class Params:
    """Parameter store with PX4-style names, ranges checked on set."""

    def __init__(self, overrides: dict | None = None):
        """``overrides``: {name: value}, e.g. :func:`scenario_params` then ``--param``."""
        self.values = {k: float(v[0]) for k, v in PARAM_SPEC.items()}
        for k, v in (overrides or {}).items():
            if not self.set(k, v):
                raise ValueError(f"parameter {k}: unknown or out of range: {v}")

    def names(self):
        return list(self.values)

    def get(self, name):
        return self.values[name]

    def set(self, name, value) -> bool:
        if name not in PARAM_SPEC or not math.isfinite(float(value)):
            return False
        _, lo, hi, _ = PARAM_SPEC[name]
        if not lo <= float(value) <= hi:
            return False
        self.values[name] = float(value)
        return True


def scenario_params(sc) -> dict:
    """The rate loop's parameters from a scenario's ``[controller]``: the k_η, ε2 and ζ2
    gains of (58), (76) that the model rung flies, so the SITL vehicle's rate loop runs the
    scenario's law (track-circle: k_η = 20) unless a ``--param`` says otherwise."""
    c = sc.controller
    return {"VT_RATE_K_ETA": float(c.k_eta), "VT_RATE_EPS2": float(c.eps2),
            "VT_RATE_ZETA2_V": float(c.zeta2_v_gain), "VT_RATE_ZETA2_W": float(c.zeta2_w_gain)}


@dataclass
class Setpoint:
    kind: str  # "rates" | "attitude" | "position"
    t: float
    rates: np.ndarray | None = None  # body FRD rad/s
    q: np.ndarray | None = None  # attitude target (w, x, y, z), I ← F
    thrust: float = 0.0  # 0..1
    pos: np.ndarray | None = None  # NED (m) or None
    vel: np.ndarray | None = None  # NED (m/s) or None
    yaw: float | None = None


def _finite(*vals) -> bool:
    return all(math.isfinite(float(v)) for v in vals)


class FlightController:
    def __init__(self, sysid: int, quad, gimbal_params, params: Params | None = None,
                 home_z: float = 0.0):
        self.sysid = sysid
        self.quad = quad  # QuadParams
        self.gp = gimbal_params
        self.params = params or Params()
        self.home = None  # set by the shell: (x, y, z) NED of home
        self.home_z = home_z
        self.armed = False
        self.mode = Mode.LOITER
        self.landed = True
        self.outbox: list = []
        self.rejected = 0  # refused or ignored messages
        self.foreign = 0  # messages for another system
        self.hold_sp = None  # position held in LOITER
        self.takeoff_sp = None
        self.land_xy = None
        self.t_touchdown = None
        self.setpoint: Setpoint | None = None
        self._sp_times: deque = deque()
        self._stream_start = None
        self.failsafe = None  # None | ("hold", t_since)
        self.gimbal_cmd = GimbalCommand()
        self.rate = RateController(quad.inertia)
        self.att_sp = np.zeros(4)  # ATTITUDE_TARGET report: (w, x, y, z)
        self.rates_sp = np.zeros(3)
        self.thrust_sp = 0.0
        self.events: list = []  # (t, text) of failsafes and mode changes, for logs
        self._apply_rate_params()
        self._init_px4_extras()

    # ------------------------------------------------------------------ helpers
    def _apply_rate_params(self):
        """Push parameter values into the loops (at start and after every PARAM_SET)."""
        P = self.params
        self.gains = PositionGains(max_tilt=math.radians(P.get("MPC_TILTMAX_AIR")),
                                   max_speed_xy=P.get("MPC_XY_VEL_MAX"),
                                   max_speed_z=P.get("MPC_Z_VEL_MAX_UP"))
        self.rate.k_eta = P.get("VT_RATE_K_ETA")
        self.rate.gv, self.rate.gw = P.get("VT_RATE_ZETA2_V"), P.get("VT_RATE_ZETA2_W")
        self.rate.eps2 = P.get("VT_RATE_EPS2")
        fc = P.get("VT_RATE_SP_CUTOFF")
        self.rate.ref_tau = 1.0 / (2.0 * math.pi * fc) if fc > 0 else 0.0

    def statustext(self, severity: int, text: str, t: float | None = None):
        self.outbox.append((COMP_AUTOPILOT, A.MAVLink_statustext_message(
            severity, text[:50].encode(), 0, 0)))
        if t is not None:
            self.events.append((t, text))

    def ack(self, msg, command: int, result: int, compid: int = COMP_AUTOPILOT):
        self.outbox.append((compid, A.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())))
        if result not in (A.MAV_RESULT_ACCEPTED, A.MAV_RESULT_IN_PROGRESS):
            self.rejected += 1

    def mode_name(self) -> str:
        return Mode.NAMES.get(self.mode, str(self.mode))

    def set_mode(self, mode, t, q, reason: str | None = None):
        """Change mode.  ``reason`` names a failsafe; a mode asked for by a user (reason
        None) cancels any pending failsafe, even when it is the mode already active."""
        if reason is None:
            self.failsafe = None
        if mode == self.mode:
            return
        self.mode = mode
        if mode == Mode.LOITER:
            self.hold_sp = q.x.copy()
            self.hold_yaw = float(R_to_rpy(q.R)[2])
        if mode == Mode.LAND:
            self.land_xy = q.x[:2].copy()
            self.land_yaw = float(R_to_rpy(q.R)[2])
            self.t_touchdown = None
        self.rate.reset()
        self._mode_entered(mode, t, q)
        self.events.append((t, f"mode {self.mode_name()}" + (f" ({reason})" if reason else "")))

    def offboard_stream_ok(self, t) -> bool:
        """A setpoint arrived within COM_OF_LOSS_T s: PX4's rule for the switch
        (``offboardCheck.cpp``, ``data_is_recent``); no minimum rate or duration."""
        return bool(self._sp_times) and t - self._sp_times[-1] <= \
            self.params.get("COM_OF_LOSS_T")

    # ------------------------------------------------------------------ input
    def handle(self, msg, t: float, q, g, on_ground: bool):
        """Process one decoded message received at sim time ``t``."""
        tsys = getattr(msg, "target_system", None)
        if tsys not in (None, 0, self.sysid):
            self.foreign += 1
            return
        name = msg.get_type()
        h = getattr(self, "_on_" + name.lower(), None)
        if h is not None:
            h(msg, t, q, g, on_ground)

    def _on_command_long(self, msg, t, q, g, on_ground):
        self._command(msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                         msg.param5, msg.param6, msg.param7], t, q, g, on_ground)

    def _on_command_int(self, msg, t, q, g, on_ground):
        self._command(msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                         msg.x, msg.y, msg.z], t, q, g, on_ground)

    def _command(self, msg, cmd, p, t, q, g, on_ground):
        tcomp = getattr(msg, "target_component", 0)
        if cmd == A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            return self._gimbal_pitchyaw(msg, cmd, p[0], p[1], p[2], p[3], t)
        if cmd in GIMBAL_MANAGER_COMMANDS and tcomp in (0, COMP_AUTOPILOT, COMP_GIMBAL):
            return self._gimbal_manager_command(msg, cmd, p, t, q)
        if tcomp not in (0, COMP_AUTOPILOT):
            if tcomp == COMP_GIMBAL and cmd == A.MAV_CMD_REQUEST_MESSAGE:
                return self._request_message(msg, cmd, p, compid=COMP_GIMBAL)
            return  # for another component: not ours to answer
        if cmd == A.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(msg, cmd, p, t, q, on_ground)
        if cmd == A.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(msg, cmd, p, t, q)
        if cmd == A.MAV_CMD_NAV_LAND:
            if not self.armed:
                return self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
            self.set_mode(Mode.LAND, t, q)
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if cmd in (A.MAV_CMD_NAV_LOITER_UNLIM,):
            self.set_mode(Mode.LOITER, t, q)
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if cmd == A.MAV_CMD_DO_SET_MODE:
            return self._set_mode_cmd(msg, cmd, p, t, q, on_ground)
        if cmd == A.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self.on_set_interval(int(p[0]), p[1]) if _finite(p[0], p[1]) else False
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED if ok else A.MAV_RESULT_DENIED)
        if cmd == A.MAV_CMD_GET_MESSAGE_INTERVAL:
            iv = self.get_interval(int(p[0])) if _finite(p[0]) else None
            if iv is None:
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_message_interval_message(int(p[0]), iv)))
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if cmd == A.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(msg, cmd, p)
        if cmd == A.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.request_once(A.MAVLINK_MSG_ID_AUTOPILOT_VERSION, COMP_AUTOPILOT)
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if self._command_more(msg, cmd, p, t, q, g, on_ground):
            return
        return self.ack(msg, cmd, A.MAV_RESULT_UNSUPPORTED)

    # hooks wired by the shell's telemetry scheduler
    def on_set_interval(self, msg_id, interval_us) -> bool:
        return False

    def get_interval(self, msg_id):
        return None

    def request_once(self, msg_id, compid) -> bool:
        return False

    def _request_message(self, msg, cmd, p, compid=COMP_AUTOPILOT):
        if not _finite(p[0]):
            return self.ack(msg, cmd, A.MAV_RESULT_DENIED, compid)
        ok = self.request_once(int(p[0]), compid)
        self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED if ok else A.MAV_RESULT_UNSUPPORTED, compid)

    def _arm_disarm(self, msg, cmd, p, t, q, on_ground):
        if not _finite(p[0]):
            return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
        force = int(p[1]) == 21196 if _finite(p[1]) else False
        if p[0] == 1.0:
            reason = self.prearm_failure(t, q, on_ground)
            if reason and not force:
                self.statustext(A.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}")
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
            if not self.armed:
                self.armed = True
                self.rate.reset()
                if self.mode == Mode.LOITER:
                    self.hold_sp = q.x.copy()
                    self.hold_yaw = float(R_to_rpy(q.R)[2])
                self.events.append((t, "armed"))
                self.statustext(A.MAV_SEVERITY_INFO, "Armed by external command")
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if p[0] == 0.0:
            if self.armed and not on_ground and not force:
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
            self._disarm(t, "external command")
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        return self.ack(msg, cmd, A.MAV_RESULT_DENIED)

    def _disarm(self, t, why):
        if self.armed:
            self.armed = False
            self.events.append((t, f"disarmed ({why})"))
            self.statustext(A.MAV_SEVERITY_INFO, f"Disarmed by {why}")

    def prearm_failure(self, t, q, on_ground) -> str | None:
        """The first failing pre-arm check, or None."""
        tilt = math.acos(max(-1.0, min(1.0, q.R[2, 2])))
        if on_ground and tilt > math.radians(30):
            return "vehicle tilted more than 30 deg"
        if self.mode == Mode.OFFBOARD and not self.offboard_stream_ok(t):
            return "no offboard setpoints"
        if self.mode == Mode.LAND and on_ground:
            return "in LAND mode"
        return None

    def _takeoff(self, msg, cmd, p, t, q):
        if not self.armed:
            self.statustext(A.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
        alt = self.params.get("MIS_TAKEOFF_ALT")
        if _finite(p[6]):  # param7: altitude AMSL; home altitude is self.home_amsl
            rel = float(p[6]) - getattr(self, "home_amsl", 0.0)
            if rel > 10000.0:
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Takeoff denied: altitude out of range")
                return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
            if rel < alt:  # PX4 (navigator takeoff.cpp): raised to the minimum, accepted
                if rel < alt - 0.1:
                    self.statustext(A.MAV_SEVERITY_CRITICAL,
                                    f"Using minimum takeoff altitude: {alt:.2f} m", t)
                rel = alt
            alt = rel
        base = self.home if self.home is not None else np.zeros(3)
        self.takeoff_sp = np.array([q.x[0], q.x[1], base[2] - alt])
        self.takeoff_yaw = float(R_to_rpy(q.R)[2])
        self.set_mode(Mode.TAKEOFF, t, q)
        self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)

    def _set_mode_cmd(self, msg, cmd, p, t, q, on_ground):
        if not _finite(p[0], p[1], p[2]) or not int(p[0]) & A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self.ack(msg, cmd, A.MAV_RESULT_DENIED)
        want = (int(p[1]), int(p[2]) if int(p[1]) == PX4.MAIN_AUTO else 0)
        if want == Mode.OFFBOARD:
            if not self.offboard_stream_ok(t):
                self.statustext(A.MAV_SEVERITY_CRITICAL,
                                "Switching to OFFBOARD denied: no setpoint stream")
                return self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
            self.set_mode(Mode.OFFBOARD, t, q)
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if want == Mode.TAKEOFF:
            return self._takeoff(msg, cmd, [math.nan] * 7, t, q)
        if want == Mode.LAND:
            if not self.armed:
                return self.ack(msg, cmd, A.MAV_RESULT_TEMPORARILY_REJECTED)
            self.set_mode(Mode.LAND, t, q)
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if want == Mode.LOITER:
            self.set_mode(Mode.LOITER, t, q)
            return self.ack(msg, cmd, A.MAV_RESULT_ACCEPTED)
        if self._set_mode_more(msg, cmd, want, t, q, on_ground):
            return
        self.statustext(A.MAV_SEVERITY_WARNING, "Mode not supported by this vehicle")
        return self.ack(msg, cmd, A.MAV_RESULT_UNSUPPORTED)

    def _note_setpoint(self, sp: Setpoint, t):
        if not self._sp_times or t - self._sp_times[-1] > 0.5:
            self._stream_start = t  # (re)start of a stream: gaps over 0.5 s break it
        self._sp_times.append(t)
        while self._sp_times and t - self._sp_times[0] > 1.5:
            self._sp_times.popleft()
        self.setpoint = sp

    def _reject(self, what):
        self.rejected += 1

    def _on_set_attitude_target(self, msg, t, q, g, on_ground):
        m = msg.type_mask
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
        if m & A.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            # thrust not given: keep the last setpoint's, else hover (never "0 thrust")
            prev = self.setpoint if self.setpoint is not None and \
                self.setpoint.kind in ("rates", "attitude") else None
            thrust = prev.thrust if prev is not None else \
                self.thrust_linear(self.params.get("MPC_THR_HOVER"))
        else:
            if not _finite(msg.thrust) or not 0.0 <= msg.thrust <= 1.0:
                return self._reject("thrust")
            thrust = self.thrust_linear(msg.thrust)
        if m & A.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            if m & 0b111 or not np.all(np.isfinite(rates)):
                return self._reject("rates")
            if np.max(np.abs(rates)) > self.params.get("VT_OF_MAX_RATE"):
                return self._reject("rates out of range")
            self._note_setpoint(Setpoint("rates", t, rates=rates, thrust=thrust), t)
        else:
            qd = np.array(msg.q, dtype=float)
            if not np.all(np.isfinite(qd)) or abs(np.linalg.norm(qd) - 1.0) > 0.05:
                return self._reject("quaternion")
            self._note_setpoint(Setpoint("attitude", t, q=qd / np.linalg.norm(qd),
                                         thrust=thrust), t)

    def _on_set_position_target_local_ned(self, msg, t, q, g, on_ground):
        if msg.coordinate_frame != A.MAV_FRAME_LOCAL_NED:
            return self._reject("frame")
        m = msg.type_mask
        pos = None if m & 0b111 else np.array([msg.x, msg.y, msg.z])
        vel = None if m & 0b111000 else np.array([msg.vx, msg.vy, msg.vz])
        yaw = None if m & A.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(msg.yaw)
        if pos is None and vel is None:
            return self._reject("neither position nor velocity")
        for v in (pos, vel):
            if v is not None and (not np.all(np.isfinite(v)) or np.max(np.abs(v)) > 1e4):
                return self._reject("non-finite or huge setpoint")
        if yaw is not None and not math.isfinite(yaw):
            return self._reject("yaw")
        self._note_setpoint(Setpoint("position", t, pos=pos, vel=vel, yaw=yaw), t)

    # gimbal manager (gimbal protocol v2)
    def _on_gimbal_manager_set_attitude(self, msg, t, q, g, on_ground):
        if not self.gimbal_control_allowed(msg):
            return self._reject("gimbal: another client has control")
        wx, wy, wz = msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z
        qq = np.array(msg.q, dtype=float)
        if np.all(np.isfinite(qq)) and abs(np.linalg.norm(qq) - 1) < 0.05:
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

    # parameters
    def _param_value(self, name):
        names = self.params.names()
        return A.MAVLink_param_value_message(name.encode(), self.params.get(name),
                                             A.MAV_PARAM_TYPE_REAL32, len(names),
                                             names.index(name))

    def _on_param_request_list(self, msg, t, q, g, on_ground):
        for n in self.params.names():
            self.outbox.append((COMP_AUTOPILOT, self._param_value(n)))

    def _on_param_request_read(self, msg, t, q, g, on_ground):
        names = self.params.names()
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.outbox.append((COMP_AUTOPILOT, self._param_value(names[msg.param_index])))
            return
        if name in names:
            self.outbox.append((COMP_AUTOPILOT, self._param_value(name)))

    def _on_param_set(self, msg, t, q, g, on_ground):
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if name not in self.params.values:
            self.statustext(A.MAV_SEVERITY_WARNING, f"Unknown parameter {name[:30]}")
            return self._reject("param")
        if not self.params.set(name, msg.param_value):
            self.statustext(A.MAV_SEVERITY_WARNING, f"{name}: value out of range")
            self._reject("param range")
        self._apply_rate_params()
        self._params_changed(name)
        self.outbox.append((COMP_AUTOPILOT, self._param_value(name)))  # echo (also on refusal)

    def _on_timesync(self, msg, t, q, g, on_ground):
        if msg.tc1 == 0:
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_timesync_message(int(t * 1e9),
                                                                          msg.ts1)))

    def _on_ping(self, msg, t, q, g, on_ground):
        if msg.target_system == 0:
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())))

    # ------------------------------------------------------------------ control
    def control(self, t: float, dt: float, q, g, on_ground: bool):
        """One physics step: mode logic, then (u1, τ, θ̇_p, θ̇_t)."""
        self._mode_logic(t, q, on_ground)
        pr, tr = self.gimbal_cmd.rates_now(t, g.pan, g.tilt)
        if not self.armed:
            self.thrust_sp, self.rates_sp = 0.0, np.zeros(3)
            return 0.0, np.zeros(3), pr, tr
        p = self.quad
        gains = self.gains
        v_I = q.R @ q.v
        sp = self.setpoint
        if self.mode == Mode.OFFBOARD and sp is not None and sp.kind in ("rates", "attitude"):
            u1 = -sp.thrust * p.thrust_max
            if sp.kind == "rates":
                w_n = sp.rates
            else:
                R_d = R_from_quat(sp.q)
                w_n = np.clip(-6.0 * 0.5 * vee(R_d.T @ q.R - q.R.T @ R_d), -3.0, 3.0)
            self.thrust_sp = sp.thrust
        else:
            x_sp, v_sp, yaw = self._position_target(q, v_I)
            u1, w_n = position_control(q.x, v_I, q.R, x_sp, v_sp, yaw, p.mass, p.gravity,
                                       p.thrust_max, gains)
            self.thrust_sp = -u1 / p.thrust_max
        self.rates_sp = np.asarray(w_n, dtype=float)
        tau = self.rate.torque(w_n, q.w, q.v, dt)
        return u1, tau, pr, tr

    def _position_target(self, q, v_I):
        yaw_now = float(R_to_rpy(q.R)[2])
        auto = self._auto_target(q, yaw_now)
        if auto is not None:
            return auto
        if self.mode == Mode.TAKEOFF and self.takeoff_sp is not None:
            return self.takeoff_sp, np.zeros(3), self.takeoff_yaw
        if self.mode == Mode.LAND and self.land_xy is not None:
            vz = self.params.get("MPC_LAND_SPEED")
            return (np.array([self.land_xy[0], self.land_xy[1], q.x[2] + 0.3 * vz]),
                    np.array([0.0, 0.0, vz]), self.land_yaw)
        if self.mode == Mode.OFFBOARD and self.setpoint is not None and \
                self.setpoint.kind == "position":
            sp = self.setpoint
            pos = sp.pos if sp.pos is not None else q.x + 0.0
            vel = sp.vel if sp.vel is not None else np.zeros(3)
            vmax = self.params.get("MPC_XY_VEL_MAX")  # PX4 clamps the feed-forward too
            hn = math.hypot(vel[0], vel[1])
            if hn > vmax:
                vel = np.array([vel[0] * vmax / hn, vel[1] * vmax / hn, vel[2]])
            if sp.pos is None:  # velocity only: track it, no position error
                pos = q.x + 0.0
            return pos, vel, sp.yaw if sp.yaw is not None else yaw_now
        if self.hold_sp is None:
            self.hold_sp, self.hold_yaw = q.x.copy(), yaw_now
        return self.hold_sp, np.zeros(3), self.hold_yaw

    def _mode_logic(self, t, q, on_ground):
        self.landed = on_ground
        self._auto_logic(t, q, on_ground)
        if self.mode == Mode.TAKEOFF and self.takeoff_sp is not None and \
                abs(q.x[2] - self.takeoff_sp[2]) < 0.15:
            self.set_mode(Mode.LOITER, t, q, None)
            self.hold_sp = self.takeoff_sp.copy()
            self.statustext(A.MAV_SEVERITY_INFO, "Takeoff complete, holding")
        if self.mode == Mode.LAND and self.armed:
            if on_ground:
                if self.t_touchdown is None:
                    self.t_touchdown = t
                    self.statustext(A.MAV_SEVERITY_INFO, "Landing detected", t)
                elif t - self.t_touchdown >= self.params.get("COM_DISARM_LAND"):
                    self._disarm(t, "auto disarm on land")
            else:
                self.t_touchdown = None
        if self.mode == Mode.OFFBOARD:
            last = self._sp_times[-1] if self._sp_times else -math.inf
            if t - last > self.params.get("COM_OF_LOSS_T"):
                self.set_mode(Mode.LOITER, t, q, "offboard lost")
                self.failsafe = ("hold", t)
                self.statustext(A.MAV_SEVERITY_CRITICAL,
                                "Failsafe: offboard lost, holding position", t)
        elif self.failsafe is not None and self.mode == Mode.LOITER:
            if t - self.failsafe[1] > self.params.get("VT_OBL_LAND_T"):
                self.failsafe = None
                self.set_mode(Mode.LAND, t, q, "offboard lost")
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Failsafe: offboard still lost, "
                                "landing", t)
        elif self.failsafe is not None:
            self.failsafe = None

    # ================================ PX4 behaviours tools rely on (docs/MAVLINK.md)
    # PX4 behaviours standard tools rely on (docs/MAVLINK.md, "Compatibility with PX4"):
    # battery, thrust convention, missions, AUTO.RTL, POSCTL, DO_REPOSITION, geofence,
    # legacy SET_MODE, gimbal manager control and ROI.
    def _init_px4_extras(self):
        self.home_global = Geo(47.397742, 8.545594, 488.0)  # the shell sets the real one
        self.mission = MissionProtocol(self.sysid)
        self.runner: MissionRunner | None = None
        self._runner_version = -1
        self._mission_takeoff = None  # NED target of the climb before a mission from ground
        self._mission_finished = False
        self._mission_state = None  # MISSION_STATE while in AUTO.MISSION
        self._last_current = None
        self.rtl = None  # {"phase": "climb" | "return" | "land", "z": cruise z}
        self.auto_land = None  # (x, y, yaw) of a landing run by MISSION or RTL
        self.reposition = None  # (target NED, yaw) while in Hold after DO_REPOSITION
        self.fence_state = None  # reason of the breach in progress, or None
        self.gimbal_primary = (0, 0)  # (sysid, compid) in control, protocol v2
        self.gimbal_secondary = (0, 0)
        self.roi = None  # NED point the gimbal points at (DO_SET_ROI_LOCATION)
        self._roi_t = None
        self.battery = Battery(self._battery_params())
        self.battery_level = 0  # 0 ok, 1 low, 2 critical, 3 emergency
        self._q = None  # the state at the last control step (for failsafes between steps)
        self._guidance = None
        if self.params.get("MPC_THR_HOVER") == 0.0:  # not set: this airframe's hover thrust
            self.params.values["MPC_THR_HOVER"] = round(
                self.quad.mass * self.quad.gravity / self.quad.thrust_max, 4)

    def _battery_params(self) -> BatteryParams:
        P = self.params
        return BatteryParams(n_cells=int(P.get("BAT1_N_CELLS")),
                             capacity_mah=P.get("BAT1_CAPACITY"),
                             v_charged=P.get("BAT1_V_CHARGED"), v_empty=P.get("BAT1_V_EMPTY"),
                             r_internal=P.get("BAT1_R_INTERNAL"))

    def _params_changed(self, name):
        if name.startswith("BAT1_"):
            rem = self.battery.remaining
            self.battery = Battery(self._battery_params(), remaining=rem)

    # ------------------------------------------------------------------ thrust
    def thrust_linear(self, thrust: float) -> float:
        """A SET_ATTITUDE_TARGET thrust (0..1) as the fraction of thrust_max it applies.
        The map is piecewise linear through (0, 0), (MPC_THR_HOVER, m g), (1, thrust_max):
        with the default MPC_THR_HOVER (this airframe's m g / thrust_max) it is the
        identity, the linear 0..thrust_max map vtrack's companion writes against; set
        MPC_THR_HOVER=0.5 and a thrust of 0.5 hovers."""
        h = self.params.get("MPC_THR_HOVER")
        lin_h = self.quad.mass * self.quad.gravity / self.quad.thrust_max
        t = float(thrust)
        if t <= h:
            return t / h * lin_h
        return lin_h + (t - h) / (1.0 - h) * (1.0 - lin_h)

    # ------------------------------------------------------------------ battery
    def battery_update(self, dt: float, u1_applied: float, on_ground: bool, t: float):
        """Called by the shell after each physics step with the thrust the physics
        applied (u1 ≤ 0 lifts): drains the battery, warns and fails safe as PX4."""
        self.battery.step(dt, -float(u1_applied), self.armed)
        P = self.params
        lvl = warning_level(self.battery.remaining, P.get("BAT_LOW_THR"),
                            P.get("BAT_CRIT_THR"), P.get("BAT_EMERGEN_THR"))
        if lvl <= self.battery_level:
            return
        self.battery_level = lvl
        pct = int(round(self.battery.remaining * 100))
        act = int(P.get("COM_LOW_BAT_ACT"))
        if lvl == 1:
            self.statustext(A.MAV_SEVERITY_WARNING, f"Low battery level! ({pct}% remaining)", t)
            return
        if lvl == 2:
            self.statustext(A.MAV_SEVERITY_CRITICAL, f"Critical battery level! ({pct}%)", t)
            if not self.armed or on_ground:
                return
            if act == 2:
                self.set_mode(Mode.LAND, t, self._q, "battery critical")
                self.statustext(A.MAV_SEVERITY_CRITICAL, "Failsafe: battery critical, landing", t)
            elif act == 3:
                self.set_mode(Mode.RTL, t, self._q, "battery critical")
                self.statustext(A.MAV_SEVERITY_CRITICAL,
                                "Failsafe: battery critical, returning", t)
            return
        self.statustext(A.MAV_SEVERITY_EMERGENCY, f"Emergency battery level! ({pct}%)", t)
        if self.armed and not on_ground and act in (2, 3) and self.mode != Mode.LAND:
            self.set_mode(Mode.LAND, t, self._q, "battery emergency")
            self.statustext(A.MAV_SEVERITY_EMERGENCY, "Failsafe: battery emergency, landing", t)

    def battery_charge_state(self) -> int:
        return (A.MAV_BATTERY_CHARGE_STATE_OK, A.MAV_BATTERY_CHARGE_STATE_LOW,
                A.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                A.MAV_BATTERY_CHARGE_STATE_EMERGENCY)[self.battery_level]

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
            if on_ground:
                if self.t_touchdown is None:
                    self.t_touchdown = t
                    self.statustext(A.MAV_SEVERITY_INFO, "Landing detected", t)
                elif t - self.t_touchdown >= self.params.get("COM_DISARM_LAND"):
                    self._disarm(t, "auto disarm on land")
            else:
                self.t_touchdown = None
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

    # ------------------------------------------------------------------ MAVLink FTP
    def _on_file_transfer_protocol(self, msg, t, q, g, on_ground):
        """No file system here: every MAVLink FTP request is answered at once (ACK for
        the session resets, NAK FileNotFound for opens, NAK UnknownCommand otherwise), so a
        client (MAVProxy's parameter download over FTP, QGroundControl's component
        metadata) falls back without waiting for its timeouts."""
        if getattr(msg, "target_component", 0) not in (0, COMP_AUTOPILOT):
            return
        pl = bytes(msg.payload)
        if len(pl) < 12:
            return self._reject("ftp: short payload")
        seq = (pl[0] | pl[1] << 8) + 1
        session, opcode = pl[2], pl[3]
        if opcode in (1, 2):  # TerminateSession, ResetSessions
            reply, data = 128, b""  # ACK
        elif opcode in (3, 4, 6, 11, 14):  # ListDirectory, OpenFileRO/WO, CreateFile, ...
            reply, data = 129, bytes([10])  # NAK FileNotFound
        else:
            reply, data = 129, bytes([7])  # NAK UnknownCommand
        out = bytes([seq & 0xFF, (seq >> 8) & 0xFF, session, reply, len(data), opcode, 0, 0,
                     0, 0, 0, 0]) + data
        self.outbox.append((COMP_AUTOPILOT, A.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(out.ljust(251, b"\x00")))))

    def gimbal_manager_status_msg(self, t):
        flags = A.GIMBAL_MANAGER_FLAGS_ROLL_LOCK | A.GIMBAL_MANAGER_FLAGS_PITCH_LOCK
        return A.MAVLink_gimbal_manager_status_message(
            int(t * 1000), flags, COMP_GIMBAL, *self.gimbal_primary, *self.gimbal_secondary)


GIMBAL_MANAGER_COMMANDS = (A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, A.MAV_CMD_DO_SET_ROI_LOCATION,
                           A.MAV_CMD_DO_SET_ROI_NONE)

# Parameters of missions, RTL, geofence, battery, thrust (PX4's names and defaults unless noted).
PARAM_SPEC.update({
    "MPC_THR_HOVER": (0.0, 0.05, 0.95, "offboard thrust that hovers; default this airframe's "
                      "m g / thrust_max (the linear map)"),
    "MPC_XY_CRUISE": (5.0, 0.5, 20.0, "horizontal speed in missions, RTL (m/s)"),
    "NAV_ACC_RAD": (2.0, 0.05, 200.0, "waypoint acceptance radius (m)"),
    "RTL_RETURN_ALT": (60.0, 0.0, 500.0, "RTL: climb to this altitude above home (m)"),
    "GF_ACTION": (2.0, 0.0, 5.0, "geofence breach: 0 none, 1 warning, 2 hold, 3 return, "
                  "4 terminate (lands here), 5 land"),
    "GF_MAX_VER_DIST": (0.0, 0.0, 10000.0, "geofence ceiling above home (m), 0 = none"),
    "BAT1_N_CELLS": (3.0, 1.0, 14.0, "battery cells in series"),
    "BAT1_CAPACITY": (1500.0, 1.0, 100000.0, "battery capacity (mAh)"),
    "BAT1_V_CHARGED": (4.05, 3.0, 5.0, "cell voltage when full (V)"),
    "BAT1_V_EMPTY": (3.5, 2.5, 4.0, "cell voltage when empty (V)"),
    "BAT1_R_INTERNAL": (0.03, 0.0, 0.5, "pack internal resistance (ohm)"),
    "BAT_LOW_THR": (0.15, 0.12, 0.5, "low battery warning, fraction remaining"),
    "BAT_CRIT_THR": (0.07, 0.05, 0.5, "critical battery, fraction remaining"),
    "BAT_EMERGEN_THR": (0.05, 0.03, 0.5, "emergency battery, fraction remaining"),
    "COM_LOW_BAT_ACT": (0.0, 0.0, 3.0, "low battery action: 0 warning, 2 land at critical, "
                        "3 return at critical and land at emergency"),
})
