"""``gcs``: the ground station command line.

    gcs [--connect ENDPOINT] [--sysid N] COMMAND ...

Vehicle commands (MAVLink, acknowledged by COMMAND_ACK): ``arm``, ``disarm``,
``takeoff [ALT]``, ``hold``, ``land``.  ``status --all``: every vehicle of a fleet, one
table (vtrack/gcs/fleet_status.py).  Companion commands (zenoh query, acknowledged by
the companion's reply): ``follow``, ``track``, ``stop``, ``reference load FILE
[--intrinsics FILE]``, ``reference capture``, ``sequence load PATH``, ``record start
[--out DIR]``, ``record stop``.  ``status [--watch] [--json]`` shows both.  PX4 commands
(MAVLink): ``mission upload FILE`` (a QGroundControl .plan), ``mission start``,
``mission download``, ``rtl``, ``goto LAT LON ALT`` (m above home), ``mode NAME``,
``param get NAME``, ``param set NAME VALUE``, ``param list``.

Each command waits for its acknowledgement and exits 0, or prints the vehicle's or the
companion's reason and exits 1 (denied, timeout, no such vehicle); 2 is a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from vtrack.wire import keys

__all__ = ["build_parser", "main", "run_command"]


def _hostport(s: str):
    host, _, port = s.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {s!r}")
    return host, int(port)


def _sysid(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"{v}: a MAVLink system id is 1..255")
    return v


def _altitude(s: str) -> float:
    import math
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres, got {s!r}") from None
    if not math.isfinite(v) or not 0.0 < v <= 10000.0:
        raise argparse.ArgumentTypeError(f"{s}: an altitude is a finite number of metres "
                                         "in (0, 10000]")
    return v


def _seconds(s: str) -> float:
    import math
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {s!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{s}: must be a finite number of seconds > 0")
    return v


def build_parser(prog: str = "gcs") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=prog, description="vtrack ground station: command a vehicle and its companion. "
        "Each command waits for its acknowledgement; exit status 0 = done, 1 = refused or "
        "no answer (the reason is printed), 2 = usage error.")
    from vtrack import __version__
    from vtrack.wire.mav import add_signing_argument
    add_signing_argument(ap)
    ap.add_argument("--version", action="version", version=f"gcs (vtrack) {__version__}")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint of the vehicle or a router (repeatable; default "
                         "tcp/127.0.0.1:7447 + sysid-1, where `sitl vehicle` listens)")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="zenoh JSON5/YAML config file (TLS, access control: docs/DEPLOY.md)")
    ap.add_argument("--sysid", type=_sysid, default=1,
                    help="vehicle's MAVLink system id (1..255, default 1)")
    ap.add_argument("--fleet", default=keys.DEFAULT_FLEET, help="zenoh key prefix (default vtrack)")
    ap.add_argument("--udp", type=_hostport, metavar="HOST:PORT",
                    help="send vehicle commands over UDP MAVLink instead, listening on "
                         "HOST:PORT as QGroundControl does (e.g. 127.0.0.1:14550); the "
                         "companion is still reached over zenoh")
    ap.add_argument("--timeout", type=_seconds, default=5.0,
                    help="seconds to wait for each acknowledgement (default 5)")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    st = sub.add_parser("status", help="mode, armed, position, attitude, gimbal, companion "
                        "and vision state")
    st.add_argument("--watch", action="store_true", help="refresh every second until Ctrl-C")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.add_argument("--all", action="store_true",
                    help="every vehicle heard on the network (a fleet), one row each: mode, "
                         "armed, position, companion state (default connect "
                         "tcp/127.0.0.1:7447)")
    sub.add_parser("arm", help="arm the vehicle (pre-arm checks may refuse: reason printed)")
    sub.add_parser("disarm", help="disarm the vehicle")
    to = sub.add_parser("takeoff", help="take off to ALT metres above home (MIS_TAKEOFF_ALT)")
    to.add_argument("alt", nargs="?", type=_altitude,
                    help="altitude (m, finite, in (0, 10000]); default the vehicle's")
    sub.add_parser("hold", help="hold position (AUTO.LOITER)")
    sub.add_parser("land", help="land where it is (AUTO.LAND)")
    sub.add_parser("follow", help="start leader-following (refused without a reference)")
    sub.add_parser("track", help="start trajectory tracking (refused without a sequence)")
    sub.add_parser("stop", help="stop following/tracking; the vehicle holds (AUTO.LOITER)")
    ref = sub.add_parser("reference", help="the reference image F*: load a file or capture "
                         "the current frame")
    rsub = ref.add_subparsers(dest="action", required=True, metavar="ACTION")
    rl = rsub.add_parser("load", help="upload a reference image (PNG/JPEG) with its intrinsics")
    rl.add_argument("file", help="the image")
    rl.add_argument("--intrinsics", metavar="FILE",
                    help="OpenCV calibration YAML/JSON (default: FILE with .yaml/.json)")
    rsub.add_parser("capture", help="the companion's current camera frame becomes F*")
    sq = sub.add_parser("sequence", help="the desired image sequence for trajectory tracking")
    ssub = sq.add_subparsers(dest="action", required=True, metavar="ACTION")
    sl = ssub.add_parser("load", help="a recorded log (run folder or .mcap) or a folder with "
                         "index.csv (t_s,file), the images and intrinsics.yaml")
    sl.add_argument("path")
    rc = sub.add_parser("record", help="flight log (flight.mcap + flight.tlog) on the companion")
    rcs = rc.add_subparsers(dest="action", required=True, metavar="ACTION")
    rs = rcs.add_parser("start", help="start recording")
    rs.add_argument("--out", metavar="DIR", help="folder on the companion's machine "
                    "(default logs/flight-<time>)")
    rcs.add_parser("stop", help="stop recording and close the files")
    _add_px4_commands(sub)
    return ap


# ---------------------------------------------------------------------- PX4 commands
# `mission upload FILE`, `mission start`, `rtl`, `goto LAT LON ALT`, `mode NAME`,
# `param get|set|list`: plain MAVLink, as QGroundControl sends them.
MODES = {"HOLD": (4, 3), "LOITER": (4, 3), "AUTO.LOITER": (4, 3), "MISSION": (4, 4),
         "AUTO.MISSION": (4, 4), "RTL": (4, 5), "RETURN": (4, 5), "AUTO.RTL": (4, 5),
         "LAND": (4, 6), "AUTO.LAND": (4, 6), "TAKEOFF": (4, 2), "AUTO.TAKEOFF": (4, 2),
         "OFFBOARD": (6, 0), "POSCTL": (3, 0), "POSITION": (3, 0)}
PX4_COMMANDS = ("mission", "rtl", "goto", "mode", "param")


def _add_px4_commands(sub):
    ms = sub.add_parser("mission", help="the vehicle's mission (MAVLink mission protocol)")
    mss = ms.add_subparsers(dest="action", required=True, metavar="ACTION")
    mu = mss.add_parser("upload", help="upload a QGroundControl .plan (mission, geofence "
                        "circles, rally points)")
    mu.add_argument("file")
    mss.add_parser("start", help="fly the uploaded mission (MAV_CMD_MISSION_START)")
    mss.add_parser("download", help="print the vehicle's mission items")
    sub.add_parser("rtl", help="return to launch (AUTO.RTL: climb to RTL_RETURN_ALT, return, "
                   "land)")
    go = sub.add_parser("goto", help="fly to a point and hold there (DO_REPOSITION)")
    go.add_argument("lat", type=float, help="latitude (deg)")
    go.add_argument("lon", type=float, help="longitude (deg)")
    go.add_argument("alt", type=float, help="altitude above home (m)")
    mo = sub.add_parser("mode", help="set a flight mode: " + ", ".join(
        sorted({k for k in MODES if "." not in k})))
    mo.add_argument("name")
    pa = sub.add_parser("param", help="the vehicle's parameters")
    pas = pa.add_subparsers(dest="action", required=True, metavar="ACTION")
    pg = pas.add_parser("get", help="print one parameter")
    pg.add_argument("name")
    ps = pas.add_parser("set", help="set one parameter (the vehicle's echo is printed)")
    ps.add_argument("name")
    ps.add_argument("value", type=float)
    pas.add_parser("list", help="print all parameters")


def _run_px4_command(gs, a) -> str:
    from vtrack.gcs.client import GcsError
    from vtrack.wire.client import LinkTimeout
    from vtrack.wire.mav import mavlink as A

    c = a.cmd
    if c == "mode":
        name = a.name.upper()
        if name not in MODES:
            raise GcsError(f"mode: unknown mode {a.name!r} (one of "
                           f"{', '.join(sorted(k for k in MODES if '.' not in k))})")
        main, sub_ = MODES[name]
        gs.command(f"mode {name}", A.MAV_CMD_DO_SET_MODE, A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                   main, sub_)
        return f"mode {name}"
    if c == "rtl":
        gs.command("rtl", A.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        return "returning to launch (AUTO.RTL)"
    if c == "goto":
        if not (-90 <= a.lat <= 90 and -180 <= a.lon <= 180):
            raise GcsError("goto: latitude/longitude out of range")
        gs.wait_vehicle()
        try:
            home = gs.link.recv("HOME_POSITION", max(gs.timeout, 3.0))
        except LinkTimeout:
            raise GcsError("goto: no HOME_POSITION from the vehicle") from None
        amsl = home.altitude * 1e-3 + a.alt
        gs.command("goto", A.MAV_CMD_DO_REPOSITION, -1, A.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
                   0, float("nan"), a.lat, a.lon, amsl)
        return f"going to {a.lat:.7f}, {a.lon:.7f} at {a.alt:g} m above home"
    if c == "param":
        return _param_command(gs, a)
    if c == "mission":
        from vtrack.gcs import plan as P
        gs.wait_vehicle()
        if a.action == "start":
            gs.command("mission start", A.MAV_CMD_MISSION_START, 0, 0)
            return "mission started (AUTO.MISSION)"
        if a.action == "download":
            try:
                items = P.download(gs.link, timeout=max(gs.timeout, 5.0))
            except TimeoutError as e:
                raise GcsError(f"mission download: {e}") from None
            return "\n".join(f"{m.seq:3d} cmd {m.command:5d} frame {m.frame} "
                             f"{m.x * 1e-7:.7f} {m.y * 1e-7:.7f} {m.z:g}  params "
                             f"{m.param1:g} {m.param2:g} {m.param3:g} {m.param4:g}"
                             for m in items) or "no mission"
        try:
            lists = P.load_plan(a.file)
        except P.PlanError as e:
            raise GcsError(f"mission upload: {e}") from None
        names = {A.MAV_MISSION_TYPE_MISSION: "mission", A.MAV_MISSION_TYPE_FENCE: "fence",
                 A.MAV_MISSION_TYPE_RALLY: "rally"}
        done = []
        for mt, items in lists.items():
            if not items and mt != A.MAV_MISSION_TYPE_MISSION:
                continue
            gs.link.drain()
            try:
                res = P.upload(gs.link, items, mt, timeout=max(gs.timeout, 5.0))
            except TimeoutError as e:
                raise GcsError(f"mission upload ({names[mt]}): {e}") from None
            if res != A.MAV_MISSION_ACCEPTED:
                r = A.enums["MAV_MISSION_RESULT"][res].name if res in \
                    A.enums["MAV_MISSION_RESULT"] else str(res)
                raise GcsError(f"mission upload ({names[mt]}): refused: {r}")
            done.append(f"{len(items)} {names[mt]} item{'s' if len(items) != 1 else ''}")
        return "uploaded " + ", ".join(done)
    raise GcsError(f"unknown command {c}")


def _param_command(gs, a) -> str:
    from vtrack.gcs.client import GcsError
    from vtrack.wire.client import LinkTimeout
    from vtrack.wire.mav import mavlink as A

    gs.wait_vehicle()
    link, t = gs.link, max(gs.timeout, 3.0)
    link.drain()
    try:
        if a.action == "get":
            link.send(A.MAVLink_param_request_read_message(gs.sysid, 1, a.name.encode(), -1))
            m = link.recv("PARAM_VALUE", t, cond=lambda m: m.param_id == a.name)
            return f"{m.param_id} = {m.param_value:g}"
        if a.action == "set":
            v = link.set_param(a.name, a.value, t)
            if abs(v - a.value) > 1e-6 * max(1.0, abs(a.value)):
                raise GcsError(f"param set: {a.name} refused (stays {v:g}; out of range?)")
            return f"{a.name} = {v:g}"
        link.send(A.MAVLink_param_request_list_message(gs.sysid, 1))
        got, count = {}, None
        deadline = time.monotonic() + t
        while count is None or len(got) < count:
            m = link.recv("PARAM_VALUE", max(0.01, deadline - time.monotonic()))
            got[m.param_id] = m.param_value
            count = m.param_count
        return "\n".join(f"{k} = {v:g}" for k, v in got.items())
    except LinkTimeout:
        raise GcsError(f"param {a.action}: no answer from vehicle {gs.sysid}" +
                       (f" (unknown parameter {a.name}?)" if a.action == "get" else "")) \
            from None


def _fmt_status(v: dict, c) -> str:
    """``v``: GroundStation.vehicle_status(); ``c``: a CompanionState or None."""
    lines = [f"vehicle {v['sysid']}: {v['mode']}, {'ARMED' if v['armed'] else 'disarmed'}"]
    if "position_ned_m" in v:
        lines.append(f"  position NED (m)   {v['position_ned_m']}   t = {v.get('time_s', 0):.2f} s")
    if "attitude_rpy_rad" in v:
        lines.append(f"  roll/pitch/yaw     {v['attitude_rpy_rad']} rad")
    if "gimbal_pan_tilt_rad" in v:
        lines.append(f"  gimbal pan/tilt    {v['gimbal_pan_tilt_rad']} rad")
    if "last_statustext" in v:
        lines.append(f"  last message       {v['last_statustext']}")
    if c is None:
        lines.append("companion: not answering")
        return "\n".join(lines)
    vis = c.vision or {}
    lines.append(f"companion: {c.mode}{', streaming' if c.streaming else ''}"
                 f"{', recording to ' + c.recording if c.recording else ''}")
    if c.preempted:
        lines.append(f"  preempted          {c.preempted} (a new follow/track resumes)")
    ref = c.reference
    lines.append(f"  reference          {ref['source'] + ' (d* %.2f m)' % ref['d_star_m'] if ref else 'none'}")
    if c.sequence:
        lines.append(f"  sequence           {c.sequence['source']} "
                     f"({c.sequence['frames']} frames)")
    lines.append(f"  vision             {'ok' if vis.get('ok') else vis.get('reason') or '-'}"
                 f"   frames {c.frames}, ok {c.vision_ok}")
    if c.xbar_h is not None:
        lines.append(f"  x̄_h {[round(x, 4) for x in c.xbar_h]}   e_θ "
                     f"{[round(x, 4) for x in c.e_theta]} rad   estimator age "
                     f"{c.estimator_age_s:.3f} s")
    return "\n".join(lines)


def run_command(gs, a) -> str:
    """Execute one parsed command on a GroundStation; returns the line to print."""
    from vtrack.gcs.client import GcsError, upload_reference_args

    c = a.cmd
    if c in PX4_COMMANDS:
        return _run_px4_command(gs, a)
    if c == "status":
        v = gs.vehicle_status()
        comp = gs.companion_state()
        if a.json:
            return json.dumps({"vehicle": v, "companion": None if comp is None else
                               comp.to_dict()})
        return _fmt_status(v, comp)
    if c in ("arm", "disarm"):
        gs.arm(c == "arm")
        return f"{c}ed" if c == "arm" else "disarmed"
    if c == "takeoff":
        gs.takeoff(a.alt)
        return "taking off" + (f" to {a.alt:g} m" if a.alt is not None else "")
    if c == "hold":
        gs.hold()
        return "holding (AUTO.LOITER)"
    if c == "land":
        gs.land()
        return "landing"
    if c in ("follow", "track", "stop"):
        r = gs.companion(c)
        return r.get("reason") or {"follow": "following", "track": "tracking",
                                   "stop": "stopped; vehicle holds"}[c]
    if c == "reference":
        if a.action == "load":
            args, blob = upload_reference_args(a.file, a.intrinsics)
            r = gs.companion("reference.load", args, blob, timeout=max(gs.timeout, 60.0))
            return f"reference loaded: {a.file} (d* = {r['d_star_m']:.2f} m)"
        r = gs.companion("reference.capture")
        return f"reference captured from frame {r['frame']} (d* = {r['d_star_m']:.2f} m)"
    if c == "sequence":
        from vtrack.companion.vision.sequence import SequenceError, load_sequence
        try:
            seq = load_sequence(a.path)  # checked here first, then by the companion
        except SequenceError as e:
            raise GcsError(f"sequence load: {e}") from None
        # the companion measures every frame against the reference (~20 ms each)
        r = gs.companion("sequence.load", {"path": str(Path(a.path).resolve())},
                         timeout=max(gs.timeout, 60.0 + 0.25 * len(seq)))
        return f"sequence loaded: {len(seq)} frames, {r['duration_s']:.1f} s"
    if c == "record":
        if a.action == "start":
            r = gs.companion("record.start", {"dir": a.out} if a.out else {})
            return f"recording to {r['dir']}"
        r = gs.companion("record.stop")
        return f"recording stopped: {r['dir']}"
    raise GcsError(f"unknown command {c}")


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from vtrack.gcs.client import GcsError, GroundStation
    from vtrack.wire.mav import apply_signing_argument

    why = apply_signing_argument(a.signing_key)
    if why:
        print(f"gcs: {why}", file=sys.stderr)
        return 2

    from vtrack.wire.session import SessionError

    if a.cmd == "status" and a.all:
        if a.udp:
            print("gcs: status --all: over zenoh only (drop --udp)", file=sys.stderr)
            return 2
        from vtrack.gcs.fleet_status import main_all
        return main_all(a)
    try:
        with GroundStation(a.connect, a.sysid, a.fleet, a.udp, a.timeout,
                           zenoh_config=a.zenoh_config) as gs:
            if a.cmd == "status" and a.watch:
                try:
                    while True:
                        out = run_command(gs, a)
                        print("\033[2J\033[H" + out if sys.stdout.isatty() else out, flush=True)
                        time.sleep(1.0)
                except KeyboardInterrupt:
                    return 0
            print(run_command(gs, a))
            return 0
    except GcsError as e:
        print(f"gcs: {e}", file=sys.stderr)
        return 1
    except SessionError as e:  # a bad --zenoh-config or --connect: a usage error
        print(f"gcs: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
