"""PX4 behaviours the standard tools rely on (issue 14), in process against sim time:
OFFBOARD on a recent setpoint, the take-off altitude clamp, legacy SET_MODE, AUTO.MISSION,
AUTO.RTL's phases, DO_REPOSITION, the geofence's breach action, the battery and its
failsafe, the thrust map, the gimbal manager's control and ROI, the new telemetry."""

import math

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.vehicle.physics.battery import Battery, BatteryParams, warning_level
from vtrack.vehicle.vehicle_sim import VehicleSim
from vtrack.wire.mav import PX4, Codec, Parser, mavlink as A

NAN = math.nan
HOME_AMSL = 488.0
CUSTOM = A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class Sim:
    def __init__(self, params=None, **kw):
        self.v = VehicleSim(scenario.load("leader-follow"), camera=False, params=params, **kw)
        self.gcs = Codec(255, 190)
        self.other = Codec(42, 1)
        self.parser = Parser()
        self.msgs = []

    def send(self, m, codec=None):
        self.v.receive((codec or self.gcs).pack(m))

    def cmd(self, command, *p, comp=1, codec=None):
        p = list(p) + [0.0] * (7 - len(p))
        self.send(A.MAVLink_command_long_message(1, comp, command, 0, *p), codec)

    def cmd_int(self, command, frame, p1, p2, p3, p4, x, y, z, comp=1):
        self.send(A.MAVLink_command_int_message(1, comp, frame, command, 0, 0, p1, p2, p3, p4,
                                                x, y, z))

    def run(self, T, each=None, until=None):
        for _ in range(int(round(T / self.v.dt))):
            if each:
                each()
            out, _ = self.v.step()
            for b in out:
                self.msgs += self.parser.feed(b)
            if until is not None and until():
                return True
        return False

    def acks(self, command):
        return [m.result for m in self.msgs if m.get_type() == "COMMAND_ACK" and
                m.command == command]

    def texts(self):
        return [m.text for m in self.msgs if m.get_type() == "STATUSTEXT"]

    def of(self, typ):
        return [m for m in self.msgs if m.get_type() == typ]

    @property
    def alt(self):
        return -float(self.v.q.x[2])

    def mode(self, main, sub=0):
        self.cmd(A.MAV_CMD_DO_SET_MODE, CUSTOM, main, sub)

    def arm_takeoff(self, alt=None):
        self.cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.run(0.05)
        self.cmd(A.MAV_CMD_NAV_TAKEOFF, *([0] * 6), HOME_AMSL + alt if alt else NAN)
        assert self.run(20, until=lambda: self.v.fc.mode == (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
                        and self.alt > (alt or 2.5) - 0.2)
        self.run(1.0)


def latlon(sim, n, e):
    h = sim.v.fc.home_global
    lat = h.lat_deg + math.degrees(n / 6378137.0)
    lon = h.lon_deg + math.degrees(e / (6378137.0 * math.cos(math.radians(h.lat_deg))))
    return lat, lon


def upload(sim, items, mission_type=A.MAV_MISSION_TYPE_MISSION):
    """Run the mission protocol as a ground station would; the MISSION_ACK result."""
    sim.msgs.clear()
    sim.send(A.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    answered = set()
    for _ in range(2000):
        sim.run(sim.v.dt)
        for m in list(sim.msgs):
            if m.get_type() == "MISSION_ACK":
                return m.type
            if m.get_type() == "MISSION_REQUEST_INT" and m.seq not in answered:
                answered.add(m.seq)
                sim.send(items[m.seq])
    raise AssertionError("no MISSION_ACK")


def wp(sim, seq, n, e, alt, cmd=A.MAV_CMD_NAV_WAYPOINT, p1=0.0, p2=0.0,
       mission_type=A.MAV_MISSION_TYPE_MISSION):
    lat, lon = latlon(sim, n, e)
    return A.MAVLink_mission_item_int_message(1, 1, seq, A.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                              cmd, 0, 1, p1, p2, 0, NAN, int(lat * 1e7),
                                              int(lon * 1e7), alt, mission_type)


# ---------------------------------------------------------------------- offboard
def test_offboard_accepted_right_after_the_first_setpoint():
    s = Sim()
    s.arm_takeoff()
    hover = s.v.fc.params.get("MPC_THR_HOVER")
    s.send(A.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, hover))
    s.mode(PX4.MAIN_OFFBOARD)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_SET_MODE)[-1] == A.MAV_RESULT_ACCEPTED
    assert s.v.fc.mode_name() == "OFFBOARD"


