"""``gcs``'s PX4 commands as a user runs them (a subprocess per command) against a running
``sitl vehicle``: mission upload of a QGroundControl .plan and download, param
get/set/list, mode by name, goto, mission start, rtl."""

import subprocess
import sys
import time

import pytest

from vehicle_helpers import ROOT, VehicleProcess

pytestmark = pytest.mark.slow
PLAN = ROOT / "docs" / "examples" / "square.plan"


def gcs(endpoint, *args, timeout=120):
    # ``--timeout 60``: a liveness bound (each command returns on its HEARTBEAT and its
    # acknowledgement), not gcs's 5 s default: the first command waits for the vehicle to
    # start, and a starved vehicle (both cores busy) can be seconds between HEARTBEATs
    p = subprocess.run([sys.executable, "-m", "vtrack.gcs.cli", "--connect", endpoint,
                        "--timeout", "60", *args],
                       capture_output=True, text=True, timeout=timeout,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    return p.returncode, p.stdout.strip(), p.stderr.strip()


def test_gcs_px4_commands():
    with VehicleProcess("--no-camera", "--no-udp", "--speed", "3") as v:
        ep = v.endpoint
        rc, out, err = gcs(ep, "param", "get", "RTL_RETURN_ALT")
        assert rc == 0 and out == "RTL_RETURN_ALT = 60", (out, err)
        assert gcs(ep, "param", "set", "RTL_RETURN_ALT", "5")[1] == "RTL_RETURN_ALT = 5"
        rc, out, err = gcs(ep, "param", "set", "RTL_RETURN_ALT", "-5")
        assert rc == 1 and "refused" in err
        rc, out, _ = gcs(ep, "param", "list")
        assert rc == 0 and "MPC_THR_HOVER = " in out and len(out.splitlines()) > 20
        rc, out, err = gcs(ep, "mission", "upload", str(PLAN))
        assert rc == 0 and out.startswith("uploaded ") and "mission item" in out, (out, err)
        rc, out, _ = gcs(ep, "mission", "download")
        assert rc == 0 and len(out.splitlines()) >= 3
        rc, out, err = gcs(ep, "mode", "posctl")
        assert rc == 0 and out == "mode POSCTL", err
        rc, _, err = gcs(ep, "mode", "acro")
        assert rc == 1 and "unknown mode" in err
        assert gcs(ep, "arm")[0] == 0
        assert gcs(ep, "takeoff", "3")[0] == 0
        # "Go to location" is refused until the vehicle is off the ground (PX4's "not
        # flying"): asked again until it is taken, not after a fixed sleep
        deadline = time.monotonic() + 120  # a liveness bound only
        while True:
            rc, out, err = gcs(ep, "goto", "47.39778", "8.5456", "4")
            if rc == 0:
                break
            assert rc == 1 and "not flying" in err and time.monotonic() < deadline, (out, err)
            time.sleep(0.2)
        assert out.startswith("going to"), (out, err)
        rc, out, err = gcs(ep, "rtl")
        assert rc == 0, err
        rc, out, err = gcs(ep, "mission", "start")
        assert rc == 0 and "mission started" in out, err
        v.stop()
    assert "mode AUTO.RTL" in v.stderr and "mode AUTO.MISSION" in v.stderr
