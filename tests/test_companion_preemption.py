"""The pilot always wins, with real processes: ``sitl vehicle`` in lockstep, ``sitl companion``
following, and this test as the ground station and a second lockstep client, so the
command goes in at a chosen sim time and everything is judged in sim time."""

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.reference import save_intrinsics
from vtrack.vehicle.camera.reference import leader_reference_view
from vtrack.wire import keys
from vtrack.wire.mav import PX4, Codec, Parser, mavlink
from vtrack.wire.session import open_session
from vehicle_helpers import ROOT, VehicleProcess

T_CMD, DURATION = 3.0, 9.0  # sim s: the pilot's command, the end of the flight


def _command(name):
    if name == "hold":
        return mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            PX4.MAIN_AUTO, PX4.AUTO_LOITER, 0, 0, 0, 0)
    return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_NAV_LAND, 0,
                                                0, 0, 0, float("nan"), float("nan"),
                                                float("nan"), float("nan"))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hold", "land"])
def test_after_gcs_hold_or_land_the_vehicle_never_returns_to_offboard(tmp_path, name):
    import zenoh

    sc = scenario.load("leader-follow")
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp_path / "ref.png"), img)
    save_intrinsics(tmp_path / "ref.yaml", K.A, (K.width, K.height))
    with VehicleProcess("--clock", "lockstep", "--lockstep-clients", "2", "--start", "air",
                        "--no-udp", "--duration", str(DURATION),
                        stats=tmp_path / "veh.json") as vp:
        s = open_session(connect=[vp.endpoint])
        out = s.declare_subscriber(keys.key("mavlink/out", 1), zenoh.handlers.FifoChannel(10 ** 6))
        st = s.declare_subscriber(keys.key("companion/state", 1),
                                  zenoh.handlers.FifoChannel(10 ** 4))
        clk = s.declare_subscriber(keys.key("clock", 1), zenoh.handlers.FifoChannel(10 ** 5))
        ack = s.declare_publisher(keys.key("clock/ack", 1), express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        pub = s.declare_publisher(keys.key("mavlink/in", 1))
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        comp = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "companion", "--reference",
                                 str(tmp_path / "ref.png"), "--intrinsics",
                                 str(tmp_path / "ref.yaml"), "--follow", "--lockstep",
                                 "--connect", vp.endpoint, "--stats-out",
                                 str(tmp_path / "comp.json")],
                                env=env, stderr=subprocess.PIPE, text=True)
        p, msgs, states = Parser(), [], []
        sent = False
        wall0 = time.time()
        try:
            while vp.proc.poll() is None and time.time() - wall0 < 600:
                while (smp := out.try_recv()) is not None:
                    msgs += p.feed(smp.payload.to_bytes())
                while (smp := st.try_recv()) is not None:
                    states.append(json.loads(smp.payload.to_bytes()))
                smp = clk.try_recv()
                if smp is None or sent:
                    time.sleep(0.001)
                    continue
                tick = json.loads(smp.payload.to_bytes())
                if tick["t_ns"] * 1e-9 < T_CMD - 1e-9:
                    ack.put(json.dumps({"step": tick["step"], "client": "test"}))
                    continue
                # the clock waits for this client at T_CMD: the command goes in first, then
                # the clock is released for the rest of the flight
                pub.put(Codec(255, 190).pack(_command(name)))
                ack.put(json.dumps({"step": tick["step"], "client": "test", "until": 2 ** 62}))
                sent = True
            while (smp := out.try_recv()) is not None:
                msgs += p.feed(smp.payload.to_bytes())
            while (smp := st.try_recv()) is not None:
                states.append(json.loads(smp.payload.to_bytes()))
        finally:
            comp.send_signal(signal.SIGINT)
            comp.wait(60)
            s.close()
        assert vp.stop() == 0 and comp.returncode == 0, comp.stderr[-2000:]
    veh = json.loads((tmp_path / "veh.json").read_text())
    cst = json.loads((tmp_path / "comp.json").read_text())
    assert sent and veh["lockstep_timeouts"] == 0
    assert veh["sim_time_s"] == pytest.approx(DURATION)
    modes = [(t, e) for t, e in veh["events"] if e.startswith("mode ")]
    # engaged once, before the command; after it, never OFFBOARD again
    offboard = [t for t, e in modes if e == "mode OFFBOARD"]
    assert len(offboard) == 1 and offboard[0] < T_CMD, modes
    t_pilot = next(t for t, e in modes if t >= T_CMD)
    assert t_pilot == pytest.approx(T_CMD, abs=0.05)
    assert DURATION - t_pilot > 5.0  # several simulated seconds watched
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.target_system == 255]
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    t_now, hb_after = 0.0, []  # the vehicle's heartbeats after the command, by sim time
    for m in msgs:
        if m.get_type() == "ODOMETRY":
            t_now = m.time_usec * 1e-6
        elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and \
                t_now > t_pilot + 0.01:
            hb_after.append(PX4.decode(m.custom_mode)[0])
    assert len(hb_after) >= 5 and PX4.MAIN_OFFBOARD not in hb_after, hb_after
    # the companion: preempted, said so, streamed nothing more and asked for nothing
    assert cst["mode"] == "preempted" and "by 255/190" in cst["preempted"], cst
    assert states and states[-1]["mode"] == "preempted" and not states[-1]["streaming"]
    events = [e for _t, e in cst["events"]]
    assert events.count("requested OFFBOARD") == 1
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191]
    assert any(t.startswith("Preempted:") for t in texts), texts