def test_offboard_denied_when_the_last_setpoint_is_older_than_com_of_loss_t():
    s = Sim()
    s.arm_takeoff()
    s.send(A.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.3))
    s.run(1.2)  # COM_OF_LOSS_T = 1 s
    s.mode(PX4.MAIN_OFFBOARD)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_SET_MODE)[-1] == A.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("OFFBOARD denied" in t for t in s.texts())


# ---------------------------------------------------------------------- takeoff, modes
def test_takeoff_below_the_minimum_is_raised_to_it_and_accepted():
    s = Sim()
    s.cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    s.run(0.05)
    s.cmd(A.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)  # MAVProxy's `takeoff 5`: 5 m AMSL
    s.run(0.05)
    assert s.acks(A.MAV_CMD_NAV_TAKEOFF) == [A.MAV_RESULT_ACCEPTED]
    assert any("Using minimum takeoff altitude: 2.50 m" in t for t in s.texts())
    assert s.run(15, until=lambda: s.v.fc.mode_name() == "AUTO.LOITER")
    assert abs(s.alt - 2.5) < 0.3


def test_legacy_set_mode_message_is_honoured_and_acknowledged():
    s = Sim()
    s.send(A.MAVLink_set_mode_message(1, CUSTOM, PX4.custom_mode(PX4.MAIN_POSCTL)))
    s.run(0.02)
    assert s.v.fc.mode_name() == "POSCTL"
    assert s.acks(A.MAV_CMD_DO_SET_MODE) == [A.MAV_RESULT_ACCEPTED]
    s.send(A.MAVLink_set_mode_message(1, CUSTOM, PX4.custom_mode(PX4.MAIN_AUTO,
                                                                 PX4.AUTO_LOITER)))
    s.run(0.02)
    assert s.v.fc.mode_name() == "AUTO.LOITER"
    hb = [m for m in s.of("HEARTBEAT") if m.get_srcComponent() == 1]
    assert PX4.decode(hb[-1].custom_mode) in ((PX4.MAIN_POSCTL, 0),
                                              (PX4.MAIN_AUTO, PX4.AUTO_LOITER))


@pytest.mark.slow  # flies for tens of simulated seconds
def test_posctl_holds_position():
    s = Sim()
    s.arm_takeoff()
    x0 = s.v.q.x.copy()
    s.mode(PX4.MAIN_POSCTL)
    s.run(3.0)
    assert s.v.fc.mode_name() == "POSCTL"
    assert np.linalg.norm(s.v.q.x - x0) < 0.3


def test_unsupported_mode_still_refused():
    s = Sim()
    s.mode(PX4.MAIN_ACRO)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_SET_MODE) == [A.MAV_RESULT_UNSUPPORTED]


# ---------------------------------------------------------------------- reposition, RTL
@pytest.mark.slow  # flies for tens of simulated seconds
def test_reposition_flies_there_in_hold():
    s = Sim()
    s.arm_takeoff()
    lat, lon = latlon(s, 6.0, -4.0)
    s.cmd_int(A.MAV_CMD_DO_REPOSITION, A.MAV_FRAME_GLOBAL_INT, -1, 1, 0, NAN,
              int(lat * 1e7), int(lon * 1e7), HOME_AMSL + 4.0)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_REPOSITION) == [A.MAV_RESULT_ACCEPTED]
    assert s.run(20, until=lambda: np.linalg.norm(s.v.q.x - [6, -4, -4]) < 0.3)
    assert s.v.fc.mode_name() == "AUTO.LOITER"


