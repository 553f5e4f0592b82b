"""Telemetry: MAVLink messages built from the vehicle's true state, on a schedule.

Default rates (Hz), changeable with MAV_CMD_SET_MESSAGE_INTERVAL (all but HEARTBEAT,
as PX4), documented in docs/MAVLINK.md:

    HEARTBEAT 1 (autopilot and gimbal)   SYS_STATUS 1          EXTENDED_SYS_STATE 5
    ATTITUDE 50                          ATTITUDE_QUATERNION 50  LOCAL_POSITION_NED 30
    GLOBAL_POSITION_INT 10               GPS_RAW_INT 5           HOME_POSITION 0.5
    ATTITUDE_TARGET 10                   HIGHRES_IMU 50          ODOMETRY 250
    GIMBAL_DEVICE_ATTITUDE_STATUS 50 (gimbal)                    SYSTEM_TIME 1
    VFR_HUD 4    BATTERY_STATUS 0.5    ESTIMATOR_STATUS 0.5    MISSION_CURRENT 1
    GIMBAL_MANAGER_STATUS 5

ODOMETRY carries v_IF^F and ω_IF^F in the body frame (child frame BODY_FRD) at 250 Hz for
the companion (seed Assumption 1).  Times are simulated: time_boot_ms / time_usec count
from the start of the run.  Positions map to latitude/longitude by a flat-earth tangent
plane at the configured home.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtrack.wire.mav import PX4, mavlink as A
from vtrack.geometry.mavlink_gimbal import gimbal_quaternion4, quat_from_R4
from .flight_control.px4 import COMP_AUTOPILOT, COMP_GIMBAL, Mode

__all__ = ["Home", "Telemetry", "DEFAULT_RATES_HZ"]

EARTH_R = 6378137.0

DEFAULT_RATES_HZ = {
    A.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    A.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    A.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    A.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    A.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    A.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    A.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    A.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    A.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    A.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    A.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    A.MAVLINK_MSG_ID_ODOMETRY: 250.0,
    A.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: 50.0,
    A.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
# For standard tools (PX4's rates on a normal link; MISSION_CURRENT also on each change,
# GIMBAL_MANAGER_STATUS also on each change of control).
DEFAULT_RATES_HZ.update({
    A.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    A.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    A.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 0.5,
    A.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    A.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: 5.0,
})
# Messages sent only on request (MAV_CMD_REQUEST_MESSAGE) unless an interval is set.
ON_REQUEST = (A.MAVLINK_MSG_ID_AUTOPILOT_VERSION, A.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION,
              A.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION)

SENSORS = (A.MAV_SYS_STATUS_SENSOR_3D_GYRO | A.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
           A.MAV_SYS_STATUS_SENSOR_3D_MAG | A.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE |
           A.MAV_SYS_STATUS_SENSOR_GPS | A.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL |
           A.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | A.MAV_SYS_STATUS_SENSOR_YAW_POSITION |
           A.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL |
           A.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | A.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS |
           A.MAV_SYS_STATUS_AHRS | A.MAV_SYS_STATUS_PREARM_CHECK | A.MAV_SYS_STATUS_SENSOR_BATTERY)

PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 (release)


@dataclass(frozen=True)
class Home:
    lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_m: float = 488.0  # AMSL of the ground (z = 0)

    def to_global(self, x):
        lat = self.lat_deg + math.degrees(x[0] / EARTH_R)
        lon = self.lon_deg + math.degrees(x[1] / (EARTH_R * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m - x[2]


class Telemetry:
    """Builds and schedules telemetry for one vehicle; ``due(t)`` yields what to send."""

    def __init__(self, sysid: int, fc, home: Home, quad_params):
        self.sysid = sysid
        self.fc = fc
        self.home = home
        self.qp = quad_params
        self.interval = {k: 1.0 / v for k, v in DEFAULT_RATES_HZ.items()}
        self.next_t = {k: 0.0 for k in self.interval}
        self._next_any = 0.0  # the earliest next_t of the schedule (a fast path in due)
        self.pending: list = []  # one-off requests: (msg_id, compid)
        fc.on_set_interval = self.set_interval
        fc.get_interval = self.get_interval_us
        fc.request_once = self.request_once
        self.last_u1 = 0.0
        self.last_tau = np.zeros(3)
        self.home_x = np.zeros(3)
        self._derived_for = None  # _Derived of the last state asked about

    # MAV_CMD_SET_MESSAGE_INTERVAL semantics: −1 off, 0 default, > 0 period in µs.
    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        if msg_id == A.MAVLINK_MSG_ID_HEARTBEAT:
            return False
        if msg_id not in DEFAULT_RATES_HZ and msg_id not in ON_REQUEST:
            return False
        if interval_us == -1:
            self.interval.pop(msg_id, None)
        elif interval_us == 0:
            if msg_id in DEFAULT_RATES_HZ:
                self.interval[msg_id] = 1.0 / DEFAULT_RATES_HZ[msg_id]
            else:
                self.interval.pop(msg_id, None)
        elif interval_us > 0:
            self.interval[msg_id] = max(interval_us * 1e-6, 1e-3)  # at most 1 kHz
        else:
            return False
        self.next_t.setdefault(msg_id, 0.0)
        self._next_any = 0.0  # the schedule changed: look again at the next step
        return True

    def get_interval_us(self, msg_id: int):
        if msg_id not in DEFAULT_RATES_HZ and msg_id not in ON_REQUEST:
            return None
        iv = self.interval.get(msg_id)
        return -1 if iv is None else int(round(iv * 1e6))

    def request_once(self, msg_id: int, compid: int) -> bool:
        if msg_id in DEFAULT_RATES_HZ or msg_id in ON_REQUEST:
            self.pending.append((msg_id, compid))
            return True
        return False

    def due(self, t: float, q, g, on_ground: bool, scheduled: bool = True):
        """Messages due at sim time ``t``: a list of (compid, message).  ``scheduled``
        False: only the one-off requests (the schedule was already served at ``t``)."""
        out = []
        for msg_id, compid in self.pending:
            out += self._build(msg_id, t, q, g, on_ground, compid)
        self.pending.clear()
        if not scheduled or t + 1e-9 < self._next_any:
            return out  # nothing scheduled is due (most physics steps): no loop
        # every control period (ODOMETRY and the gimbal status at 250 Hz): the loop over
        # the ~20 scheduled messages on local names, a comparison for min() (the same order,
        # the same times)
        nxt = math.inf
        thr = t + 1e-9
        next_t = self.next_t
        get = next_t.get
        for msg_id, iv in self.interval.items():
            due_t = get(msg_id, 0.0)
            if thr >= due_t:
                due_t = next_t[msg_id] = max(due_t + iv, t)
                out += self._build(msg_id, t, q, g, on_ground, None)
            if due_t < nxt:
                nxt = due_t
        self._next_any = nxt
        return out

    # ------------------------------------------------------------------ builders
    def _derived(self, q) -> "_Derived":
        # the state is immutable (each physics step makes new arrays): keyed by identity
        d = self._derived_for
        if d is None or d.q is not q or d.home is not self.home:
            d = self._derived_for = _Derived(q, self.home)
        return d

    def _build(self, msg_id, t, q, g, on_ground, compid):
        fc = self.fc
        ms = int(t * 1000)
        us = int(t * 1e6)
        extra = self._build_issue14(msg_id, t, q, g, on_ground, compid)
        if extra is not None:
            return extra
        if msg_id == A.MAVLINK_MSG_ID_HEARTBEAT:
            main, sub = fc.mode
            base = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | A.MAV_MODE_FLAG_STABILIZE_ENABLED
            if main in (PX4.MAIN_AUTO, PX4.MAIN_OFFBOARD):
                base |= A.MAV_MODE_FLAG_GUIDED_ENABLED
            if main == PX4.MAIN_AUTO:
                base |= A.MAV_MODE_FLAG_AUTO_ENABLED
            if fc.armed:
                base |= A.MAV_MODE_FLAG_SAFETY_ARMED
            status = A.MAV_STATE_ACTIVE if fc.armed else A.MAV_STATE_STANDBY
            hb = A.MAVLink_heartbeat_message(A.MAV_TYPE_QUADROTOR, A.MAV_AUTOPILOT_PX4, base,
                                             PX4.custom_mode(main, sub), status, 3)
            gb = A.MAVLink_heartbeat_message(A.MAV_TYPE_GIMBAL, A.MAV_AUTOPILOT_INVALID, 0, 0,
                                             A.MAV_STATE_ACTIVE, 3)
            # the autopilot's first: pymavlink's mavutil.set_mode("POSCTL") picks PX4's or
            # ArduPilot's encoding by the system's latest HEARTBEAT, whichever component
            # sent it, and wait_heartbeat() stops at the first of the burst
            return [(COMP_AUTOPILOT, hb), (COMP_GIMBAL, gb)]
        if msg_id == A.MAVLINK_MSG_ID_SYS_STATUS:
            b = fc.battery
            return [(COMP_AUTOPILOT, A.MAVLink_sys_status_message(
                SENSORS, SENSORS, SENSORS, 250, int(b.voltage * 1000), int(b.current * 100),
                int(round(b.remaining * 100)), 0, 0, 0, 0, 0, 0))]
        if msg_id == A.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            if on_ground:
                ls = A.MAV_LANDED_STATE_ON_GROUND
            elif fc.mode == Mode.TAKEOFF:
                ls = A.MAV_LANDED_STATE_TAKEOFF
            elif fc.mode == Mode.LAND:
                ls = A.MAV_LANDED_STATE_LANDING
            else:
                ls = A.MAV_LANDED_STATE_IN_AIR
            return [(COMP_AUTOPILOT, A.MAVLink_extended_sys_state_message(
                A.MAV_VTOL_STATE_UNDEFINED, ls))]
        d = self._derived(q)  # what several messages share, once per state (lazily)
        if msg_id == A.MAVLINK_MSG_ID_ODOMETRY:  # the 250 Hz one first
            # the vectors as Python floats (the same values; struct packs them faster)
            return [(COMP_AUTOPILOT, A.MAVLink_odometry_message(
                us, A.MAV_FRAME_LOCAL_NED, A.MAV_FRAME_BODY_FRD, *q.x.tolist(), list(d.qa4),
                *q.v.tolist(), *q.w.tolist(), _NAN21, _NAN21, 0, A.MAV_ESTIMATOR_TYPE_NAIVE,
                100))]
        if msg_id == A.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS:
            # on floats, the same bits as gimbal_quaternion and omega_FC_F (250 Hz)
            w0, w1, w2 = g.omega_FC_F3()
            flags = A.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | A.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
            return [(COMP_GIMBAL, A.MAVLink_gimbal_device_attitude_status_message(
                0, 0, ms, flags, list(gimbal_quaternion4(g.pan, g.tilt)), w0, w1, w2, 0,
                math.nan, math.nan, 0))]
        if msg_id == A.MAVLINK_MSG_ID_ATTITUDE:
            return [(COMP_AUTOPILOT, A.MAVLink_attitude_message(ms, *d.rpy, *q.w))]
        if msg_id == A.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return [(COMP_AUTOPILOT, A.MAVLink_attitude_quaternion_message(
                ms, *d.qa4, *q.w, [0.0, 0.0, 0.0, 0.0]))]
        if msg_id == A.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return [(COMP_AUTOPILOT, A.MAVLink_local_position_ned_message(ms, *q.x, *d.v_I))]
        if msg_id == A.MAVLINK_MSG_ID_HIGHRES_IMU:
            p = self.qp
            f = np.array([0.0, 0.0, self.last_u1 / p.mass]) - \
                (p.force_disturbance_gain / p.mass) * np.tanh(q.v)  # specific force, F
            if on_ground:
                f = -p.gravity * q.R[2]  # the ground holds it up
            mag_I = np.array([0.21, 0.015, 0.43])  # gauss, roughly Zurich
            mag = q.R.T @ mag_I
            alt = d.geo[2]
            pres = 1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588
            return [(COMP_AUTOPILOT, A.MAVLink_highres_imu_message(
                us, *f, *q.w, *mag, pres, 0.0, alt, 25.0, 0x1FFF, 0))]
        rpy, v_I = d.rpy, d.v_I
        lat, lon, alt = d.geo
        if msg_id == A.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            hdg = int(round(math.degrees(rpy[2]) % 360 * 100)) % 36000
            return [(COMP_AUTOPILOT, A.MAVLink_global_position_int_message(
                ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                int((self.home_x[2] - q.x[2]) * 1000), *(int(round(v * 100)) for v in v_I),
                hdg))]
        if msg_id == A.MAVLINK_MSG_ID_GPS_RAW_INT:
            vg = math.hypot(v_I[0], v_I[1])
            cog = int(round(math.degrees(math.atan2(v_I[1], v_I[0])) % 360 * 100)) % 36000
            return [(COMP_AUTOPILOT, A.MAVLink_gps_raw_int_message(
                us, A.GPS_FIX_TYPE_3D_FIX, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                80, 120, int(vg * 100), cog, 14, int(alt * 1000), 300, 400, 50, 100, 0))]
        if msg_id == A.MAVLINK_MSG_ID_HOME_POSITION:
            hl, ho, ha = self.home.to_global(self.home_x)
            return [(COMP_AUTOPILOT, A.MAVLink_home_position_message(
                int(hl * 1e7), int(ho * 1e7), int(ha * 1000), *self.home_x, [1.0, 0, 0, 0],
                0.0, 0.0, 0.0, us))]
        if msg_id == A.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            return [(COMP_AUTOPILOT, A.MAVLink_attitude_target_message(
                ms, A.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
                *(float(v) for v in fc.rates_sp), float(fc.thrust_sp)))]
        if msg_id == A.MAVLINK_MSG_ID_SYSTEM_TIME:
            return [(COMP_AUTOPILOT, A.MAVLink_system_time_message(0, ms))]
        if msg_id == A.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (A.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | A.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                    A.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                    A.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET |
                    A.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED |
                    A.MAV_PROTOCOL_CAPABILITY_MISSION_INT |
                    A.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE |
                    A.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
            return [(COMP_AUTOPILOT, A.MAVLink_autopilot_version_message(
                caps, PX4_VERSION, 0, 0, 0, b"vtrack\x00\x00", b"\x00" * 8, b"\x00" * 8, 0x26AC,
                0x0011, 1000 + self.sysid, [0] * 18))]
        if msg_id in (A.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION,
                      A.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION):
            gp = fc.gp
            # Reported as pitch/yaw ranges of the optical axis (docs/MAVLINK.md).
            cap = (A.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS |
                   A.GIMBAL_MANAGER_CAP_FLAGS_HAS_ROLL_AXIS |
                   A.GIMBAL_MANAGER_CAP_FLAGS_CAN_POINT_LOCATION_GLOBAL)
            if msg_id == A.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION:
                m = A.MAVLink_gimbal_manager_information_message(
                    ms, cap, COMP_GIMBAL, -gp.pan_limit, gp.pan_limit, -math.pi / 2 - gp.tilt_limit,
                    -math.pi / 2 + gp.tilt_limit, -math.pi, math.pi)
                return [(COMP_AUTOPILOT, m)]  # from the manager, whoever was asked
            m = A.MAVLink_gimbal_device_information_message(
                ms, b"vtrack", b"pan-tilt", b"seed-ptcu", 1, 1, 0, cap & 0xFFFF,
                0, -gp.pan_limit, gp.pan_limit, -math.pi / 2 - gp.tilt_limit,
                -math.pi / 2 + gp.tilt_limit, -math.pi, math.pi)
            return [(COMP_GIMBAL, m)]
        return []


    def _build_issue14(self, msg_id, t, q, g, on_ground, compid):
        """VFR_HUD, BATTERY_STATUS, ESTIMATOR_STATUS, MISSION_CURRENT,
        GIMBAL_MANAGER_STATUS; None for any other message."""
        fc = self.fc
        if msg_id == A.MAVLINK_MSG_ID_VFR_HUD:
            v_I = q.R @ q.v
            gs = math.hypot(v_I[0], v_I[1])  # no wind: airspeed = ground speed
            hdg = int(round(math.degrees(_rpy(q.R)[2]))) % 360
            alt = self.home.to_global(q.x)[2]
            thr = int(round(100 * min(1.0, max(0.0, -self.last_u1 / self.qp.thrust_max))))
            return [(COMP_AUTOPILOT, A.MAVLink_vfr_hud_message(gs, gs, hdg, thr, alt,
                                                              -float(v_I[2])))]
        if msg_id == A.MAVLINK_MSG_ID_BATTERY_STATUS:
            b = fc.battery
            n = b.p.n_cells
            cell = int(round(b.voltage / n * 1000))
            volts = [cell] * min(n, 10) + [65535] * (10 - min(n, 10))
            ext = [0, 0, 0, 0] if n <= 10 else [cell] * min(4, n - 10) + [0] * (4 - min(4, n - 10))
            return [(COMP_AUTOPILOT, A.MAVLink_battery_status_message(
                0, A.MAV_BATTERY_FUNCTION_ALL, A.MAV_BATTERY_TYPE_LIPO, 32767, volts,
                int(b.current * 100), int(b.consumed_mah), int(b.energy_j / 100),
                int(round(b.remaining * 100)), int(b.time_remaining_s()),
                fc.battery_charge_state(), ext, 0, 0))]
        if msg_id == A.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            flags = (A.ESTIMATOR_ATTITUDE | A.ESTIMATOR_VELOCITY_HORIZ |
                     A.ESTIMATOR_VELOCITY_VERT | A.ESTIMATOR_POS_HORIZ_REL |
                     A.ESTIMATOR_POS_HORIZ_ABS | A.ESTIMATOR_POS_VERT_ABS |
                     A.ESTIMATOR_PRED_POS_HORIZ_REL | A.ESTIMATOR_PRED_POS_HORIZ_ABS)
            # the truth, so every innovation test ratio is small; accuracies as GPS_RAW_INT's
            return [(COMP_AUTOPILOT, A.MAVLink_estimator_status_message(
                int(t * 1e6), flags, 0.05, 0.05, 0.05, 0.05, 0.0, 0.0, 0.8, 1.2))]
        if msg_id == A.MAVLINK_MSG_ID_MISSION_CURRENT:
            return [(COMP_AUTOPILOT, fc.mission_current_msg())]
        if msg_id == A.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS:
            return [(COMP_AUTOPILOT, fc.gimbal_manager_status_msg(t))]
        return None


_NAN21 = [math.nan] + [0.0] * 20  # ODOMETRY's covariances: unknown (pymavlink only reads it)


class _Derived:
    """Roll-pitch-yaw, the attitude quaternion, v_IF^I and the geodetic position of one
    state, each computed on first use: the messages due at one step share them."""

    __slots__ = ("q", "home", "_rpy", "_qa", "_v_I", "_geo")

    def __init__(self, q, home):
        self.q, self.home = q, home
        self._rpy = self._qa = self._v_I = self._geo = None  # (_qa: 4 floats)

    @property
    def rpy(self):
        if self._rpy is None:
            self._rpy = _rpy(self.q.R)
        return self._rpy

    @property
    def qa4(self) -> tuple:
        """The attitude quaternion (w, x, y, z) as 4 floats (quat_from_R's bits)."""
        if self._qa is None:
            self._qa = quat_from_R4(*self.q.R.ravel().tolist())
        return self._qa

    @property
    def qa(self):
        return np.array(self.qa4)

    @property
    def v_I(self):
        if self._v_I is None:
            self._v_I = self.q.R @ self.q.v
        return self._v_I

    @property
    def geo(self):
        if self._geo is None:
            self._geo = self.home.to_global(self.q.x)
        return self._geo


def _rpy(R):
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    return math.atan2(float(R[2, 1]), float(R[2, 2])), pitch, math.atan2(float(R[1, 0]),
                                                                         float(R[0, 0]))