@pytest.mark.slow
def test_a_stopped_and_resumed_companion_never_reengages(tmp_path):
    """SIGSTOP of a following companion for 3 s of sim time (a real-time vehicle, whose
    offboard-loss failsafe holds after COM_OF_LOSS_T), then SIGCONT: for the next 5 sim s
    the vehicle is never in OFFBOARD again and the companion says it was preempted."""
    import zenoh

    sc = scenario.load("leader-follow")
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp_path / "ref.png"), img)
    save_intrinsics(tmp_path / "ref.yaml", K.A, (K.width, K.height))
    with VehicleProcess("--clock", "realtime", "--start", "air", "--no-udp",
                        stats=tmp_path / "veh.json") as vp:
        s = open_session(connect=[vp.endpoint])
        out = s.declare_subscriber(keys.key("mavlink/out", 1), zenoh.handlers.FifoChannel(10 ** 6))
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        # --loss-stop 10: the 3 s without vision must not end the follow before the
        # preemption rule is what decides
        comp = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "companion", "--reference",
                                 str(tmp_path / "ref.png"), "--intrinsics",
                                 str(tmp_path / "ref.yaml"), "--follow", "--connect",
                                 vp.endpoint, "--control-rate", "100", "--telemetry-rate",
                                 "250", "--loss-stop", "10", "--stats-out",
                                 str(tmp_path / "comp.json")],
                                env=env, stderr=subprocess.PIPE, text=True)
        p = Parser()
        t_sim, phase, marks, hb = 0.0, "engage", {}, []
        wall0 = time.time()
        try:
            while phase != "done" and time.time() - wall0 < 600 and vp.proc.poll() is None:
                smp = out.try_recv()
                if smp is None:
                    time.sleep(0.002)
                    continue
                for m in p.feed(smp.payload.to_bytes()):
                    if m.get_type() == "ODOMETRY":
                        t_sim = m.time_usec * 1e-6
                    elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                        hb.append((t_sim, PX4.decode(m.custom_mode)[0]))
                if phase == "engage" and hb and hb[-1][1] == PX4.MAIN_OFFBOARD:
                    comp.send_signal(signal.SIGSTOP)
                    phase, marks["stop"] = "stopped", t_sim
                elif phase == "stopped" and t_sim - marks["stop"] >= 3.0:
                    comp.send_signal(signal.SIGCONT)
                    phase, marks["cont"] = "watch", t_sim
                elif phase == "watch" and t_sim - marks["cont"] >= 5.0:
                    phase = "done"
        finally:
            comp.send_signal(signal.SIGCONT)
            comp.send_signal(signal.SIGINT)
            comp.wait(60)
            s.close()
        assert phase == "done", (phase, t_sim, comp.stderr[-2000:] if comp.poll() else "")
        assert vp.stop() == 0 and comp.returncode == 0, comp.stderr[-2000:]
    veh = json.loads((tmp_path / "veh.json").read_text())
    cst = json.loads((tmp_path / "comp.json").read_text())
    modes = [(t, e) for t, e in veh["events"] if e.startswith("mode ")]
    assert [e for _t, e in modes].count("mode OFFBOARD") == 1, modes
    assert any("offboard lost" in e and marks["stop"] < t <= marks["cont"]
               for t, e in modes), modes  # the vehicle's failsafe held it
    after = [m for t, m in hb if t > marks["cont"]]
    assert len(after) >= 4 and PX4.MAIN_OFFBOARD not in after, hb
    assert cst["mode"] == "preempted" and "AUTO.LOITER" in cst["preempted"], cst
    assert [e for _t, e in cst["events"]].count("requested OFFBOARD") == 1