@pytest.mark.slow  # flies for tens of simulated seconds
def test_rtl_climbs_returns_and_lands():
    s = Sim(params={"RTL_RETURN_ALT": 6.0, "COM_DISARM_LAND": 0.5})
    s.arm_takeoff()
    home = s.v.fc.home.copy()
    lat, lon = latlon(s, home[0] + 8.0, home[1])
    s.cmd(A.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, lat, lon, HOME_AMSL + 3.0)
    assert s.run(20, until=lambda: abs(s.v.q.x[0] - home[0] - 8) < 0.3)
    s.cmd(A.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_NAV_RETURN_TO_LAUNCH) == [A.MAV_RESULT_ACCEPTED]
    assert s.v.fc.mode_name() == "AUTO.RTL"
    # climb first, without going home yet
    assert s.run(10, until=lambda: s.alt > 5.8)
    assert abs(s.v.q.x[0] - home[0] - 8) < 0.5
    assert s.run(20, until=lambda: s.v.fc.rtl["phase"] == "land")
    assert math.hypot(*(s.v.q.x[:2] - home[:2])) < 0.6
    assert s.run(30, until=lambda: not s.v.fc.armed)
    assert s.v.on_ground and math.hypot(*(s.v.q.x[:2] - home[:2])) < 1.0
    texts = s.texts()
    assert any(t.startswith("RTL: climbing") for t in texts)
    assert any(t.startswith("RTL: land") for t in texts)


# ---------------------------------------------------------------------- missions
@pytest.mark.slow  # flies for tens of simulated seconds
def test_mission_uploaded_flown_and_finished():
    s = Sim(params={"COM_DISARM_LAND": 0.5})
    items = [wp(s, 0, 0.0, 0.0, 3.0), wp(s, 1, 5.0, 0.0, 3.0, p1=0.5),
             wp(s, 2, 5.0, 5.0, 4.0, cmd=A.MAV_CMD_DO_CHANGE_SPEED, p1=1, p2=2.0),
             wp(s, 3, 5.0, 5.0, 4.0), wp(s, 4, 5.0, 5.0, 0.0, cmd=A.MAV_CMD_NAV_LAND)]
    assert upload(s, items) == A.MAV_MISSION_ACCEPTED
    s.cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    s.run(0.05)
    s.cmd(A.MAV_CMD_MISSION_START, 0, 0)
    s.run(0.05)
    assert s.acks(A.MAV_CMD_MISSION_START) == [A.MAV_RESULT_ACCEPTED]
    assert s.v.fc.mode_name() == "AUTO.MISSION"
    assert s.run(60, until=lambda: not s.v.fc.armed)
    reached = [m.seq for m in s.of("MISSION_ITEM_REACHED")]
    assert reached == [0, 1, 2, 3, 4]
    assert np.linalg.norm(s.v.q.x[:2] - [5, 5]) < 1.0
    cur = s.of("MISSION_CURRENT")
    assert cur[-1].mission_state == A.MISSION_STATE_COMPLETE
    assert {m.seq for m in cur} >= {0, 1, 3, 4}


def test_mission_mode_refused_without_a_mission():
    s = Sim()
    s.mode(PX4.MAIN_AUTO, PX4.AUTO_MISSION)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_SET_MODE) == [A.MAV_RESULT_TEMPORARILY_REJECTED]


