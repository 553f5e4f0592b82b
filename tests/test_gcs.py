"""``gcs`` as a user runs it (a subprocess per command) against a running ``sitl vehicle``
and ``sitl companion``: every command, and the refusal paths with their reasons."""

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.reference import save_intrinsics
from vtrack.vehicle.camera.reference import leader_reference_view
from vehicle_helpers import ROOT, VehicleProcess

ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def gcs(endpoint, *args, timeout=120):
    # ``--timeout 60``: a liveness bound (a command returns on the vehicle's HEARTBEAT and
    # its acknowledgement), not gcs's 5 s default, which a vehicle starved of CPU (both
    # cores busy) can miss at a 1 Hz HEARTBEAT; a test's own ``--timeout`` comes later
    # and wins
    p = subprocess.run([sys.executable, "-m", "vtrack.gcs.cli", "--connect", endpoint,
                        "--timeout", "60", *args],
                       env=ENV, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout.strip(), p.stderr.strip()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gcs")
    sc = scenario.load("leader-follow")
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp / "ref.png"), img)
    save_intrinsics(tmp / "ref.yaml", K.A, (K.width, K.height))
    with VehicleProcess("--clock", "realtime", "--start", "ground", "--no-udp") as vp:
        # stderr to a file: a pipe nobody reads fills (64 KiB) and blocks the companion
        log = open(tmp / "companion.log", "w")
        comp = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "companion",
                                 "--connect", vp.endpoint, "--data-dir", str(tmp)], env=ENV,
                                stderr=log, text=True)
        try:
            deadline = time.time() + 60
            while True:  # the companion answers once it is up
                rc, out, err = gcs(vp.endpoint, "status", "--json")
                if rc == 0 and json.loads(out)["companion"] is not None:
                    break
                assert time.time() < deadline, err
                time.sleep(0.5)
            yield vp.endpoint, tmp
        finally:
            comp.send_signal(signal.SIGINT)
            comp.wait(30)
            log.close()
        assert comp.returncode == 0, (tmp / "companion.log").read_text()[-2000:]


