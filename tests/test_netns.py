"""Vehicle and companion on separate networks, through a zenoh router (issue 16, item 4).

Two Linux network namespaces, each joined to this one by a veth pair only: the vehicle in
A, the companion in B, ``sitl router`` here listening on both links.  A and B have no route
to each other, so every camera frame the companion counts and every telemetry sample
crossed the router.  Skipped where namespaces cannot be made (needs CAP_NET_ADMIN)."""

import itertools
import os
import select
import signal
import subprocess
import sys
import time

import pytest

from vehicle_helpers import ROOT, free_port

ENV = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1")
_USES = itertools.count()


def _ip(*args, ns=None, check=True):
    cmd = (["ip", "netns", "exec", ns, "ip"] if ns else ["ip"]) + list(args)
    return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=10)


@pytest.fixture
def two_networks():
    """({"a": ns, "b": ns}, {"a": router address on A's link, "b": ... on B's})."""
    # a fresh tag per use: the kernel removes a deleted namespace's veth pair
    # asynchronously, so the next test must not reuse the names (EEXIST)
    n = next(_USES)
    tag = f"{os.getpid() % 10000}{n % 10}"
    net = 100 + (os.getpid() + n) % 100
    names = {"a": f"vt{tag}a", "b": f"vt{tag}b"}
    made = []
    try:
        for i, (side, ns) in enumerate(names.items(), start=1):
            if _ip("netns", "add", ns, check=False).returncode != 0:
                pytest.skip("cannot create network namespaces here (ip netns add failed)")
            made.append(ns)
            host, peer = f"vt{tag}{side}0", f"vt{tag}{side}1"
            _ip("link", "add", host, "type", "veth", "peer", "name", peer)
            _ip("link", "set", peer, "netns", ns)
            _ip("addr", "add", f"10.{net}.{i}.1/24", "dev", host)
            _ip("link", "set", host, "up")
            _ip("addr", "add", f"10.{net}.{i}.2/24", "dev", peer, ns=ns)
            _ip("link", "set", peer, "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)
        yield names, {"a": f"10.{net}.1.1", "b": f"10.{net}.2.1"}, f"10.{net}.2.2"
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)  # its veth end goes with it
        for side in names:
            _ip("link", "del", f"vt{tag}{side}0", check=False)  # if not gone already


def _start(cmd, ns=None):
    full = (["ip", "netns", "exec", ns] if ns else []) + [sys.executable, "-m", "vtrack.cli"] + cmd
    return subprocess.Popen(full, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _stop(p):
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        return p.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


@pytest.mark.slow
# one at a time under ``make test`` (``-n 2 --dist loadfile``: a file's tests on one
# worker): two workers' subnets 10.{net}, drawn from their pids and a count, could meet
@pytest.mark.parametrize("mode", ["client", "peer"])
def test_vehicle_and_companion_in_separate_namespaces_through_a_router(two_networks, mode,
                                                                        tmp_path):
    """``client``: vehicle and companion in zenoh client mode (``--zenoh-config`` with
    ``mode: "client"``, as docs/examples/zenoh/client-*.json5): all traffic through the
    router.  ``peer`` (the default mode) is recorded as it behaves: the router carries a
    ground station's query to the companion, but the peers, which learn each other's
    addresses by gossip and expect to meet directly, never hear each other."""
    from vtrack.gcs.client import GroundStation
    from vtrack.wire.session import open_session

    ns, router_ip, b_addr = two_networks
    port = free_port()
    # A cannot reach B: no route between the two networks but through the router's host
    probe = subprocess.run(["ip", "netns", "exec", ns["a"], sys.executable, "-c",
                            f"import socket\ntry:\n socket.create_connection(('{b_addr}', 9), 2)"
                            "\nexcept OSError as e: print(type(e).__name__, e.errno)"],
                           capture_output=True, text=True, timeout=20)
    assert "Error" in probe.stdout, probe.stdout + probe.stderr
    ep = {s: f"tcp/{router_ip[s]}:{port}" for s in ("a", "b")}
    zc = []
    if mode == "client":
        (tmp_path / "client.json5").write_text('{ mode: "client" }\n')
        zc = ["--zenoh-config", str(tmp_path / "client.json5")]
    router = _start(["router", "--listen", ep["a"], "--listen", ep["b"]])
    procs = [router]
    session = None
    try:
        ready, _, _ = select.select([router.stderr], [], [], 30)
        line = router.stderr.readline() if ready else ""
        assert "listening on" in line, line
        procs.append(_start(["vehicle", "--connect", ep["a"], "--start", "air", "--no-udp",
                             "--duration", "120"] + zc, ns=ns["a"]))
        procs.append(_start(["companion", "--connect", ep["b"]] + zc, ns=ns["b"]))
        session = open_session(connect=[ep["a"]], mode="client")
        gs = GroundStation(session=session, sysid=1, timeout=10.0)
        hb = gs.wait_vehicle(30)
        assert hb.get_srcSystem() == 1
        deadline = time.monotonic() + 60
        state = None
        while time.monotonic() < deadline:
            state = gs.companion_state()  # the companion in B, its frames from A
            if state is not None and state.frames_in > 10:
                break
            if state is not None and mode == "peer":
                # peer: the companion is up (its first answer, through the router); the
                # vehicle's 30 frames a second, were they heard, pass 10 within about a
                # second of it (client mode, even at a load of 12): 5 s more of none
                deadline = min(deadline, time.monotonic() + 5.0)
            time.sleep(0.5)
        assert state is not None  # the ground station's query reached B through the router
        if mode == "client":
            assert state.frames_in > 10 and state.t > 0.0, state
        else:
            assert state.frames_in == 0 and state.t == 0.0, state
        gs.close()
    finally:
        if session is not None:
            session.close()
        outs = [_stop(p) for p in reversed(procs)]
    assert all(p.returncode in (0, 3, -signal.SIGINT) for p in procs), \
        [o[1][-800:] for o in outs]
