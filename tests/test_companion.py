"""`sitl companion` and `sitl vehicle` as separate processes over zenoh, in lockstep."""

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
from vtrack.wire.mav import Parser
from vtrack.wire.session import open_session
from vehicle_helpers import ROOT, VehicleProcess


def _true_errors(d):
    """True ‖x_CL − x_CL*‖ (m) and orientation error (rad) from a truth sample."""
    import numpy as np

    from vtrack.geometry.camera import camera_pose
    from vtrack.geometry.pantilt import R_F_C
    from vtrack.geometry.relative import leader_in_camera
    from vtrack.geometry.so3 import log_so3

    x_IC, R_IC = camera_pose(np.array(d["x_IF_I"]), np.array(d["R_I_F"]).reshape(3, 3),
                             R_F_C(d["pan"], d["tilt"]))
    x_CL, R_LC = leader_in_camera(x_IC, R_IC, np.array(d["x_IL_I"]),
                                  np.array(d["R_I_L"]).reshape(3, 3))
    return float(np.linalg.norm(x_CL - [0.0, 0.0, 10.0])), float(np.linalg.norm(log_so3(R_LC)))


def _drain(channel):
    """Every sample waiting in a zenoh FIFO channel."""
    while (smp := channel.try_recv()) is not None:
        yield smp


@pytest.mark.slow
def test_companion_follows_over_mavlink_then_hands_a_camera_failure_to_the_failsafe(tmp_path):
    """SITL rung, short: from the seed's start the companion takes OFFBOARD and the
    follower converges (ground truth); then the camera fails (SIM_CAM_FAIL = 1): the
    companion holds, stops streaming, and the vehicle's offboard-loss failsafe takes over."""
    import zenoh

    from vtrack.wire.mav import Codec, mavlink

    sc = scenario.load("leader-follow")
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp_path / "ref.png"), img)
    save_intrinsics(tmp_path / "ref.yaml", K.A, (K.width, K.height))
    fail_at, duration = 9.0, 14.5
    # the fault goes in at an exact tick: this test is a lockstep client of the vehicle
    # (as tests/test_reacquire.py), its PARAM_SET riding on its ack of the first tick at
    # or after fail_at; sent on seeing the truth it landed wherever the wall clock put it
    with VehicleProcess("--clock", "lockstep", "--start", "air", "--no-udp", "--duration",
                        str(duration), "--lockstep-clients", "2",
                        stats=tmp_path / "veh.json") as vp:
        s = open_session(connect=[vp.endpoint])
        sub = s.declare_subscriber(keys.key("mavlink/out", 1), zenoh.handlers.FifoChannel(10 ** 6))
        st = s.declare_subscriber(keys.key("companion/state", 1), zenoh.handlers.FifoChannel(10 ** 4))
        tr = s.declare_subscriber(keys.key("truth", 1), zenoh.handlers.FifoChannel(10 ** 5))
        clk = s.declare_subscriber(keys.key("clock", 1), zenoh.handlers.FifoChannel(10 ** 5))
        ack = s.declare_publisher(keys.key("clock/ack", 1), express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        comp = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "companion",
                                 "--reference", str(tmp_path / "ref.png"), "--follow", "--intrinsics",
                                 str(tmp_path / "ref.yaml"), "--lockstep", "--connect",
                                 vp.endpoint, "--stats-out", str(tmp_path / "comp.json")],
                                env=env, stderr=subprocess.PIPE, text=True)
        msgs, states, truth = [], [], []
        p = Parser()
        failed_at = None  # the sim time of the tick whose ack carried the fault
        t0 = time.time()
        try:
            last = -1
            while vp.proc.poll() is None and time.time() - t0 < 600:
                for smp in _drain(tr):
                    truth.append(json.loads(smp.payload.to_bytes()))
                for smp in _drain(sub):
                    msgs += p.feed(smp.payload.to_bytes())
                smp = clk.try_recv() if failed_at is None else None
                if smp is None:
                    time.sleep(0.001)
                    continue
                tick = json.loads(smp.payload.to_bytes())
                if tick["step"] <= last:
                    continue  # a tick re-published while the vehicle waits
                last, now = tick["step"], tick["t_ns"] * 1e-9
                packet = None
                if now >= fail_at - 1e-9:
                    failed_at = now
                    packet = Codec(255, 190).pack(mavlink.MAVLink_param_set_message(
                        1, 1, b"SIM_CAM_FAIL", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
                # applied as the ack is taken; after the fault the clock is released
                ack.put(json.dumps({"step": last, "client": "test"} |
                                   ({"until": 2 ** 62} if failed_at is not None else {})),
                        attachment=packet)
            for smp in _drain(sub):
                msgs += p.feed(smp.payload.to_bytes())
            for smp in _drain(st):
                states.append(json.loads(smp.payload.to_bytes()))
            for smp in _drain(tr):
                truth.append(json.loads(smp.payload.to_bytes()))
        finally:
            comp.send_signal(signal.SIGINT)
            comp.wait(60)
            s.close()
        assert vp.stop() == 0 and comp.returncode == 0, comp.stderr[-2000:]
    veh = json.loads((tmp_path / "veh.json").read_text())
    cst = json.loads((tmp_path / "comp.json").read_text())
    assert failed_at == pytest.approx(fail_at)
    assert veh["lockstep_timeouts"] == 0 and veh["sim_time_s"] == pytest.approx(duration)
    modes = [e[1] for e in veh["events"]]
    assert "mode OFFBOARD" in modes
    # converged before the fault: 5 m and 90° of yaw away at the start; the standing
    # offset of δ (DESIGN.md) and the leader's motion leave ≈ 0.8 m
    # the start, from the vehicle's own initial state (the first truth samples can be
    # dropped by zenoh's congestion control while a loaded CI box catches up)
    from vtrack.vehicle.vehicle_sim import VehicleSim

    start = _true_errors(VehicleSim(sc, start="air", camera=False).truth())
    late = [_true_errors(d) for d in truth if fail_at - 1.0 <= d["t"] < fail_at]
    assert start[0] > 4.5 and start[1] > 1.5
    assert truth and truth[0]["t"] < fail_at - 1.0, "no ground truth before the fault"
    assert late and max(e[0] for e in late) < 1.5 and max(e[1] for e in late) < 0.1, late[-1]
    assert any(x["mode"] == "following" for x in states if x["t"] < fail_at)
    # the companion's events reach MAVLink users (STATUSTEXT routed by the vehicle)
    texts = [(m.get_srcComponent(), m.text) for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any(c == 191 and "Vision" in t for c, t in texts)
    # camera failed: the companion holds, then stops streaming, and the vehicle's
    # offboard-loss failsafe takes over
    events = [e for e in cst["events"]]
    assert any(e[1] == "holding" and e[0] > fail_at for e in events)
    assert any(e[1] == "stopped streaming" and e[0] > fail_at for e in events)
    assert any("offboard lost" in t for _, t in texts)
    assert states and {"mode", "vision", "estimator_age_s", "setpoints"} <= set(states[-1])