def test_status_shows_vehicle_and_companion(stack):
    ep, _ = stack
    rc, out, err = gcs(ep, "status", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["vehicle"]["mode"] == "AUTO.LOITER" and d["vehicle"]["armed"] is False
    assert len(d["vehicle"]["position_ned_m"]) == 3 and "gimbal_pan_tilt_rad" in d["vehicle"]
    assert d["companion"]["mode"] == "idle" and d["companion"]["reference"] is None
    rc, out, _ = gcs(ep, "status")
    assert rc == 0 and "AUTO.LOITER" in out and "companion: idle" in out


def test_refusals_name_their_reason(stack):
    ep, tmp = stack
    rc, _, err = gcs(ep, "follow")
    assert rc == 1 and "no reference image loaded" in err
    rc, _, err = gcs(ep, "track")
    assert rc == 1 and "no desired image sequence" in err
    # on the ground the camera sees no pattern: the frame is rejected as a reference
    rc, _, err = gcs(ep, "reference", "capture")
    assert rc == 1 and "rejected as reference" in err
    # corrupt upload: refused before anything reaches the companion
    (tmp / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(500))
    rc, _, err = gcs(ep, "reference", "load", str(tmp / "corrupt.png"), "--intrinsics",
                     str(tmp / "ref.yaml"))
    assert rc == 1 and "PNG without an IHDR chunk" in err  # its header, before any decode
    (tmp / "notimage.png").write_text("hello")
    rc, _, err = gcs(ep, "reference", "load", str(tmp / "notimage.png"), "--intrinsics",
                     str(tmp / "ref.yaml"))
    assert rc == 1 and "not a PNG or JPEG" in err
    # a valid image with no pattern in it: the companion checks features and refuses
    cv2.imwrite(str(tmp / "blank.png"), np.full((480, 640), 128, np.uint8))
    rc, _, err = gcs(ep, "reference", "load", str(tmp / "blank.png"), "--intrinsics",
                     str(tmp / "ref.yaml"))
    assert rc == 1 and "reference rejected" in err
    rc, _, err = gcs(ep, "reference", "load", str(tmp / "missing.png"))
    assert rc == 1 and "no such file" in err
    rc, _, err = gcs(ep, "sequence", "load", str(tmp))
    assert rc == 1 and "index.csv missing" in err
    rc, out, err = gcs(ep, "status", "--json")
    assert json.loads(out)["companion"]["reference"] is None  # nothing changed
    rc, _, err = gcs(ep, "record", "stop")
    assert rc == 1 and "not recording" in err


def test_unknown_vehicle_and_unreachable_endpoint(stack):
    ep, _ = stack
    rc, _, err = gcs(ep, "--sysid", "7", "--timeout", "2", "arm")
    assert rc == 1 and "no vehicle with system id 7" in err
    p = subprocess.run([sys.executable, "-m", "vtrack.gcs.cli", "--connect", "tcp/127.0.0.1:9",
                        "--timeout", "1", "status"], env=ENV, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1 and "no vehicle" in p.stderr


def test_flight_commands_and_recording(stack):
    ep, tmp = stack
    rc, out, err = gcs(ep, "disarm")  # already disarmed: accepted
    assert rc == 0, err
    rc, out, err = gcs(ep, "record", "start", "--out", str(tmp / "log"))
    assert rc == 0 and "recording to" in out, err
    rc, out, err = gcs(ep, "reference", "load", str(tmp / "ref.png"), "--intrinsics",
                       str(tmp / "ref.yaml"))
    assert rc == 0 and "d* = 10.00 m" in out, err
    rc, out, err = gcs(ep, "arm")
    assert rc == 0, err
    rc, out, err = gcs(ep, "takeoff", "3")
    assert rc == 0, err
    deadline = time.time() + 40
    while True:
        rc, out, _ = gcs(ep, "status", "--json")
        v = json.loads(out)["vehicle"]
        if v["mode"] == "AUTO.LOITER" and v["position_ned_m"][2] < -2.0:
            break
        assert time.time() < deadline, v
        time.sleep(0.5)
    rc, _, err = gcs(ep, "disarm")
    assert rc == 1 and "not landed" in err  # the vehicle's reason
    rc, out, err = gcs(ep, "hold")
    assert rc == 0, err
    rc, out, err = gcs(ep, "follow")
    assert rc == 0 and out == "following", err
    rc, out, _ = gcs(ep, "status", "--json")
    assert json.loads(out)["companion"]["mode"] != "idle"
    rc, said, err = gcs(ep, "stop")
    assert rc == 0, err
    rc, out, _ = gcs(ep, "status", "--json")
    mode = json.loads(out)["companion"]["mode"]
    # on a loaded box (real time) the follow may already have ended by the vision-loss
    # failsafe ("stopped", with its reason): then stop has nothing to stop and says so
    assert mode == "idle" or (mode == "stopped" and said == "not following"), (mode, said)
    rc, out, err = gcs(ep, "land")
    assert rc == 0, err
    rc, out, err = gcs(ep, "record", "stop")
    assert rc == 0, err
    from mcap.reader import make_reader
    with open(tmp / "log" / "flight.mcap", "rb") as f:
        topics = {c.topic for _s, c, _m in make_reader(f).iter_messages()}
    assert {"/mavlink/out", "/mavlink/in", "/camera/image", "/companion/command"} <= topics
    assert (tmp / "log" / "flight.tlog").stat().st_size > 1000
    # a recorded log is a desired sequence: accepted; but this companion flies a
    # leader-following scenario, so it will not track (tests/test_sequence.py tracks)
    rc, out, err = gcs(ep, "sequence", "load", str(tmp / "log"))
    assert rc == 0 and "sequence loaded" in out, err
    rc, _, err = gcs(ep, "track")
    assert rc == 1 and "use follow" in err
