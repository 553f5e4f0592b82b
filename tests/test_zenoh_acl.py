"""The mTLS + access-control recipe (docs/DEPLOY.md, docs/examples/zenoh/) with a real
zenoh router (``sitl router``): throwaway certificates from make-certs.sh, the example
configs with their /certs/ paths pointed at them. A client without a certificate is
refused; a client with a valid certificate but another common name can neither send
MAVLink to the vehicle, nor call the companion's command API, nor read telemetry; the
vehicle, companion and ground station can do what their rules allow."""

import os
import shutil
import subprocess
import sys
import time

import pytest
from vehicle_helpers import ROOT, free_port

from vtrack.wire import keys
from vtrack.wire.session import SessionError, open_session

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]

EXAMPLES = os.path.join(ROOT, "docs", "examples", "zenoh")
DEADLINE = 30.0  # generous: polled, never a timing assertion


def _config(tmp, name, certs):
    with open(os.path.join(EXAMPLES, name)) as f:
        text = f.read().replace("/certs/", certs + "/")
    path = os.path.join(tmp, name)
    with open(path, "w") as f:
        f.write(text)
    return path


def _client_config(tmp, certs, cn):
    """Like client-vehicle.json5 with another common name's certificate (or none)."""
    with open(os.path.join(EXAMPLES, "client-vehicle.json5")) as f:
        text = f.read().replace("/certs/", certs + "/")
    if cn is None:
        text = "\n".join(line for line in text.splitlines()
                         if "connect_certificate" not in line and "connect_private_key" not in line)
    else:
        text = text.replace("vehicle.crt", f"{cn}.crt").replace("vehicle.key", f"{cn}.key")
    path = os.path.join(tmp, f"client-{cn}.json5")
    with open(path, "w") as f:
        f.write(text)
    return path


def _poll(predicate, deadline=DEADLINE, step=0.1):
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("acl"))
    certs = os.path.join(tmp, "certs")
    subprocess.run(["sh", os.path.join(EXAMPLES, "make-certs.sh"), certs], check=True,
                   env={**os.environ, "EXTRA": "intruder"}, capture_output=True)
    router_cfg = _config(tmp, "router-acl.json5", certs)
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    env = {**os.environ, "PYTHONPATH": ROOT}
    proc = subprocess.Popen([sys.executable, "-m", "vtrack.wire.router", "--listen", endpoint,
                             "--zenoh-config", router_cfg], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()  # "sitl router: listening on ..." once it is up
        assert "listening" in line, line + (proc.stderr.read() if proc.poll() is not None else "")
        cfgs = {cn: (_client_config(tmp, certs, cn) if cn != "vehicle"
                     else _config(tmp, "client-vehicle.json5", certs))
                for cn in ("vehicle", "companion", "gcs", "intruder")}
        cfgs["companion"] = _config(tmp, "client-companion.json5", certs)
        cfgs["gcs"] = _config(tmp, "client-gcs.json5", certs)
        cfgs[None] = _client_config(tmp, certs, None)
        yield endpoint, cfgs
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def sessions(acl_router):
    endpoint, cfgs = acl_router
    opened = {}
    try:
        for cn in ("vehicle", "companion", "gcs", "intruder"):
            opened[cn] = open_session(connect=[endpoint], config_file=cfgs[cn])
        # a second session with the vehicle's certificate (a session's own puts reach its
        # own subscribers without the router)
        opened["vehicle2"] = open_session(connect=[endpoint], config_file=cfgs["vehicle"])
        yield opened
    finally:
        for s in opened.values():
            s.close()


def test_a_client_without_a_certificate_is_refused(acl_router):
    endpoint, cfgs = acl_router
    # client mode gives up when it cannot connect: the TLS handshake fails without a
    # client certificate (mTLS)
    with pytest.raises(SessionError):
        s = open_session(connect=[endpoint], config_file=cfgs[None])
        s.close()


def test_only_the_companion_and_the_ground_station_reach_the_vehicles_mavlink_in(sessions):
    k = keys.key("mavlink/in", 1)
    got = []
    sub = sessions["vehicle"].declare_subscriber(k, lambda s: got.append(bytes(s.payload)))
    try:
        def send_until_seen(who, marker):
            def once():
                sessions["intruder"].put(k, b"intruder")
                sessions["vehicle2"].put(k, b"vehicle-itself")  # not in its rules either
                sessions[who].put(k, marker)
                return marker in got
            return _poll(once, step=0.2)

        assert send_until_seen("companion", b"companion-1"), got
        assert send_until_seen("gcs", b"gcs-1"), got
        assert send_until_seen("companion", b"companion-2"), got  # after more intruder puts
        assert b"intruder" not in got and b"vehicle-itself" not in got
    finally:
        sub.undeclare()


def test_only_the_ground_station_calls_the_companions_command_api(sessions):
    k = keys.key("companion/command", 1)
    calls = []

    def serve(query):
        calls.append(1)
        query.reply(query.key_expr, b'{"ok": true}')

    qbl = sessions["companion"].declare_queryable(k, serve)
    try:
        def answered(who):
            return any(r.ok is not None for r in sessions[who].get(k, payload=b'{"cmd":"status"}',
                                                                 timeout=2.0))
        assert _poll(lambda: answered("gcs"), step=0.5)
        n = len(calls)
        for who in ("intruder", "vehicle"):
            assert not answered(who), who
        assert answered("gcs")  # still served: the refusals were the router's
        assert len(calls) == n + 1, "a refused query reached the companion"
    finally:
        qbl.undeclare()


def test_telemetry_reaches_the_ground_station_not_a_stranger(sessions):
    k = keys.key("mavlink/out", 1)
    seen = {"gcs": [], "intruder": []}
    subs = [sessions[w].declare_subscriber(k, lambda s, w=w: seen[w].append(bytes(s.payload)))
            for w in seen]
    try:
        assert _poll(lambda: sessions["vehicle"].put(k, b"hb") or seen["gcs"], step=0.2)
        for _ in range(20):
            sessions["vehicle"].put(k, b"hb")
        assert _poll(lambda: len(seen["gcs"]) >= 5)
        assert seen["intruder"] == []
        # and a stranger cannot publish telemetry in the vehicle's name
        sessions["intruder"].put(k, b"forged")
        sessions["vehicle"].put(k, b"last")
        assert _poll(lambda: b"last" in seen["gcs"])
        assert b"forged" not in seen["gcs"]
    finally:
        for s in subs:
            s.undeclare()
