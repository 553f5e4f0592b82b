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
(DO_GIMBAL_MANAGER_CONFIGURE, ROI): the PX4 behaviours tools rely on, in the mixins of
:mod:`.px4_auto` (modes, missions, geofence), :mod:`.px4_gimbal` (gimbal manager, ROI) and
:mod:`.px4_services` (parameters, battery, thrust, FTP); parameters and modes are in
:mod:`.px4_params`.

Bad input never changes state: messages for another system are ignored, non-finite or
out-of-range setpoints and commands are refused (COMMAND_ACK or STATUSTEXT) and counted
in ``self.rejected``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vtrack.geometry.so3 import R_to_rpy, vee
from vtrack.wire.mav import PX4, mavlink
from .control import PositionGains, RateController, position_control
from .gimbal_manager import GimbalCommand, R_from_quat
from .px4_auto import AutoModes
from .px4_gimbal import GIMBAL_MANAGER_COMMANDS, GimbalManager
from .px4_params import (COMP_AUTOPILOT, COMP_GIMBAL, PARAM_SPEC, Mode, Params, _finite,
                         scenario_params)
from .px4_services import Services

__all__ = ["Params", "scenario_params", "FlightController", "COMP_AUTOPILOT", "COMP_GIMBAL", "Mode",
           "PARAM_SPEC", "GIMBAL_MANAGER_COMMANDS", "Setpoint"]

A = mavlink  # short alias for constants
_ZERO3 = np.zeros(3)  # disarmed: no rates (shared, never written to)
_ZERO3.flags.writeable = False
_NO_TORQUE = (0.0, 0.0, 0.0)  # disarmed: no torque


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


class FlightController(AutoModes, GimbalManager, Services):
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
            r0, r1, r2 = msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate
            # on the three floats (NumPy's all/isfinite/max on a 3-vector cost more)
            if m & 0b111 or not (math.isfinite(r0) and math.isfinite(r1) and
                                 math.isfinite(r2)):
                return self._reject("rates")
            if max(abs(r0), abs(r1), abs(r2)) > self.params.get("VT_OF_MAX_RATE"):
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

    def _on_timesync(self, msg, t, q, g, on_ground):
        # a request (tc1 = 0) answered as PX4's mavlink_timesync: tc1 = our time in ns,
        # never 0 (at t = 0, paused, a 0 would read as a request and the sync never end)
        if msg.tc1 == 0:
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_timesync_message(
                max(1, int(t * 1e9)), msg.ts1)))

    def _on_ping(self, msg, t, q, g, on_ground):
        if msg.target_system == 0:
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())))

    # ------------------------------------------------------------------ control
    def control(self, t: float, dt: float, q, g, on_ground: bool):
        """One physics step: mode logic, then (u1, τ, θ̇_p, θ̇_t); τ (N·m, F) as 3 floats
        (:meth:`RateController.torque3`)."""
        self._mode_logic(t, q, on_ground)
        pr, tr = self.gimbal_cmd.rates_now(t, g.pan, g.tilt)
        if not self.armed:
            self.thrust_sp, self.rates_sp = 0.0, _ZERO3
            return 0.0, _NO_TORQUE, pr, tr
        p = self.quad
        gains = self.gains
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
            v_I = q.R @ q.v  # only the position loop needs it
            x_sp, v_sp, yaw = self._position_target(q, v_I)
            u1, w_n = position_control(q.x, v_I, q.R, x_sp, v_sp, yaw, p.mass, p.gravity,
                                       p.thrust_max, gains)
            self.thrust_sp = -u1 / p.thrust_max
        self.rates_sp = w_n = np.asarray(w_n, dtype=float)
        n0, n1, n2 = w_n.tolist()
        w0, w1, w2 = q.w.tolist()
        v0, v1, v2 = q.v.tolist()
        tau = self.rate.torque3(n0, n1, n2, w0, w1, w2, v0, v1, v2, dt)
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

    def _touchdown(self, t, on_ground):
        """Landing: note the touchdown, then disarm COM_DISARM_LAND s later (AUTO.LAND, and
        the landings of missions and RTL)."""
        if on_ground:
            if self.t_touchdown is None:
                self.t_touchdown = t
                self.statustext(A.MAV_SEVERITY_INFO, "Landing detected", t)
            elif t - self.t_touchdown >= self.params.get("COM_DISARM_LAND"):
                self._disarm(t, "auto disarm on land")
        else:
            self.t_touchdown = None

    def _mode_logic(self, t, q, on_ground):
        self.landed = on_ground
        self._auto_logic(t, q, on_ground)
        if self.mode == Mode.TAKEOFF and self.takeoff_sp is not None and \
                abs(q.x[2] - self.takeoff_sp[2]) < 0.15:
            self.set_mode(Mode.LOITER, t, q, None)
            self.hold_sp = self.takeoff_sp.copy()
            self.statustext(A.MAV_SEVERITY_INFO, "Takeoff complete, holding")
        if self.mode == Mode.LAND and self.armed:
            self._touchdown(t, on_ground)
        if self.mode == Mode.OFFBOARD:
            last = self._sp_times[-1] if self._sp_times else -math.inf
            if t - last > self.params.get("COM_OF_LOSS_T"):
                # the silence in the event: bench/failsafe_trials.py's hold delay
                self.set_mode(Mode.LOITER, t, q,
                              f"offboard lost, {t - last:.4f} s after the last setpoint")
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
