"""`sitl vehicle` as a real process, flown with pymavlink bytes over zenoh and over UDP."""

import hashlib
import json
import math
import signal

import numpy as np
import pytest

from vtrack.geometry.pantilt import R_F_C
from vtrack.vehicle.flight_control.gimbal_manager import R_C_G, R_from_quat
from vtrack.wire.client import VehicleLink
from vtrack.wire.mav import PX4, split_packets
from vtrack.wire.mav import mavlink as A
from vehicle_helpers import VehicleProcess, free_port, wait_until

ACCEPTED = A.MAV_RESULT_ACCEPTED


def sim_time(v):
    return v.recv("ATTITUDE", 10).time_boot_ms / 1000.0


def position(v):
    m = v.recv("LOCAL_POSITION_NED", 10)
    return np.array([m.x, m.y, m.z]), m.time_boot_ms / 1000.0


def wait_sim(v, dt):
    t0 = sim_time(v)
    while sim_time(v) - t0 < dt:
        pass


def heartbeat(v):
    return v.recv("HEARTBEAT", 10, cond=lambda m: m.get_srcComponent() == 1)


def fly_up(v, alt):
    assert v.set_param("MIS_TAKEOFF_ALT", alt) == pytest.approx(alt)
    assert v.command(A.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert v.command(A.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                     math.nan) == ACCEPTED
    wait_until(lambda: abs(position(v)[0][2] + alt) < 0.15 and
               v.mode_of(heartbeat(v)) == (PX4.MAIN_AUTO, PX4.AUTO_LOITER), 60, "take-off")


@pytest.mark.slow
def test_fly_over_zenoh_arm_takeoff_hold_offboard_failsafe_land():
    with VehicleProcess("--clock", "realtime", "--speed", "4", "--no-udp", "--no-camera") as vp:
        with VehicleLink.zenoh(1, connect=[vp.endpoint]) as v:
            hb = v.wait_heartbeat(20)
            assert hb.type == A.MAV_TYPE_QUADROTOR and hb.autopilot == A.MAV_AUTOPILOT_PX4
            assert v.mode_of(hb) == (PX4.MAIN_AUTO, PX4.AUTO_LOITER) and not v.armed_of(hb)
            # refusals in the wrong state, with reasons
            assert v.command(A.MAV_CMD_NAV_TAKEOFF, p7=math.nan) == \
                A.MAV_RESULT_TEMPORARILY_REJECTED
            assert v.set_mode(PX4.MAIN_OFFBOARD) == A.MAV_RESULT_TEMPORARILY_REJECTED
            assert v.command(A.MAV_CMD_DO_SET_MODE, 1, 99, 0) == A.MAV_RESULT_UNSUPPORTED
            assert v.command(31999) == A.MAV_RESULT_UNSUPPORTED

            fly_up(v, 5.0)
            assert v.command(A.MAV_CMD_COMPONENT_ARM_DISARM, 0) == A.MAV_RESULT_DENIED
            # hold within 0.2 m for 3 s of sim time
            p0, t0 = position(v)
            worst, t = 0.0, t0
            while t - t0 < 3.0:
                p, t = position(v)
                worst = max(worst, float(np.linalg.norm(p - np.array([p0[0], p0[1], -5.0]))))
            assert worst < 0.2

            # offboard: stream body rates + hover thrust with a yaw rate
            hover = 0.6 * 9.81 / 20.0
            for _ in range(40):
                v.rates_setpoint(0.0, 0.0, 0.5, hover)
                wait_sim(v, 0.04)
            assert v.set_mode(PX4.MAIN_OFFBOARD) == ACCEPTED
            yaw0 = v.recv("ATTITUDE").yaw
            for _ in range(40):
                v.rates_setpoint(0.0, 0.0, 0.5, hover)
                wait_sim(v, 0.04)
            att = v.recv("ATTITUDE")
            assert att.yawspeed == pytest.approx(0.5, abs=0.08)
            assert math.remainder(att.yaw - yaw0, 2 * math.pi) > 0.4
            # the heartbeat says OFFBOARD while we stream (queued older ones may not: keep
            # streaming so the loss failsafe cannot fire while we wait, however slow)
            seen, t_end = None, sim_time(v) + 5.0
            while seen is None and sim_time(v) < t_end:
                v.rates_setpoint(0.0, 0.0, 0.5, hover)
                try:
                    hb = v.recv("HEARTBEAT", 0.05, cond=lambda m: m.get_srcComponent() == 1)
                    if v.mode_of(hb) == (PX4.MAIN_OFFBOARD, 0):
                        seen = hb
                except TimeoutError:
                    pass
            assert seen is not None, "no OFFBOARD heartbeat within 5 s of sim time"
            # stop streaming: hold within 1.5 s of sim time, with a STATUSTEXT
            t_stop = sim_time(v)
            st = v.recv("STATUSTEXT", 10, cond=lambda m: "offboard lost" in m.text)
            hb = heartbeat(v)
            assert v.mode_of(hb) == (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
            assert sim_time(v) - t_stop < 1.5 + 0.3 and "Failsafe" in st.text

            # land and auto-disarm
            assert v.command(A.MAV_CMD_NAV_LAND) == ACCEPTED
            wait_until(lambda: not v.armed_of(heartbeat(v)), 60, "auto-disarm after landing")
            assert abs(position(v)[0][2]) < 0.05
        assert vp.stop(signal.SIGTERM) == 0


@pytest.mark.slow
def test_fly_over_udp_and_answer_whoever_replies():
    port = free_port(__import__("socket").SOCK_DGRAM)
    with VehicleProcess("--clock", "realtime", "--speed", "4", "--no-camera",
                        "--mavlink-udp", f"127.0.0.1:{port}") as vp:
        with VehicleLink.udp(1, bind=("127.0.0.1", port)) as v:
            hb = v.wait_heartbeat(20)
            assert v.mode_of(hb) == (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
            fly_up(v, 2.5)
            assert v.armed_of(heartbeat(v))
            assert v.command(A.MAV_CMD_NAV_LAND) == ACCEPTED
            wait_until(lambda: not v.armed_of(heartbeat(v)), 60, "auto-disarm")
        assert vp.stop() == 0
    assert '"mavlink_in_udp"' in vp.stderr


def _pan_tilt(q):
    R = R_from_quat(q) @ R_C_G.T  # R_F_C
    return math.atan2(R[2, 1], R[1, 1]), math.atan2(R[0, 2], R[0, 0])


@pytest.mark.slow
def test_gimbal_rate_command_moves_the_gimbal_and_status_shows_it():
    with VehicleProcess("--clock", "realtime", "--speed", "2", "--no-udp", "--no-camera") as vp:
        with VehicleLink.zenoh(1, connect=[vp.endpoint]) as v:
            v.wait_heartbeat(20)
            st = v.recv("GIMBAL_DEVICE_ATTITUDE_STATUS", 10)
            assert st.get_srcComponent() == A.MAV_COMP_ID_GIMBAL
            assert _pan_tilt(st.q) == pytest.approx((0.0, 0.0), abs=1e-6)
            # pitch the optical axis from down towards forward: tilt rate 0.4 rad/s
            for _ in range(60):
                v.gimbal_rates(0.0, 0.4, 0.0)
                wait_sim(v, 0.02)
            st = v.recv("GIMBAL_DEVICE_ATTITUDE_STATUS")
            pan, tilt = _pan_tilt(st.q)
            assert abs(pan) < 1e-3 and tilt > 0.3
            assert st.angular_velocity_y == pytest.approx(0.4, abs=1e-6)
            # then a pan rate (roll axis)
            for _ in range(40):
                v.gimbal_rates(-0.3, 0.0, 0.0)
                wait_sim(v, 0.02)
            pan2, _ = _pan_tilt(v.recv("GIMBAL_DEVICE_ATTITUDE_STATUS").q)
            assert pan2 < -0.15
            np.testing.assert_allclose(R_from_quat(st.q) @ R_C_G.T, R_F_C(pan, tilt), atol=1e-6)
            # gimbal manager information on request, from the gimbal component
            assert v.command(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION
                             ) == ACCEPTED
            info = v.recv("GIMBAL_MANAGER_INFORMATION", 5)
            assert info.gimbal_device_id == A.MAV_COMP_ID_GIMBAL
            # angle command: pitch −60° (30° from straight down, towards forward)
            assert v.command(A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -60.0, 0.0, math.nan,
                             math.nan) == ACCEPTED
            wait_sim(v, 2.0)
            pan, tilt = _pan_tilt(v.recv("GIMBAL_DEVICE_ATTITUDE_STATUS").q)
            assert tilt == pytest.approx(math.radians(30), abs=0.02) and abs(pan) < 0.02
        assert vp.stop() == 0


def _lockstep_run(tmp_path, name):
    """Run 3 s of sim time in lockstep, acking every tick, arming and taking off at tick 50."""
    import zenoh

    from vtrack.wire import keys
    from vtrack.wire.session import open_session

    with VehicleProcess("--clock", "lockstep", "--no-udp", "--duration", "3",
                        "--camera-rate", "10") as vp:
        s = open_session(connect=[vp.endpoint])
        try:
            out, frames, metas = [], [], []
            sub_out = s.declare_subscriber(keys.key("mavlink/out", 1), zenoh.handlers.FifoChannel(10 ** 6))
            sub_cam = s.declare_subscriber(keys.key("camera/jpeg", 1), zenoh.handlers.FifoChannel(10 ** 4))
            sub_clk = s.declare_subscriber(keys.key("clock", 1), zenoh.handlers.FifoChannel(10 ** 5))
            link = VehicleLink.zenoh(1, session=s)
            # BLOCK, as every client of the vehicle's: under DROP an ack sent right behind
            # the two commands was now and then dropped by zenoh (≈ 0.4 % of acks in a
            # loopback test) and the run stopped at step 50 for lack of it
            ack = s.declare_publisher(keys.key("clock/ack", 1), express=True,
                                      priority=zenoh.Priority.INTERACTIVE_HIGH,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            n, last = 0, -1
            while vp.proc.poll() is None:
                smp = sub_clk.try_recv()
                if smp is None:
                    continue
                d = json.loads(smp.payload.to_bytes())
                if d["step"] <= last:
                    continue  # a re-published tick already answered
                last = d["step"]
                if d["step"] == 50:
                    link.send(A.MAVLink_command_long_message(1, 1, A.MAV_CMD_COMPONENT_ARM_DISARM,
                                                             0, 1, 0, 0, 0, 0, 0, 0))
                    link.send(A.MAVLink_command_long_message(1, 1, A.MAV_CMD_NAV_TAKEOFF, 0, 0, 0,
                                                             0, 0, 0, 0, math.nan))
                # a holder ("until" the next step): waited for at its own tick also in
                # pipelined lockstep (the default), so what it sent on mavlink/in before
                # this ack applies at this tick (docs/MAVLINK.md, Clock modes)
                ack.put(json.dumps({"step": d["step"], "client": "test",
                                    "until": d["step"] + 1}))
                n += 1
            vp.stop()
            while (smp := sub_out.try_recv()) is not None:
                if smp.attachment is not None and smp.attachment.to_bytes() == b"0":
                    # tick 0's: published once, before this session may have subscribed
                    # (the vehicle starts its clock as soon as its session is open), so
                    # one run has them and the next not
                    continue
                out += split_packets(smp.payload.to_bytes())  # a sample: a step's packets
            while (smp := sub_cam.try_recv()) is not None:
                frames.append(smp.payload.to_bytes())
                metas.append(smp.attachment.to_bytes())
        finally:
            s.close()
    _lockstep_run.metas = metas
    return n, out, frames


@pytest.mark.slow
def test_lockstep_runs_are_byte_identical(tmp_path):
    n1, out1, fr1 = _lockstep_run(tmp_path, "a")
    n2, out2, fr2 = _lockstep_run(tmp_path, "b")
    assert n1 == n2 == 300
    assert len(out1) > 1400 and len(fr1) == 30  # ~515 packets per sim second
    h = lambda xs: hashlib.sha256(b"".join(xs)).hexdigest()  # noqa: E731
    assert h(out1) == h(out2)
    assert h(fr1) == h(fr2)
    # frames: at the configured rate, stamped in sim time, decodable, with metadata
    import cv2

    from vtrack.vehicle.camera.sensor import FrameMeta
    metas = [FrameMeta.from_json(m) for m in _lockstep_run.metas]
    assert [m.seq for m in metas] == list(range(30))
    np.testing.assert_allclose(np.diff([m.t_exposure_s for m in metas]), 0.1, atol=1e-9)
    img = cv2.imdecode(np.frombuffer(fr2[5], np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (metas[5].height, metas[5].width) == (480, 640)
    # the commands took effect: the run contains an ARM ack and a climb
    from vtrack.wire.mav import Parser
    p = Parser()
    msgs = [m for b in out1 for m in p.feed(b)]
    assert any(m.get_type() == "COMMAND_ACK" and m.result == ACCEPTED for m in msgs)
    assert min(m.z for m in msgs if m.get_type() == "LOCAL_POSITION_NED") < -0.5


@pytest.mark.slow
def test_sigint_stops_cleanly_and_reports(tmp_path):
    stats = tmp_path / "stats.json"
    vp = VehicleProcess("--clock", "realtime", "--no-udp", stats=stats)
    with VehicleLink.zenoh(1, connect=[vp.endpoint]) as v:
        v.wait_heartbeat(20)
    assert vp.stop(signal.SIGINT) == 0
    s = json.loads(stats.read_text())
    assert s["sim_time_s"] > 0 and s["mode"] == "AUTO.LOITER"


@pytest.mark.slow
def test_bad_command_line_is_a_clear_error():
    import subprocess
    import sys

    from vehicle_helpers import ROOT
    r = subprocess.run([sys.executable, "-m", "vtrack.cli", "vehicle", "--scenario", "nope"],
                       capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)}, timeout=60)
    assert r.returncode == 2 and "no scenario named 'nope'" in r.stderr
