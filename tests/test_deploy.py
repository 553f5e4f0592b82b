"""Deployment: the compose files run real commands, and ``sitl router`` routes a vehicle's
MAVLink to a client that knows only the router (docs/DEPLOY.md)."""

import os
import select
import signal
import subprocess
import sys

import pytest
import yaml
from vehicle_helpers import ROOT, VehicleProcess, free_port

COMPOSE_FILES = ["docker/compose.yaml", "docker/compose.router.yaml", "docker/compose.fleet.yaml"]


def load_compose(name):
    return yaml.safe_load((ROOT / name).read_text())


def services():
    return [(f, s) for f in COMPOSE_FILES for s in load_compose(f)["services"]]


def parser_for(command):
    """The real argparse parser of a compose command and the arguments it gets."""
    if command[0] == "gcs":
        from vtrack.gcs.cli import build_parser  # written with the ground station; must exist

        return build_parser(), command[1:]
    assert command[0] == "sitl", f"not a sitl/gcs command: {command}"
    sub, args = command[1], command[2:]
    if sub == "vehicle":
        from vtrack.vehicle.vehicle_process import build_parser
    elif sub == "companion":
        from vtrack.companion.companion import build_parser
    elif sub == "router":
        from vtrack.wire.router import build_parser
    elif sub == "fleet":
        from vtrack.vehicle.fleet import build_parser
    else:
        raise AssertionError(f"unknown sitl subcommand {sub!r} in {command}")
    return build_parser(), args


def option_values(command, option):
    return [command[i + 1] for i, a in enumerate(command[:-1]) if a == option]


def port_of(endpoint):
    return int(endpoint.rsplit(":", 1)[1])


@pytest.mark.parametrize("compose,service", services())
def test_compose_command_is_a_real_invocation(compose, service):
    doc = load_compose(compose)
    spec = doc["services"][service]
    command = spec["command"]
    assert isinstance(command, list) and all(isinstance(a, str) for a in command), \
        f"{compose}:{service}: command must be a list of strings (exec form)"
    assert (ROOT / "docker" / spec["build"]["context"] / spec["build"]["dockerfile"]).is_file()
    parser, args = parser_for(command)
    try:
        parser.parse_args(args)
    except SystemExit as e:
        pytest.fail(f"{compose}:{service}: {command} does not parse (exit {e.code})")

    for ep in option_values(command, "--connect"):
        proto, addr = ep.split("/", 1)
        host = addr.rsplit(":", 1)[0]
        assert proto == "tcp" and host in doc["services"], \
            f"{compose}:{service} connects to {ep}, not a service of {compose}"
        target = doc["services"][host]["command"]
        listens = option_values(target, "--listen")
        if not listens and target[:2] == ["sitl", "router"]:
            from vtrack.wire.router import DEFAULT_LISTEN

            listens = [DEFAULT_LISTEN]
        assert port_of(ep) in {port_of(x) for x in listens}, \
            f"{compose}:{service} connects to {ep}, but {host} listens on {listens}"


def start_router(endpoint):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "router", "--listen",
                             endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env, text=True)
    ready, _, _ = select.select([proc.stderr], [], [], 10)
    line = proc.stderr.readline() if ready else ""
    if "listening on" not in line:
        proc.kill()
        raise AssertionError(f"router did not start: {line!r} {proc.communicate()[1]!r}")
    return proc


def stop(proc, timeout=15):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError("process did not stop on SIGINT")
    return proc.returncode


@pytest.mark.slow
def test_router_carries_vehicle_heartbeat_to_a_client_of_the_router_only():
    from vtrack.wire.client import VehicleLink
    from vtrack.wire.session import open_session

    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(router_ep)
    vehicle = session = None
    try:
        # --clock free runs ~17x real time: 300 sim s outlasts the test, SIGINT ends it
        vehicle = VehicleProcess("--connect", router_ep, "--no-udp", "--no-camera",
                                 "--clock", "free", "--duration", "300")
        # client mode: the session's only link is the router, so everything it receives
        # was routed by `sitl router` (a peer could meet the vehicle directly by gossip)
        session = open_session(connect=[router_ep], mode="client")
        with VehicleLink.zenoh(sysid=1, session=session) as link:
            hb = link.wait_heartbeat(15)
            assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    finally:
        if session is not None:
            session.close()
        rc_vehicle = vehicle.stop() if vehicle is not None else 0
        rc_router = stop(router)
    assert rc_vehicle == 0, vehicle.stderr[-2000:]
    assert rc_router == 0
