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
to show what the vehicle accepted.  Real time, so nothing is timed: the vehicle runs
under a long bound, the test watches (with pymavlink) what the bridge carries to it, and
SIGINTs the companion, then the vehicle, once what it checks has gone by (both write their
summaries on SIGINT).  The assertions are on counts, never on wall-clock times."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import tty
from collections import Counter
from pathlib import Path

import pytest

from pymavlink.dialects.v20 import common as mavlink2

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
    """A byte stream (pty master fd, or an accepted TCP socket), or a second UDP socket
    (``udp``: the companion on ``udpin:``), ⇄ the vehicle's UDP link.  ``carried`` counts
    what went to the vehicle by message name, COMMAND_LONGs by ``COMMAND_LONG/<command>``
    (decoded by pymavlink; a signed frame decodes without the key, unverified)."""

    def __init__(self, kind: str):
        self.kind = kind
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp_port = self.udp.getsockname()[1]
        self.vehicle = None  # its address, from its first datagram
        self.to_vehicle = self.to_companion = 0
        self.carried: Counter = Counter()
        self._mav = mavlink2.MAVLink(None)
        self.stop = threading.Event()
        if kind == "udp":
            self.comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.comp.bind(("127.0.0.1", 0))
            port = free_port(socket.SOCK_DGRAM)
            self.url = f"udpin:127.0.0.1:{port}"
            self.read = lambda: self.comp.recv(65536)
            self.write = lambda b: self.comp.sendto(b, ("127.0.0.1", port))
            self.fd = self.comp
        elif kind == "serial":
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
                        self._count(f)

    def _count(self, frame: bytes):
        try:
            m = self._mav.decode(bytearray(frame))
        except Exception:  # (pymavlink's MAVError, or a struct error): not counted
            return
        name = m.get_type()
        self.carried[name] += 1
        if name == "COMMAND_LONG":
            self.carried[f"COMMAND_LONG/{m.command}"] += 1

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)
        self.udp.close()
        if self.kind == "serial":
            os.close(self.master)
            os.close(self._slave)
        elif self.kind == "udp":
            self.comp.close()
        else:
            if self.conn is not None:
                self.conn.close()
            self.srv.close()


def _reference(tmp: Path):
    from vtrack import config as scn
    from vtrack.gcs.run import _reference as render

    render(scn.load("leader-follow"), tmp)


def _fly(tmp: Path, br: Bridge, key_vehicle, key_companion, until, extra=()):
    """A vehicle (UDP MAVLink to the bridge) and a standard-link companion on the bridge's
    other end, until ``until(br.carried)`` holds (within a bound of 150 s; real time):
    SIGINT the companion, then the vehicle.  Returns (vehicle summary, companion summary,
    companion log)."""
    _reference(tmp)
    vcmd = PY + ["vehicle", "--scenario", "leader-follow", "--listen",
                 f"tcp/127.0.0.1:{free_port()}", "--mavlink-udp", f"127.0.0.1:{br.udp_port}",
                 "--start", "air", "--no-camera", "--duration", "300",
                 "--stats-out", str(tmp / "v.json")]
    ccmd = PY + ["companion", "--scenario", "leader-follow", "--mavlink", br.url,
                 "--reference", str(tmp / "reference.png"),
                 "--intrinsics", str(tmp / "reference.yaml"), "--follow",
                 "--vehicle-timeout", "30", "--stats-out", str(tmp / "c.json"), *extra]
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
        try:
            wait_until(lambda: until(br.carried) or comp.poll() is not None
                       or veh.poll() is not None, 150, "the companion's messages", step=0.05)
        except AssertionError as e:
            raise AssertionError(f"{e}; carried to the vehicle {dict(br.carried)}") from None
        finally:
            for p in (comp, veh):  # the companion first: it stops streaming, then the vehicle
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
                    p.wait(timeout=60)
        assert veh.returncode == 0, veh.stderr.read()[-2000:]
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
    mode = mavlink2.MAV_CMD_DO_SET_MODE
    at_mode = []

    def until(n):  # its parameter read, TIMESYNC, gimbal setpoints and OFFBOARD request
        # (after 1 s of setpoints) carried, and 10 setpoints more after that request
        if not at_mode and n[f"COMMAND_LONG/{mode}"] and n["PARAM_REQUEST_READ"] \
                and n["TIMESYNC"] and n["GIMBAL_MANAGER_SET_ATTITUDE"]:
            at_mode.append(n["SET_ATTITUDE_TARGET"])
        return bool(at_mode) and n["SET_ATTITUDE_TARGET"] >= at_mode[0] + 10

    br = Bridge(kind)
    try:
        v, c, log = _fly(tmp_path, br, key, key, until)
    finally:
        br.close()
    assert c is not None, log[-2000:]
    assert at_mode, (dict(br.carried), log[-2000:])
    got = v["mavlink_in_types"]
    assert br.to_vehicle > 0 and br.to_companion > 0
    s = c["standard_link"]
    assert s["sent"]["SET_ATTITUDE_TARGET"] >= at_mode[0] + 10
    assert got.get("SET_ATTITUDE_TARGET", 0) > 0 and got.get("GIMBAL_MANAGER_SET_ATTITUDE", 0) > 0
    assert got.get("COMMAND_LONG/MAV_CMD_DO_SET_MODE", 0) >= 1
    assert got.get("PARAM_REQUEST_READ", 0) >= 1 and got.get("TIMESYNC", 0) > 0
    assert v["parser_bad"] == 0, v  # every frame signed with the key, in order, none refused
    assert s["mavlink"] == br.url and s["hover_source"] == "MPC_THR_HOVER"
    assert s["received"] > 0 and c["zenoh_loaded"] is False


@pytest.mark.slow
def test_unsigned_standard_companion_is_refused_by_a_signed_vehicle(tmp_path, key):
    """The same companion without the key, on UDP: the signed vehicle refuses
    every frame but its HEARTBEAT (as PX4 with a key set): no setpoint, TIMESYNC or mode
    change is taken, it never goes OFFBOARD."""
    # (--hover-thrust: its MPC_THR_HOVER read is refused too; it streams at once)
    br = Bridge("udp")
    try:
        v, c, log = _fly(tmp_path, br, key, None,
                         lambda n: n["SET_ATTITUDE_TARGET"] >= 10 and n["TIMESYNC"],
                         extra=["--hover-thrust", "0.294"])
    finally:
        br.close()
    got = v["mavlink_in_types"]
    assert c is not None, log[-2000:]
    assert br.carried["SET_ATTITUDE_TARGET"] >= 10, dict(br.carried)
    sent = c["standard_link"]["sent"]
    assert sent.get("SET_ATTITUDE_TARGET", 0) > 0 and sent.get("TIMESYNC", 0) > 0, sent
    assert v["parser_bad"] > 0  # the setpoints, refused unsigned
    assert set(got) <= {"HEARTBEAT"}, got
    assert not any("OFFBOARD" in str(e[1]) for e in v["events"]), v["events"]