@pytest.mark.slow  # flies for tens of simulated seconds
def test_mission_rtl_item_hands_over_to_rtl():
    s = Sim(params={"RTL_RETURN_ALT": 4.0})
    items = [wp(s, 0, 3.0, 0.0, 3.0), wp(s, 1, 0, 0, 0, cmd=A.MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    assert upload(s, items) == A.MAV_MISSION_ACCEPTED
    s.arm_takeoff()
    s.mode(PX4.MAIN_AUTO, PX4.AUTO_MISSION)
    assert s.run(30, until=lambda: s.v.fc.mode_name() == "AUTO.RTL")


# ---------------------------------------------------------------------- geofence
@pytest.mark.parametrize("action,mode", [(2, "AUTO.LOITER"), (3, "AUTO.RTL"),
                                         (5, "AUTO.LAND")])
def test_geofence_breach_action(action, mode):
    s = Sim(params={"GF_ACTION": float(action), "RTL_RETURN_ALT": 3.0})
    home = s.v.fc.home
    fence = [wp(s, 0, home[0], home[1], 0.0, cmd=A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, p1=5.0,
                mission_type=A.MAV_MISSION_TYPE_FENCE)]
    assert upload(s, fence, A.MAV_MISSION_TYPE_FENCE) == A.MAV_MISSION_ACCEPTED
    s.arm_takeoff()
    lat, lon = latlon(s, home[0] + 12.0, home[1])
    s.cmd(A.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, lat, lon, HOME_AMSL + 2.5)
    assert s.run(10, until=lambda: s.v.fc.fence_state is not None)
    assert s.v.fc.mode_name() == mode
    assert 4.5 < s.v.q.x[0] - home[0] < 7.0  # acted at the boundary, not at the target
    assert any(t.startswith("Geofence breached") for t in s.texts())
    s.run(2.0)
    assert s.v.q.x[0] - home[0] < 8.0  # the reposition was cancelled


# ---------------------------------------------------------------------- battery
def test_battery_voltage_sags_with_thrust_and_charge_drains():
    b1, b2 = Battery(), Battery()
    b1.step(0.01, 5.9)
    b2.step(0.01, 20.0)
    assert b2.current > b1.current > 0
    assert b2.voltage < b1.voltage < b1.ocv() + 1e-9
    assert b1.ocv() == pytest.approx(3 * 4.05, abs=0.01)
    b = Battery(BatteryParams(capacity_mah=100.0))
    rem0 = b.remaining
    for _ in range(300):
        b.step(0.1, 5.9)
    assert b.remaining < rem0
    assert b.consumed_mah == pytest.approx(100.0 * (rem0 - b.remaining), rel=1e-6)
    assert b.ocv() < 3 * 4.05
    idle = Battery()
    idle.step(1.0, 0.0, armed=False)
    assert 0 < idle.current < b1.current / 5


def test_battery_warning_levels():
    assert warning_level(0.5, 0.15, 0.07, 0.05) == 0
    assert warning_level(0.15, 0.15, 0.07, 0.05) == 1
    assert warning_level(0.06, 0.15, 0.07, 0.05) == 2
    assert warning_level(0.01, 0.15, 0.07, 0.05) == 3


def test_low_battery_failsafe_lands():
    s = Sim(params={"BAT1_CAPACITY": 12.0, "COM_LOW_BAT_ACT": 2.0})
    s.arm_takeoff()
    assert s.run(20, until=lambda: s.v.fc.mode_name() == "AUTO.LAND")
    s.run(0.05)  # the STATUSTEXTs go out with the next step
    texts = s.texts()
    assert any(t.startswith("Low battery level") for t in texts)
    assert any(t.startswith("Critical battery level") for t in texts)
    assert any("battery critical, landing" in t for t in texts)
    s.run(2.5)
    st = s.of("BATTERY_STATUS")[-1]
    assert st.charge_state in (A.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                               A.MAV_BATTERY_CHARGE_STATE_EMERGENCY)
    assert st.battery_remaining <= 7
    assert sum(v for v in st.voltages if v != 65535) < 3 * 4050


def test_battery_in_telemetry_follows_the_thrust():
    s = Sim()
    s.run(2.1)
    idle = s.of("SYS_STATUS")[-1]
    s.arm_takeoff()
    s.run(2.1)
    flying = s.of("SYS_STATUS")[-1]
    assert flying.current_battery > 5 * idle.current_battery > 0
    assert flying.voltage_battery < idle.voltage_battery


# ---------------------------------------------------------------------- thrust map
def test_thrust_map_default_linear_and_hover_parameter():
    s = Sim()
    fc, p = s.v.fc, s.v.qp
    lin_h = p.mass * p.gravity / p.thrust_max
    assert fc.params.get("MPC_THR_HOVER") == pytest.approx(lin_h, abs=1e-3)
    for t in (0.0, 0.2, 0.5, 1.0):
        assert fc.thrust_linear(t) == pytest.approx(t, abs=1e-3)
    s2 = Sim(params={"MPC_THR_HOVER": 0.5})
    assert s2.v.fc.thrust_linear(0.5) == pytest.approx(lin_h)
    assert s2.v.fc.thrust_linear(1.0) == pytest.approx(1.0)
    assert s2.v.fc.thrust_linear(0.25) == pytest.approx(lin_h / 2)


def test_offboard_half_thrust_hovers_with_mpc_thr_hover_half():
    s = Sim(params={"MPC_THR_HOVER": 0.5})
    s.arm_takeoff()
    z0 = s.alt
    sp = A.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5)
    s.send(sp)
    s.mode(PX4.MAIN_OFFBOARD)
    n = [0]

    def each():
        n[0] += 1
        if n[0] % 10 == 0:
            s.send(sp)
    s.run(3.0, each)
    assert s.v.fc.mode_name() == "OFFBOARD"
    assert abs(s.alt - z0) < 0.5


# ---------------------------------------------------------------------- telemetry
def test_new_telemetry_streams():
    s = Sim()
    s.arm_takeoff()
    s.run(2.1)
    hud = s.of("VFR_HUD")
    assert len(hud) > 8 and abs(hud[-1].alt - (HOME_AMSL + s.alt)) < 0.2
    assert hud[-1].throttle > 0
    est = s.of("ESTIMATOR_STATUS")
    assert est and est[-1].flags & A.ESTIMATOR_POS_HORIZ_ABS
    assert s.of("BATTERY_STATUS") and s.of("MISSION_CURRENT")
    assert s.of("GIMBAL_MANAGER_STATUS")


# ---------------------------------------------------------------------- gimbal manager
def test_gimbal_manager_configure_status_and_control():
    s = Sim()
    s.cmd(A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 255, 190, -1, -1, 0, 0, 154)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE) == [A.MAV_RESULT_ACCEPTED]
    st = s.of("GIMBAL_MANAGER_STATUS")[-1]
    assert (st.primary_control_sysid, st.primary_control_compid) == (255, 190)
    assert st.gimbal_device_id == 154
    # another client is not in control: refused
    s.cmd(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 0, NAN, NAN, 0, 0, 0, codec=s.other)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW) == [A.MAV_RESULT_DENIED]
    # the primary is
    s.cmd(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 0, NAN, NAN, 0, 0, 0)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)[-1] == A.MAV_RESULT_ACCEPTED
    # release (-3): anyone again
    s.cmd(A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -3, -3, -3, -3, 0, 0, 154)
    s.run(0.02)
    st = s.of("GIMBAL_MANAGER_STATUS")[-1]
    assert (st.primary_control_sysid, st.primary_control_compid) == (0, 0)
    s.cmd(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 0, NAN, NAN, 0, 0, 0, codec=s.other)
    s.run(0.02)
    assert s.acks(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)[-1] == A.MAV_RESULT_ACCEPTED


