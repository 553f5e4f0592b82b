"""The vehicle's UDP link (vtrack/vehicle/vehicle_process.py UdpLink) on real loopback
sockets: a stranger's datagram never takes the telemetry away from the configured remote."""

import select
import socket

from vtrack.vehicle.vehicle_process import UdpLink


def _sock():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(5.0)
    return s


def test_the_configured_remote_keeps_its_telemetry_and_a_partner_is_answered_too():
    gcs, stranger = _sock(), _sock()
    link = UdpLink(gcs.getsockname())
    try:
        assert link.sock.getsockname()[0] == "127.0.0.1"  # loopback remote: loopback bind
        link.send(b"one")
        assert gcs.recv(100) == b"one"
        stranger.sendto(b"hello", link.sock.getsockname())
        select.select([link.sock], [], [], 5.0)  # the datagram is there (or 5 s passed)
        got = link.recv_all()
        assert got and got[0][0] == b"hello"
        link.heard(got[0][1])  # the vehicle parsed valid MAVLink from it
        link.send(b"two")
        assert gcs.recv(100) == b"two"  # still there: no redirect
        assert stranger.recv(100) == b"two"  # and the new peer is answered too
    finally:
        link.close()
        gcs.close()
        stranger.close()


def test_partners_are_bounded_and_expire():
    link = UdpLink(("127.0.0.1", 9))
    try:
        for i in range(10):
            link.heard(("127.0.0.1", 20000 + i), now=float(i))
        d = link.destinations(now=9.5)
        assert d[0] == ("127.0.0.1", 9) and len(d) == 1 + UdpLink.MAX_PARTNERS
        assert link.destinations(now=100.0) == [("127.0.0.1", 9)]
    finally:
        link.close()
