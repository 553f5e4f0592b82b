"""The vehicle's flight controller, in process (VehicleSim): paths the process tests do
not fly, checked fast against sim time."""

import math

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.vehicle.vehicle_sim import VehicleSim
from vtrack.wire.mav import PX4, Codec, Parser, mavlink as A

NAN = math.nan


class Sim:
    def __init__(self, **kw):
        self.v = VehicleSim(scenario.load("leader-follow"), camera=False, **kw)
        self.gcs = Codec(255, 190)
        self.parser = Parser()
        self.msgs = []

    def send(self, m):
        self.v.receive(self.gcs.pack(m))

    def cmd(self, command, *p):
        p = list(p) + [0.0] * (7 - len(p))
        self.send(A.MAVLink_command_long_message(1, 1, command, 0, *p))

    def run(self, T, each=None):
        for _ in range(int(round(T / self.v.dt))):
            if each:
                each()
            out, _ = self.v.step()
            for b in out:
                self.msgs += self.parser.feed(b)

    def acks(self, command):
        return [m.result for m in self.msgs if m.get_type() == "COMMAND_ACK" and m.command == command]

    def texts(self):
        return [m.text for m in self.msgs if m.get_type() == "STATUSTEXT"]

    def take_off(self, alt=3.0):
        self.send(A.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", alt, 9))
        self.cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.cmd(A.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN)
        self.run(alt / 2.0 + 4.0)
        assert self.v.fc.mode == (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
        assert self.v.q.x[2] == pytest.approx(-alt, abs=0.15)


def test_offboard_position_setpoints_fly_to_the_target_then_hold_then_land():
    s = Sim(params={"VT_OBL_LAND_T": 3.0})
    s.take_off()
    target = np.array([4.0, -3.0, -6.0])

    last = {"t": 0.0}

    def sp():
        if s.v.k % 50 == 0:  # 20 Hz
            last["t"] = s.v.t
            s.send(A.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, A.MAV_FRAME_LOCAL_NED, 0b100111111000, *target, 0, 0, 0, 0, 0, 0,
                0.5, 0))

    s.run(1.2, sp)
    s.cmd(A.MAV_CMD_DO_SET_MODE, 1, PX4.MAIN_OFFBOARD)
    s.run(10.0, sp)
    assert s.acks(A.MAV_CMD_DO_SET_MODE) == [A.MAV_RESULT_ACCEPTED]
    assert np.linalg.norm(s.v.q.x - target) < 0.2
    yaw = math.atan2(s.v.q.R[1, 0], s.v.q.R[0, 0])
    assert yaw == pytest.approx(0.5, abs=0.03)
    # setpoints stop: hold after COM_OF_LOSS_T (1 s), land after VT_OBL_LAND_T (3 s) more
    t_stop = last["t"]
    events = []
    while s.v.t < t_stop + 6.0:
        s.run(0.01)
        events.append((s.v.t, s.v.fc.mode))
    t_hold = next(t for t, m in events if m == (PX4.MAIN_AUTO, PX4.AUTO_LOITER))
    t_land = next(t for t, m in events if m == (PX4.MAIN_AUTO, PX4.AUTO_LAND))
    assert 1.0 <= t_hold - t_stop <= 1.1
    assert 3.0 <= t_land - t_hold <= 3.1
    assert any("offboard lost, holding" in t for t in s.texts())
    assert any("still lost, landing" in t for t in s.texts())


def test_a_manual_mode_change_cancels_the_pending_land_failsafe():
    s = Sim(params={"VT_OBL_LAND_T": 2.0})
    s.take_off()
    s.run(1.2, lambda: s.v.k % 50 == 0 and s.send(A.MAVLink_set_attitude_target_message(
        0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.6 * 9.81 / 20)))
    s.cmd(A.MAV_CMD_DO_SET_MODE, 1, PX4.MAIN_OFFBOARD)
    s.run(0.5, lambda: s.v.k % 50 == 0 and s.send(A.MAVLink_set_attitude_target_message(
        0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.6 * 9.81 / 20)))
    s.run(1.5)  # lost → hold
    assert s.v.fc.mode == (PX4.MAIN_AUTO, PX4.AUTO_LOITER) and s.v.fc.failsafe
    s.cmd(A.MAV_CMD_DO_SET_MODE, 1, PX4.MAIN_AUTO, PX4.AUTO_LOITER)  # the pilot takes over
    s.run(0.1)
    s.cmd(A.MAV_CMD_NAV_LOITER_UNLIM)
    s.run(4.0)
    assert s.v.fc.mode == (PX4.MAIN_AUTO, PX4.AUTO_LOITER) and s.v.fc.armed


def test_message_intervals_parameters_and_requests():
    s = Sim()
    s.cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_ATTITUDE, 100_000)  # 10 Hz
    s.cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_ODOMETRY, -1)  # off
    s.cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_HEARTBEAT, 10_000)  # refused
    s.cmd(A.MAV_CMD_GET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_ATTITUDE)
    s.run(0.05)
    s.msgs.clear()
    s.run(2.0)
    n = lambda t: sum(m.get_type() == t for m in s.msgs)  # noqa: E731
    assert n("ATTITUDE") in (20, 21) and n("ODOMETRY") == 0 and n("HEARTBEAT") == 4
    s.msgs.clear()
    s.cmd(A.MAV_CMD_SET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_ATTITUDE, 0)  # back to default
    s.cmd(A.MAV_CMD_GET_MESSAGE_INTERVAL, A.MAVLINK_MSG_ID_ODOMETRY)
    s.send(A.MAVLink_param_request_list_message(1, 1))
    s.cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    s.cmd(A.MAV_CMD_REQUEST_MESSAGE, 9999)
    s.send(A.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", -3.0, 9))
    s.run(1.0)
    assert n("ATTITUDE") >= 48
    iv = [m for m in s.msgs if m.get_type() == "MESSAGE_INTERVAL"]
    assert iv and iv[-1].interval_us == -1
    pv = {m.param_id: m.param_value for m in s.msgs if m.get_type() == "PARAM_VALUE"}
    assert pv["MIS_TAKEOFF_ALT"] == 2.5 and pv["COM_OF_LOSS_T"] == 1.0 and len(pv) >= 10
    av = [m for m in s.msgs if m.get_type() == "AUTOPILOT_VERSION"]
    assert av and av[0].capabilities & A.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert s.acks(A.MAV_CMD_REQUEST_MESSAGE) == [A.MAV_RESULT_ACCEPTED, A.MAV_RESULT_UNSUPPORTED]
    assert s.acks(A.MAV_CMD_SET_MESSAGE_INTERVAL)[-1] == A.MAV_RESULT_ACCEPTED


def test_forced_disarm_in_the_air_falls_and_the_seeds_air_start_holds():
    s = Sim(start="air")
    x0 = s.v.q.x.copy()
    assert s.v.fc.armed
    s.run(3.0)
    assert np.linalg.norm(s.v.q.x - x0) < 0.05  # holds the seed's start pose
    s.cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    s.run(0.1)
    assert s.v.fc.armed and s.acks(A.MAV_CMD_COMPONENT_ARM_DISARM) == [A.MAV_RESULT_DENIED]
    s.cmd(A.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    s.run(0.5)
    assert not s.v.fc.armed and s.v.q.x[2] > x0[2] + 0.5  # motors off: falling


def test_landing_on_the_ground_is_detected_and_rests():
    s = Sim()
    s.take_off(2.0)
    s.cmd(A.MAV_CMD_NAV_LAND)
    s.run(6.0)
    assert s.v.on_ground and not s.v.fc.armed
    assert s.v.q.x[2] == 0.0 and np.all(s.v.q.v == 0)
    hb = [m for m in s.msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert hb[-1].landed_state == A.MAV_LANDED_STATE_ON_GROUND
    assert any(m.landed_state == A.MAV_LANDED_STATE_LANDING for m in hb)


def test_throttle_ignore_keeps_the_thrust_and_the_velocity_feed_forward_is_clamped():
    """SET_ATTITUDE_TARGET with THROTTLE_IGNORE (type_mask 64) keeps the previous thrust
    (hover without one): it dropped the vehicle 1.5 m in 0.4 s when read as thrust 0.  And
    SET_POSITION_TARGET_LOCAL_NED's velocity feed-forward is clamped to MPC_XY_VEL_MAX."""
    s = Sim()
    s.take_off()
    z0 = s.v.q.x[2]
    mask = A.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | A.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE

    def rates():
        if s.v.k % 20 == 0:
            s.send(A.MAVLink_set_attitude_target_message(0, 1, 1, mask, [1, 0, 0, 0], 0, 0, 0,
                                                         0.0))

    s.run(0.3, rates)
    s.cmd(A.MAV_CMD_DO_SET_MODE, 1, PX4.MAIN_OFFBOARD)
    s.run(0.4, rates)
    assert s.acks(A.MAV_CMD_DO_SET_MODE) == [A.MAV_RESULT_ACCEPTED]
    assert s.v.fc.mode_name() == "OFFBOARD"
    assert abs(s.v.q.x[2] - z0) < 0.3, (z0, s.v.q.x[2])  # hover thrust, not a fall
    s.send(A.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, A.MAV_FRAME_LOCAL_NED, 0b110111000000, *s.v.q.x, 50.0, 0.0, 0.0, 0, 0, 0, 0, 0))
    pos, vel, _ = s.v.fc._position_target(s.v.q, s.v.q.v_I)
    assert np.hypot(vel[0], vel[1]) <= s.v.fc.params.get("MPC_XY_VEL_MAX") + 1e-9
