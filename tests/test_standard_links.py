"""The standard link's MAVLink on connections other than UDP, and signed: ``sitl companion
--mavlink`` on a serial device (a pty pair, ``os.openpty()``, at a baud rate) and on
``tcp:``, with MAVLink 2 signing (``--signing-key``) against a real ``sitl vehicle`` with
the same key; an unsigned companion against it is refused.

The vehicle speaks MAVLink over UDP only (as PX4 SITL; a flight controller's serial port
or mavlink-router's TCP server would sit where the bridge here does), so a bridge thread
of the test carries the bytes between the companion's serial device (or TCP socket) and
the vehicle's UDP link, one whole MAVLink frame per datagram, as mavlink-router does.
No video: the companion streams its hold setpoints while it waits for the leader, asks
for OFFBOARD after 1 s of them (as PX4 requires) and stops after its loss bound — enough
to show what the vehicle accepted.  Real time: the assertions are on counts, never on
wall-clock times."""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import threading
import tty
from pathlib import Path

import pytest

from vehicle_helpers import ROOT, free_port, wait_until

PY = [sys.executable, "-m", "vtrack.cli"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _frames(buf: bytearray) -> list[bytes]:
    """Cut whole MAVLink 2 frames off the front of a byte stream (length fields only)."""
    out = []
    while buf:
        i = buf.find(b"\xfd")
        if i < 0:
            buf.clear()
            break
        del buf[:i]
        if len(buf) < 3:
            break
        size = 12 + buf[1] + (13 if buf[2] & 0x01 else 0)
        if len(buf) < size:
            break
        out.append(bytes(buf[:size]))
        del buf[:size]
    return out


class Bridge:
    """A byte stream (pty master fd, or an accepted TCP socket) ⇄ the vehicle's UDP link."""

    def __init__(self, kind: str):
        self.kind = kind
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp_port = self.udp.getsockname()[1]
        self.vehicle = None  # its address, from its first datagram
        self.to_vehicle = self.to_companion = 0
        self.stop = threading.Event()
        if kind == "serial":
            self.master, slave = os.openpty()
            tty.setraw(slave)  # no echo: a fresh pty echoes what the bridge writes
            self.url = f"{os.ttyname(slave)},115200"
            self._slave = slave  # kept open: a pty without a slave fd reads EIO
            self.read = lambda: os.read(self.master, 65536)
            self.write = lambda b: os.write(self.master, b)
            self.fd = self.master
        else:
            self.srv = socket.socket()
            self.srv.bind(("127.0.0.1", 0))
            self.srv.listen(1)
            self.url = f"tcp:127.0.0.1:{self.srv.getsockname()[1]}"
            self.conn = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        buf = bytearray()
        if self.kind == "tcp":
            self.srv.settimeout(0.2)
            while not self.stop.is_set() and self.conn is None:
                try:
                    self.conn, _ = self.srv.accept()
                except socket.timeout:
                    pass
            if self.conn is None:
                return
            self.fd = self.conn.fileno()
            self.read = lambda: self.conn.recv(65536)
            self.write = self.conn.sendall
        while not self.stop.is_set():
            r, _, _ = select.select([self.fd, self.udp], [], [], 0.1)
            if self.udp in r:
                data, addr = self.udp.recvfrom(65536)
                self.vehicle = addr
                try:
                    self.write(data)
                    self.to_companion += 1
                except OSError:
                    pass
            if self.fd in r:
                try:
                    chunk = self.read()
                except OSError:
                    chunk = b""
                if not chunk:
                    continue
                buf += chunk
                for f in _frames(buf):
                    if self.vehicle is not None:
                        self.udp.sendto(f, self.vehicle)
                        self.to_vehicle += 1

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)
        self.udp.close()
        if self.kind == "serial":
            os.close(self.master)
            os.close(self._slave)
        else:
            if self.conn is not None:
                self.conn.close()
            self.srv.close()


def _reference(tmp: Path):
    from vtrack import config as scn
    from vtrack.gcs.run import _reference as render

    render(scn.load("leader-follow"), tmp)


