"""Parameter protocol, battery, thrust convention and MAVLink FTP refusal of
:class:`.px4.FlightController` (a mixin; PX4 behaviours tools rely on, docs/MAVLINK.md).
No I/O."""

from __future__ import annotations

from vtrack.wire.mav import mavlink
from .mission import Geo, MissionProtocol, MissionRunner
from .px4_params import COMP_AUTOPILOT, Mode
from ..physics.battery import Battery, BatteryParams, warning_level

A = mavlink  # short alias for constants

__all__ = ["Services"]


class Services:
    # ------------------------------------------------------------------ parameters
    def _param_value(self, name):
        names = self.params.names()
        return A.MAVLink_param_value_message(name.encode(), self.params.get(name),
                                             A.MAV_PARAM_TYPE_REAL32, len(names),
                                             names.index(name))

    def _on_param_request_list(self, msg, t, q, g, on_ground):
        """The whole list, once: a request while the previous list is still queued to go
        out is answered by that list (PX4 restarts its one sweep, it never sends two).
        Unbounded, a flood of 30,000 fuzzed frames held 6,648 requests = 200,000
        PARAM_VALUE objects in the outbox at once (bench/zenoh_fuzz.py: +25 MB of RSS a
        round)."""
        last = getattr(self, "_param_list_last", None)
        if last is not None and any(x is last for x in self.outbox):
            return
        names = self.params.names()
        for i, n in enumerate(names):
            self.outbox.append((COMP_AUTOPILOT, A.MAVLink_param_value_message(
                n.encode(), self.params.get(n), A.MAV_PARAM_TYPE_REAL32, len(names), i)))
        self._param_list_last = self.outbox[-1] if names else None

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