def test_gimbal_status_interval_accepted():
    s = Sim()
    s.cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS, 100000)
    s.run(1.0)
    assert s.acks(A.MAV_CMD_SET_MESSAGE_INTERVAL) == [A.MAV_RESULT_ACCEPTED]
    assert 9 <= len(s.of("GIMBAL_MANAGER_STATUS")) <= 12


@pytest.mark.slow  # flies for tens of simulated seconds
def test_roi_location_points_the_gimbal_and_roi_none_stops():
    s = Sim()
    s.arm_takeoff(4.0)
    x = s.v.q.x
    lat, lon = latlon(s, x[0] + 4.0, x[1])  # 4 m ahead (north), on the ground: 45° down
    s.cmd(A.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, lat, lon, HOME_AMSL)
    s.run(3.0)
    assert s.acks(A.MAV_CMD_DO_SET_ROI_LOCATION) == [A.MAV_RESULT_ACCEPTED]
    from vtrack.vehicle.flight_control.gimbal_manager import pitch_yaw_from_pan_tilt
    d = s.v.q.R.T @ (np.array([x[0] + 4.0, x[1], 0.0]) - s.v.q.x)
    want_pitch = math.atan2(-d[2], math.hypot(d[0], d[1]))
    want_yaw = math.atan2(d[1], d[0])
    pitch, yaw = pitch_yaw_from_pan_tilt(s.v.g.pan, s.v.g.tilt)
    assert abs(pitch - want_pitch) < math.radians(3)
    if abs(pitch) < math.radians(85):
        assert abs(math.remainder(yaw - want_yaw, 2 * math.pi)) < math.radians(5)
    s.cmd(A.MAV_CMD_DO_SET_ROI_NONE)
    s.run(0.05)
    assert s.v.fc.roi is None
    assert s.acks(A.MAV_CMD_DO_SET_ROI_NONE) == [A.MAV_RESULT_ACCEPTED]