def _fly(tmp: Path, mavlink_url: str, udp_port: int, key_vehicle, key_companion,
         duration: float = 6.0, extra=()):
    """A vehicle (UDP MAVLink to ``udp_port``) and a standard-link companion on
    ``mavlink_url``; returns (vehicle summary, companion summary, companion log)."""
    _reference(tmp)
    vcmd = PY + ["vehicle", "--scenario", "leader-follow", "--listen",
                 f"tcp/127.0.0.1:{free_port()}", "--mavlink-udp", f"127.0.0.1:{udp_port}",
                 "--start", "air", "--no-camera", "--duration", f"{duration:g}",
                 "--stats-out", str(tmp / "v.json")]
    ccmd = PY + ["companion", "--scenario", "leader-follow", "--mavlink", mavlink_url,
                 "--reference", str(tmp / "reference.png"),
                 "--intrinsics", str(tmp / "reference.yaml"), "--follow",
                 "--duration", f"{duration - 1:g}", "--vehicle-timeout", "30",
                 "--stats-out", str(tmp / "c.json"), *extra]
    if key_vehicle:
        vcmd += ["--signing-key", str(key_vehicle)]
    if key_companion:
        ccmd += ["--signing-key", str(key_companion)]
    clog = open(tmp / "c.log", "w")
    veh = subprocess.Popen(vcmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           env=ENV, text=True)
    comp = None
    try:
        comp = subprocess.Popen(ccmd, stdout=clog, stderr=subprocess.STDOUT, env=ENV)
        assert veh.wait(timeout=180) == 0, veh.stderr.read()[-2000:]
        comp.wait(timeout=60)
    finally:
        for p in (comp, veh):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        clog.close()
    log = (tmp / "c.log").read_text()
    v = json.loads((tmp / "v.json").read_text())
    c = json.loads((tmp / "c.json").read_text()) if (tmp / "c.json").exists() else None
    return v, c, log


@pytest.fixture
def key(tmp_path):
    k = tmp_path / "signing.key"
    k.write_text(os.urandom(32).hex())
    k.chmod(0o600)
    return k


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["serial", "tcp"])
def test_signed_standard_link_over_serial_and_tcp(tmp_path, key, kind):
    """The companion on a serial device at 115200 baud (a pty) or on ``tcp:``, both ends
    signing with one key: the vehicle parses every frame it gets as good (none unsigned,
    none with a bad or out-of-order signature), and takes the companion's setpoints,
    gimbal setpoints, OFFBOARD request and hover-thrust parameter read."""
    br = Bridge(kind)
    try:
        v, c, log = _fly(tmp_path, br.url, br.udp_port, key, key)
    finally:
        br.close()
    assert c is not None, log[-2000:]
    got = v["mavlink_in_types"]
    assert br.to_vehicle > 0 and br.to_companion > 0
    s = c["standard_link"]
    # (how many setpoints a real-time companion gets out depends on the machine's load)
    assert s["sent"]["SET_ATTITUDE_TARGET"] > 0
    assert got.get("SET_ATTITUDE_TARGET", 0) > 0 and got.get("GIMBAL_MANAGER_SET_ATTITUDE", 0) > 0
    asked = sum("requested OFFBOARD" in str(e[1]) for e in c["events"])
    # its OFFBOARD requests (after 1.2 s of setpoints: one unless the box is starved)
    assert got.get("COMMAND_LONG/MAV_CMD_DO_SET_MODE", 0) >= min(1, asked)
    assert got.get("PARAM_REQUEST_READ", 0) >= 1 and got.get("TIMESYNC", 0) > 0
    assert v["parser_bad"] == 0, v  # every frame signed with the key, in order, none refused
    assert s["mavlink"] == br.url and s["hover_source"] == "MPC_THR_HOVER"
    assert s["received"] > 0 and c["zenoh_loaded"] is False


@pytest.mark.slow
def test_unsigned_standard_companion_is_refused_by_a_signed_vehicle(tmp_path, key):
    """The same companion without the key, straight on UDP: the signed vehicle refuses
    every frame but its HEARTBEAT (as PX4 with a key set): no setpoint, TIMESYNC or mode
    change is taken, it never goes OFFBOARD."""
    port = free_port(socket.SOCK_DGRAM)
    # (--hover-thrust: its MPC_THR_HOVER read is refused too; it streams at once)
    v, c, log = _fly(tmp_path, f"udpin:127.0.0.1:{port}", port, key, None,
                     extra=["--hover-thrust", "0.294"])
    got = v["mavlink_in_types"]
    assert c is not None, log[-2000:]
    sent = c["standard_link"]["sent"]
    assert sent.get("SET_ATTITUDE_TARGET", 0) > 0 and sent.get("TIMESYNC", 0) > 0, sent
    assert v["parser_bad"] > 0  # the setpoints, refused unsigned
    assert set(got) <= {"HEARTBEAT"}, got
    assert not any("OFFBOARD" in str(e[1]) for e in v["events"]), v["events"]
