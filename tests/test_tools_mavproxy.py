"""MAVProxy (PyPI ``MAVProxy``), scripted, flies ``sitl vehicle`` over loopback UDP:
mode by name, arm, ``takeoff 5`` (raised to MIS_TAKEOFF_ALT as PX4 does), ``wp load`` /
``wp list`` (the mission protocol), ``rtl`` down to the auto-disarm.

MAVProxy is its own process (``--master=udpin:...``), fed its commands on stdin one at a
time, each once the previous one has shown its effect in MAVProxy's own output.  Nothing
asserts a wall time; every wait has a generous deadline."""

import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from vehicle_helpers import VehicleProcess, free_port

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy not installed")]
EARTH_R = 6378137.0


class MavProxy:
    def __init__(self, port, workdir):
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, MAVPROXY, f"--master=udpin:127.0.0.1:{port}",
             f"--state-basedir={workdir}", "--nowait"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=workdir, env=dict(os.environ, TERM="dumb"))
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def send(self, cmd):
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def wait_for(self, text, timeout=60.0, start=0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, ln in enumerate(self.lines[start:], start):
                if text in ln:
                    return i
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {text!r}; last lines:\n" +
                             "\n".join(self.lines[-40:]))

    def do(self, cmd, expect, timeout=60.0):
        n = len(self.lines)
        self.send(cmd)
        return self.wait_for(expect, timeout, start=n)

    def do_again(self, cmd, expect, tries=4, each=15.0):
        """``do`` for a command the vehicle may take twice (takeoff: PX4 accepts it again),
        sent again if its answer is not printed within ``each`` s: a UDP datagram may be
        lost (seen once under ``-n 2``: MAVProxy, starved, missed the ACK and the
        STATUSTEXT sent with it, while the takeoff itself ran)."""
        for k in range(tries):
            try:
                return self.do(cmd, expect, each)
            except AssertionError:
                if k == tries - 1:
                    raise

    def close(self):
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


# MAVProxy 1.8.75 with pymavlink 2.4.50 cannot change a PX4 vehicle's mode by name: its
# `mode NAME` (and `rtl`, `loiter`: mode names as commands) passes pymavlink's px4_map
# entry, a (base_mode, main, sub) tuple, to mavutil.set_mode, whose set_mode_px4 unpacks
# only a str; COMMAND_LONG packing then fails in MAVProxy ("required argument is not a
# float") and nothing is sent.  The same against PX4 SITL.  Until that is fixed upstream
# the test falls back to what a MAVProxy user types instead: `long DO_SET_MODE 1 MAIN SUB`.
UPSTREAM_MODE_BUG = "required argument is not a float"


def set_mode(mp, name, main, sub=0, shown=None):
    """`mode NAME` as a user types it; the `long DO_SET_MODE` fallback on the upstream bug.
    Returns True if `mode NAME` itself worked."""
    shown = shown or name
    n = len(mp.lines)
    mp.send(f"mode {name}" if name != "RTL" else "rtl")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        new = mp.lines[n:]
        if any(f"Mode {shown}" in ln for ln in new):
            return True
        if any(UPSTREAM_MODE_BUG in ln for ln in new):
            mp.do(f"long DO_SET_MODE 1 {main} {sub}", f"Mode {shown}")
            return False
        time.sleep(0.05)
    raise AssertionError(f"`mode {name}` had no effect:\n" + "\n".join(mp.lines[-30:]))


def wpl(path, home_lat, home_lon):
    """A QGC WPL 110 file (MAVProxy's `wp save` format): takeoff, two waypoints, land."""
    def ll(n, e):
        return (home_lat + math.degrees(n / EARTH_R),
                home_lon + math.degrees(e / (EARTH_R * math.cos(math.radians(home_lat)))))
    rows = [(22, 0.0, 0.0, 5.0), (16, *ll(6, 0), 5.0), (16, *ll(6, 6), 5.0),
            (21, *ll(6, 6), 0.0)]
    lines = ["QGC WPL 110"]
    for i, (cmd, lat, lon, alt) in enumerate(rows):
        lines.append("\t".join(str(v) for v in (i, 0, 3, cmd, 0, 0, 0, 0, f"{lat:.8f}",
                                                  f"{lon:.8f}", alt, 1)))
    Path(path).write_text("\n".join(lines) + "\n")
    return len(rows)


def test_mavproxy_mode_arm_takeoff_wp_rtl(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    stats = tmp_path / "stats.json"
    with VehicleProcess("--no-camera", "--mavlink-udp", f"127.0.0.1:{port}", "--speed", "2",
                        "--param", "RTL_RETURN_ALT=4", "--param", "COM_DISARM_LAND=1",
                        stats=stats) as v:
        mp = MavProxy(port, tmp_path)
        try:
            mp.wait_for("online system 1", 60)
            mp.wait_for("Mode LOITER", 30)
            set_mode(mp, "POSCTL", 3)
            set_mode(mp, "LOITER", 4, 3)
            mp.do("arm throttle", "ARMED")
            i = mp.do_again("takeoff 5", "NAV_TAKEOFF: ACCEPTED")
            mp.wait_for("Using minimum takeoff altitude", 30, start=i - 5)
            mp.wait_for("Takeoff complete", 60, start=i)
            n = wpl(tmp_path / "square.txt", 47.397742, 8.545594)
            mp.do(f"wp load {tmp_path / 'square.txt'}", f"Sent all {n} waypoints", 60)
            i = mp.do("wp list", f"Requesting {n} waypoints", 60)
            mp.wait_for(f"Saved {n} waypoints", 60, start=i)
            set_mode(mp, "RTL", 4, 5)
            mp.wait_for("DISARMED", 120)
        finally:
            mp.close()
        assert v.stop() == 0
    import json
    events = [e[1] for e in json.loads(stats.read_text())["events"]]
    assert "mode POSCTL" in events and "mode AUTO.RTL" in events
    assert any(e.startswith("disarmed (auto disarm") for e in events)


def test_pymavlink_set_mode_by_name():
    """pymavlink's own `wait_heartbeat(); set_mode("POSCTL")` (what scripts do): it picks
    PX4's encoding by the system's latest HEARTBEAT, whatever component sent it, and
    wait_heartbeat() stops at the first of a burst — so the autopilot's comes first."""
    from pymavlink import mavutil
    port = free_port(socket.SOCK_DGRAM)
    with VehicleProcess("--no-camera", "--mavlink-udp", f"127.0.0.1:{port}"):
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        try:
            for name in ("POSCTL", "LOITER", "RTL"):
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    m.wait_heartbeat(timeout=5)
                    m.set_mode(name)  # raises if pymavlink took the ArduPilot path
                    ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
                    if ack is not None and ack.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE:
                        assert ack.result == 0, (name, ack)
                        break
                else:
                    raise AssertionError(f"set_mode({name!r}) never acknowledged")
        finally:
            m.close()