def test_fence_zones_polygons_and_exclusions():
    from vtrack.vehicle.flight_control.mission import Geo, MissionItem, fence_breached
    geo = Geo(47.397742, 8.545594, 488.0)

    def item(cmd, n, e, p1):
        lat = geo.lat_deg + math.degrees(n / 6378137.0)
        lon = geo.lon_deg + math.degrees(e / (6378137.0 * math.cos(math.radians(geo.lat_deg))))
        return MissionItem(0, A.MAV_FRAME_GLOBAL, cmd, p1, x=int(lat * 1e7), y=int(lon * 1e7),
                           mission_type=A.MAV_MISSION_TYPE_FENCE)
    V = A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    square = [item(V, -10, -10, 4), item(V, -10, 10, 4), item(V, 10, 10, 4), item(V, 10, -10, 4)]
    hole = [item(A.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 5, 5, 2.0)]
    f = square + hole
    assert fence_breached(f, geo, np.array([0.0, 0.0, -3.0])) is None
    assert fence_breached(f, geo, np.array([12.0, 0.0, -3.0])) == "outside the inclusion zone"
    assert fence_breached(f, geo, np.array([5.5, 5.0, -3.0])) == "inside an exclusion zone"
    assert fence_breached(f, geo, np.array([0.0, 0.0, -30.0]), 20.0).startswith("above")


def test_plan_with_polygon_fence_uploads(tmp_path):
    import json
    from vtrack.gcs.plan import load_plan
    plan = {"fileType": "Plan", "version": 1, "mission": {"items": []},
            "geoFence": {"circles": [], "polygons": [
                {"inclusion": True, "polygon": [[47.3977, 8.5455], [47.3978, 8.5455],
                                                [47.3978, 8.5457]], "version": 1}]},
            "rallyPoints": {"points": []}}
    path = tmp_path / "f.plan"
    path.write_text(json.dumps(plan))
    fence = load_plan(path)[A.MAV_MISSION_TYPE_FENCE]
    assert [m.command for m in fence] == [A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION] * 3
    assert all(m.param1 == 3 for m in fence)
    s = Sim()
    assert upload(s, fence, A.MAV_MISSION_TYPE_FENCE) == A.MAV_MISSION_ACCEPTED
