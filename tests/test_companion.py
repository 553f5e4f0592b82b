"""`sitl companion` and `sitl vehicle` as separate processes over zenoh, in lockstep."""

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import pytest

import scenario
from autopilot.vision.reference import save_intrinsics
from simulator.camera.reference import leader_reference_view
from transport import keys
from transport.mav import Parser
from transport.session import open_session
from vehicle_helpers import ROOT, VehicleProcess


@pytest.mark.slow
def test_companion_streams_takes_offboard_and_hands_over_to_the_failsafe(tmp_path):
    import zenoh

    sc = scenario.load("leader-follow")
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp_path / "ref.png"), img)
    save_intrinsics(tmp_path / "ref.yaml", K.A, (K.width, K.height))
    with VehicleProcess("--clock", "lockstep", "--start", "air", "--no-udp", "--duration", "6",
                        stats=tmp_path / "veh.json") as vp:
        s = open_session(connect=[vp.endpoint])
        sub = s.declare_subscriber(keys.key("mavlink/out", 1), zenoh.handlers.FifoChannel(10 ** 6))
        st = s.declare_subscriber(keys.key("companion/state", 1), zenoh.handlers.FifoChannel(10 ** 4))
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        comp = subprocess.Popen([sys.executable, "-m", "simulator.cli", "companion",
                                 "--reference", str(tmp_path / "ref.png"), "--intrinsics",
                                 str(tmp_path / "ref.yaml"), "--lockstep", "--connect",
                                 vp.endpoint, "--stats-out", str(tmp_path / "comp.json")],
                                env=env, stderr=subprocess.PIPE, text=True)
        msgs, states = [], []
        p = Parser()
        t0 = time.time()
        try:
            while vp.proc.poll() is None and time.time() - t0 < 240:
                smp = sub.try_recv()
                if smp is None:
                    time.sleep(0.001)
                    continue
                msgs += p.feed(smp.payload.to_bytes())
            while (smp := sub.try_recv()) is not None:
                msgs += p.feed(smp.payload.to_bytes())
            while (smp := st.try_recv()) is not None:
                states.append(json.loads(smp.payload.to_bytes()))
        finally:
            comp.send_signal(signal.SIGINT)
            comp.wait(30)
            s.close()
        assert vp.stop() == 0 and comp.returncode == 0, comp.stderr[-2000:]
    veh = json.loads((tmp_path / "veh.json").read_text())
    cst = json.loads((tmp_path / "comp.json").read_text())
    assert veh["lockstep_timeouts"] == 0 and veh["sim_time_s"] == pytest.approx(6.0)
    # it streamed, vision ran, and OFFBOARD was asked for and granted
    assert cst["setpoints"] > 100 and cst["frames"] >= 170 and cst["vision_ok"] >= 1
    modes = [e[1] for e in veh["events"]]
    assert "mode OFFBOARD" in modes
    # the companion's events reach MAVLink users (STATUSTEXT routed by the vehicle)
    texts = [(m.get_srcComponent(), m.text) for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any(c == 191 and "Vision" in t for c, t in texts)
    # vision lost (the seed's start sweeps the pattern out of view): the companion holds,
    # then stops streaming, and the vehicle's offboard-loss failsafe takes over
    events = [e[1] for e in cst["events"]]
    assert "holding" in events and "stopped streaming" in events
    assert any("offboard lost" in t for _, t in texts)
    assert states and {"mode", "vision", "estimator_age_s", "setpoints"} <= set(states[-1])
