"""``sitl run [SCENARIO]``: the whole SITL with one command.

It writes the effective scenario (``--seed``/``--duration`` applied) and the scenario's
reference image into the run folder, starts ``sitl vehicle`` and ``sitl companion`` as
separate OS processes over zenoh, and acts as the ground station: it asks the companion
to record (``flight.mcap``, ``flight.tlog``) and issues the scenario's ``[[run.steps]]``
(``gcs`` command lines) at their simulated times.  In lockstep (the default) it is a
lockstep client itself: it holds the clock only at the steps it has scheduled (its acks
carry ``"until"``, simulator/vehicle_process.py), so a run is reproducible and the
commands land at the same simulated instant every time.  When the vehicle's
``--duration`` is reached it stops the recording, stops the companion, and writes
``summary.json`` (fields: docs/LOGS.md) and ``report.png``.

Ctrl-C (or a child dying) stops every child, closes the logs and still writes the
summary, marked ``"interrupted": true``; a second Ctrl-C hurries the children (killed
rather than waited for) and still writes it.

Exit status: 0 a flight that ran and did not diverge; 1 an error — a child that failed,
or a flight with no simulated time, says so; 3 (``EXIT_DIVERGED``) when ``summary.json``
says ``"diverged": true`` (the last line of the output then says ``DIVERGED`` and why);
130 interrupted.

The children end when this process dies, however it dies (SIGKILL included):
``PR_SET_PDEATHSIG`` (Linux, set before exec) and a parent-pid watchdog in each child
(vtrack/cli.py).  The companion's data directory (``--data-dir``) is the run folder, so
its record and sequence paths stay inside it: a ``--sequence`` from elsewhere is copied
into ``<run folder>/sequence`` first (the run folder is then self-contained).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from vtrack.gcs.run_support import (EXIT_DIVERGED, _child_env, _finish, _KeepAlive, _preexec,
                                    _stop_children, _truth_t, _write_atomic,
                                    install_stop_handlers)

__all__ = ["build_parser", "main", "EXIT_DIVERGED"]

FOREVER = 2 ** 53  # vtrack.wire.lockstep.MAX_STEP: a valid "until"


def build_parser(prog="sitl run") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=prog, description="Fly a scenario end to end: vehicle and companion as separate "
        "processes over zenoh and MAVLink, the scenario's ground-station steps, and a run "
        "folder with flight.mcap, flight.tlog, summary.json and report.png.")
    ap.add_argument("scenario", nargs="?", default="leader-follow",
                    help="a name from scenarios/ or a TOML path (default leader-follow)")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    ap.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    ap.add_argument("--out", metavar="DIR", help="run folder (default runs/<scenario>-<time>)")
    ap.add_argument("--realtime", action="store_true",
                    help="run against the wall clock instead of lockstep")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="with --realtime: simulated seconds per wall second (default 1)")
    ap.add_argument("--nice", type=int, default=0, metavar="N",
                    help="with --realtime: run the vehicle and the companion at this nice "
                         "value (as nice -n N; -20..19, negative needs root or "
                         "CAP_SYS_NICE): on a busy machine a real-time loop needs the CPU "
                         "it is promised (docs/REAL_DRONE.md); default 0")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="P",
                    help="with --realtime: run the vehicle and the companion in the "
                         "kernel's real-time class (SCHED_RR, priority 1..99; as chrt -r P; "
                         "needs root or CAP_SYS_NICE; the kernel still keeps 5 %% of each "
                         "CPU for others): the CPU a real-time loop is promised on a busy "
                         "machine; default 0 (off)")
    ap.add_argument("--lockstep-period", type=float, default=None,
                    help="simulated seconds per lockstep tick = the companion's control "
                         "period (default: 1 / the scenario's run.control_rate_hz)")
    ap.add_argument("--port", type=int, default=0,
                    help="zenoh port of the vehicle on 127.0.0.1 (default: a free one)")
    ap.add_argument("--sysid", type=int, default=1, help="vehicle system id (1..255, default 1)")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="zenoh JSON5/YAML config file for this process and its children "
                         "(TLS, access control: docs/DEPLOY.md)")
    from vtrack.wire.mav import add_signing_argument
    add_signing_argument(ap)
    ap.add_argument("--signing", action="store_true",
                    help="MAVLink 2 signing with a key made for this run (<run folder>/"
                         "signing.key, 64 hex characters, mode 0600), handed to the children")
    ap.add_argument("--companion-args", default="", metavar="'ARGS'",
                    help="extra `sitl companion` options, e.g. '--loss-hold 2'")
    ap.add_argument("--vehicle-args", default="", metavar="'ARGS'",
                    help="extra `sitl vehicle` options, e.g. '--truth-rate 1000'")
    ap.add_argument("--udp", action="store_true",
                    help="open the vehicles' UDP MAVLink links as PX4 SITL does (instance "
                         "i = sysid − 1: 127.0.0.1:14550 + i for QGroundControl/MAVProxy, "
                         "14540 + i for MAVSDK); default off")
    ap.add_argument("--fleet-args", default="", metavar="'ARGS'",
                    help="a fleet scenario: extra `sitl fleet` options, e.g. "
                         "'--lockstep-lead 0'")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-report", action="store_true", help="skip report.png")
    ap.add_argument("--companion-link", choices=("zenoh", "standard"), default="zenoh",
                    help="how vehicle and companion talk: vtrack's zenoh keys (default), or "
                         "standard interfaces only, as on a real drone: MAVLink over UDP and "
                         "the camera as RTP/H.264, no zenoh between them (real time only; "
                         "implies --realtime; leader-follow)")
    ap.add_argument("--sequence", metavar="RUN_DIR",
                    help="track scenarios: the desired sequence (a record-circle run folder "
                         "or any `gcs sequence load` path); default: fly record-circle first, "
                         "into <run folder>/record")
    return ap


def _children_setup(a, sc):
    """What every child of ``sitl run`` (one vehicle or a fleet) is started with: the
    zenoh endpoint on loopback, lockstep or not, the environment, the zenoh-config and
    signing options to hand on, and the interpreter command.  Fills in the lockstep
    period from the scenario's control rate."""
    if a.lockstep_period is None:
        a.lockstep_period = 1.0 / sc.run.control_rate_hz
    endpoint = f"tcp/127.0.0.1:{a.port or _free_port()}"
    zc = ["--zenoh-config", a.zenoh_config] if a.zenoh_config else []
    zc += ["--signing-key", a.signing_key] if a.signing_key else []
    return endpoint, not a.realtime, _child_env(), zc, [sys.executable, "-m", "vtrack.cli"]


def _free_port(kind=None) -> int:
    import socket
    with socket.socket(type=kind or socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: ground-station commands served by the companion's zenoh command API: on the standard
#: link the companion has none (it is launched with --follow and its reference instead)
_COMPANION_STEPS = ("reference", "follow", "track", "stop", "sequence", "record")


def _standard_link(a, sc, run_dir: Path, vcmd: list, ccmd: list) -> tuple[list, list]:
    """``--companion-link standard``: the vehicle sends MAVLink to a UDP port the
    companion listens on (``udpin:``, as MAVSDK on PX4 SITL's 14540) and its camera as
    RTP/H.264 to another; the companion gets the stream's SDP (written here, so that it
    can listen before the vehicle starts), the reference, its calibration and --follow,
    and records its own log into ``<run>/companion``; no zenoh option reaches it."""
    import socket

    from vtrack.vehicle.camera.stream import VideoStreamer

    mport, vport = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_DGRAM)
    sdp = run_dir / "stream.sdp"
    VideoStreamer(sc.camera.width_px, sc.camera.height_px, fps=sc.camera.rate_hz,
                  dest=("127.0.0.1", vport)).write_sdp(sdp)
    vcmd = [x for x in vcmd if x != "--no-udp"] + [
        "--mavlink-udp", f"127.0.0.1:{mport}", "--video", f"udp://127.0.0.1:{vport}",
        "--video-sdp", str(run_dir / "vehicle-stream.sdp")]
    i = ccmd.index("--connect")
    ccmd = ccmd[:i] + ccmd[i + 2:]
    while "--zenoh-config" in ccmd:
        i = ccmd.index("--zenoh-config")
        ccmd = ccmd[:i] + ccmd[i + 2:]
    ccmd += ["--mavlink", f"udpin:127.0.0.1:{mport}", "--video", str(sdp),
             "--calibration", str(run_dir / "reference.yaml"),
             "--reference", str(run_dir / "reference.png"),
             "--intrinsics", str(run_dir / "reference.yaml"), "--follow",
             "--record", str(run_dir / "companion"), "--duration", f"{sc.duration_s:g}"]
    return vcmd, ccmd


def _wait_line(path: Path, text: str, proc, timeout: float = 60.0) -> bool:
    """Wait until a child's log holds ``text`` (it is listening); False if it exited."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        try:
            if text in path.read_text(errors="replace"):
                return True
        except OSError:
            pass
        time.sleep(0.05)
    return False


class _Progress:
    def __init__(self, total: float, enabled: bool):
        self.total, self.enabled = total, enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.last_print, self.last_decile = 0.0, -1

    def update(self, sim_t: float, final: bool = False):
        if not self.enabled:
            return
        now = time.perf_counter()
        wall = now - self.t0
        rtf = sim_t / wall if wall > 0 else 0.0
        frac = min(1.0, sim_t / self.total) if self.total > 0 else 1.0
        if self.tty:
            if not final and now - self.last_print < 0.25:
                return
            self.last_print = now
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            sys.stderr.write(f"\r[{bar}] {sim_t:6.1f}/{self.total:.1f} s simulated  "
                             f"{rtf:4.1f}x real time")
            if final:
                sys.stderr.write("\n")
            sys.stderr.flush()
        else:
            decile = int(10 * frac)
            if decile > self.last_decile or final:
                self.last_decile = decile
                print(f"sitl run: {sim_t:.1f}/{self.total:.1f} s simulated, {rtf:.1f}x real "
                      "time", file=sys.stderr, flush=True)


def _check_args(a) -> str | None:
    """Why the options cannot fly (one line), or None."""
    import math
    import socket

    if not 1 <= a.sysid <= 255:
        return f"--sysid {a.sysid}: a MAVLink system id is 1..255"
    for flag in ("speed", "lockstep_period", "duration"):
        v = getattr(a, flag)
        if v is not None and not (math.isfinite(v) and v > 0):
            return f"--{flag.replace('_', '-')} {v:g}: must be a finite number > 0"
    if a.out and Path(a.out).exists() and not Path(a.out).is_dir():
        return f"--out {a.out}: exists and is not a folder"
    if not 0 <= a.port <= 65535:
        return f"--port {a.port}: not a TCP port"
    if a.port:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", a.port))
            except OSError as e:
                return f"--port {a.port}: {e.strerror or e}"
    if a.zenoh_config:
        from vtrack.wire.session import SessionError, check_config_file
        try:
            check_config_file(a.zenoh_config)
        except SessionError as e:
            return str(e)
        a.zenoh_config = str(Path(a.zenoh_config).resolve())
    for flag in ("companion_args", "vehicle_args", "fleet_args"):
        try:
            shlex.split(getattr(a, flag))
        except ValueError as e:
            return f"--{flag.replace('_', '-')}: {e}"
    if a.sequence is not None and not Path(a.sequence).exists():
        return f"--sequence {a.sequence}: no such file or folder"
    if a.rt_priority:
        if not 1 <= a.rt_priority <= 99:
            return f"--rt-priority {a.rt_priority}: must be 1..99"
        if not (a.realtime or a.companion_link == "standard"):
            return "--rt-priority goes with --realtime"
        if not _may_raise_priority(20):
            return f"--rt-priority {a.rt_priority}: not permitted (needs root or CAP_SYS_NICE)"
    if a.nice:
        if not -20 <= a.nice <= 19:
            return f"--nice {a.nice}: must be -20..19"
        if not (a.realtime or a.companion_link == "standard"):
            return "--nice goes with --realtime (lockstep waits for its slowest process)"
        if a.nice < 0 and not _may_raise_priority(-a.nice):
            return (f"--nice {a.nice}: not permitted (needs root, CAP_SYS_NICE or "
                    "RLIMIT_NICE)")
    if a.companion_link == "standard":
        a.realtime = True  # no lockstep over standard interfaces
    return None


def _may_raise_priority(n: int) -> bool:
    import resource

    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)  # allows nice down to 20 - soft
    return soft == resource.RLIM_INFINITY or 20 - soft <= -n


def _with_rt(preexec, prio: int):
    """A preexec_fn that also puts the child in SCHED_RR at ``prio`` (inherited by its
    threads)."""
    if not prio:
        return preexec

    def pre():
        preexec()
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(prio))
    return pre


def _with_nice(preexec, nice: int):
    """A preexec_fn that also sets the child's nice value (before exec: every thread it
    starts inherits it) and, where the kernel groups tasks by session (CFS autogroup,
    /proc/sys/kernel/sched_autogroup_enabled; each child has a session of its own), its
    group's: there a task's nice weighs only against its own session's tasks."""
    if not nice:
        return preexec

    def pre():
        preexec()
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        try:
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(nice))
        except OSError:  # no autogroup (kernel option off, or not Linux)
            pass
    return pre


def _copy_sequence(seq: str, run_dir: Path) -> str:
    """A --sequence outside the run folder (the companion's data directory), copied in."""
    import shutil

    src = Path(seq).resolve()
    if src == run_dir or run_dir in src.parents:
        return str(src)
    dst = run_dir / "sequence"
    if dst.exists():
        shutil.rmtree(dst) if dst.is_dir() else dst.unlink()
    if src.is_file():
        dst.mkdir()
        shutil.copy2(src, dst / "flight.mcap")
    elif (src / "flight.mcap").is_file():
        dst.mkdir()
        shutil.copy2(src / "flight.mcap", dst / "flight.mcap")
    else:  # a folder with index.csv: its files, links resolved (its measurement cache too)
        shutil.copytree(src, dst, symlinks=False)
        return str(dst)
    cache = _sequence_cache(src)  # the desired frames' measurements (docs/TRACKING.md)
    if cache.is_file():
        shutil.copy2(cache, _sequence_cache(dst))
    return str(dst)


def _sequence_cache(seq: Path) -> Path:
    """The measurement cache of a sequence (vtrack/companion/vision/sequence.py)."""
    from vtrack.companion.vision.sequence import cache_file

    return cache_file(seq)


def _return_sequence_cache(src: str, dst: str):
    """The copy's measurement cache, written by this flight's companion, kept beside the
    original too (best effort: a read-only source is measured again next time), so that
    the next ``sitl run --sequence`` of it skips measuring."""
    import shutil

    new, old = _sequence_cache(Path(dst)), _sequence_cache(Path(src).resolve())
    if Path(src).resolve() == Path(dst).resolve() or not new.is_file():
        return
    try:
        if not old.is_file() or old.read_bytes() != new.read_bytes():
            tmp = old.with_name("." + old.name + ".tmp")
            shutil.copyfile(new, tmp)
            os.replace(tmp, old)
    except OSError:
        pass


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from vtrack import config as scn

    why = _check_args(a)
    if why:
        print(f"sitl run: {why}", file=sys.stderr)
        return 2
    try:
        table, src = scn.load_table(a.scenario)
        if a.seed is not None:
            table["seed"] = a.seed
        if a.duration is not None:
            table["duration_s"] = a.duration
        sc = scn.parse(table, str(src))
    except scn.ScenarioError as e:
        print(f"sitl run: {e}", file=sys.stderr)
        return 2
    if a.companion_link == "standard" and sc.mode != "leader-follow":
        print(f"sitl run: --companion-link standard flies leader-follow scenarios, not "
              f"{sc.mode}", file=sys.stderr)
        return 2
    run_dir = Path(a.out or f"runs/{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"sitl run: --out {run_dir}: {e.strerror or e}", file=sys.stderr)
        return 2
    if a.signing and not a.signing_key:
        key_file = run_dir / "signing.key"
        fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(os.urandom(32).hex() + "\n")
        a.signing_key = str(key_file)
    if a.signing_key:
        from vtrack.wire.mav import apply_signing_argument

        a.signing_key = str(Path(a.signing_key).resolve())
        why = apply_signing_argument(a.signing_key)  # this process's own links too
        if why:
            print(f"sitl run: {why}", file=sys.stderr)
            return 2
    scen_path = run_dir / "scenario.toml"
    _write_atomic(scen_path, f"# effective scenario of this run (from {src})\n" +
                  scn.dumps(table))
    if sc.mode == "track" and a.sequence is None:
        # no desired sequence given: record one first, as long as this flight plus margin
        rec = run_dir / "record"
        print(f"sitl run: no --sequence: flying record-circle into {rec} first",
              file=sys.stderr)
        r = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "record-circle",
                            "--duration", f"{sc.duration_s + 5:g}", "--out", str(rec),
                            "--no-report"] + (["--no-progress"] if a.no_progress else [])
                           + (["--zenoh-config", a.zenoh_config] if a.zenoh_config else [])
                           + (["--signing-key", a.signing_key] if a.signing_key else []),
                           env=_child_env(), preexec_fn=_preexec())
        if r.returncode != 0:
            print("sitl run: recording the desired sequence failed", file=sys.stderr)
            return 1
        a.sequence = str(rec)
    elif a.sequence is not None:
        given = a.sequence
        a.sequence = _copy_sequence(a.sequence, run_dir)
        rc = _run_flight(a, table, sc, scen_path, run_dir)
        _return_sequence_cache(given, a.sequence)
        return rc
    return _run_flight(a, table, sc, scen_path, run_dir)


def _run_flight(a, table, sc, scen_path: Path, run_dir: Path) -> int:
    if sc.followers:  # a fleet: one world, one vehicle process, a companion per follower
        from vtrack.gcs.fleet_run import fly_fleet
        if a.sysid != 1:
            print("sitl run: --sysid: a fleet's sysids are its [[followers]]", file=sys.stderr)
            return 2
        return fly_fleet(a, table, sc, scen_path, run_dir,
                         _Progress(sc.duration_s, not a.no_progress))
    return _fly(a, sc, scen_path, run_dir)


def _reference(sc, run_dir: Path):
    """The scenario's reference image F* and its intrinsics, rendered into the run folder:
    the leader's pattern seen from the desired pose, or the survey of the marker field."""
    import cv2

    from vtrack.companion.vision.reference import save_intrinsics
    from vtrack.vehicle.camera.reference import leader_reference_view, survey_reference_view

    if sc.mode == "leader-follow":
        img, K = leader_reference_view(sc)
    else:
        img, K, _x, _R = survey_reference_view(sc)
    cv2.imwrite(str(run_dir / "reference.png"), img)
    save_intrinsics(run_dir / "reference.yaml", K.A, (K.width, K.height))


def _fly(a, sc, scen_path: Path, run_dir: Path) -> int:
    import zenoh

    from vtrack.gcs.cli import build_parser as gcs_parser
    from vtrack.gcs.cli import run_command
    from vtrack.gcs.client import GcsError, GroundStation
    from vtrack.wire import keys
    from vtrack.wire.session import SessionError, open_session
    from vtrack.wire.lockstep import BadSample, holder_ack_due, parse_tick

    if sc.mode in ("leader-follow", "track"):
        _reference(sc, run_dir)
    mission = _Mission(sc) if sc.mode == "record" else None
    endpoint, lockstep, env, zc, py = _children_setup(a, sc)
    vcmd = py + ["vehicle", "--scenario", str(scen_path), "--sysid", str(a.sysid),
                 "--listen", endpoint, "--start", sc.run.vehicle_start,
                 "--duration", f"{sc.duration_s:g}", "--stats-out", str(run_dir / "vehicle.json")
                 ] + zc + ([] if a.udp else ["--no-udp"])
    vcmd += (["--clock", "lockstep", "--lockstep-clients", "2", "--lockstep-period",
              f"{a.lockstep_period:g}"] if lockstep else
             ["--clock", "realtime", "--speed", f"{a.speed:g}"])
    if not lockstep:
        # real time starts paused (as gz sim without -r): the clock runs once the
        # scenario's t = 0 steps are done (companion up, reference loaded, following; on
        # the standard link: its link ready), so a real-time flight starts where a
        # lockstep one does, not seconds into it
        vcmd += ["--paused", "--lockstep-timeout", "90"]  # (the companion comes up in 60)
    ccmd = py + ["companion", "--scenario", str(scen_path), "--sysid", str(a.sysid),
                 "--connect", endpoint, "--stats-out", str(run_dir / "companion.json"),
                 "--control-rate", f"{1.0 / a.lockstep_period:g}",
                 "--telemetry-rate", f"{sc.run.telemetry_rate_hz:g}",
                 "--data-dir", str(run_dir)] + zc
    if lockstep:
        ccmd.append("--lockstep")
    if a.companion_link != "standard":  # (the standard link records to companion/ itself)
        ccmd += ["--record", str(run_dir)]  # from its start: replay gets every input
    ccmd += shlex.split(a.companion_args)
    vcmd += shlex.split(a.vehicle_args)
    standard = a.companion_link == "standard"
    if standard:  # (leader-follow only: checked in main)
        vcmd, ccmd = _standard_link(a, sc, run_dir, vcmd, ccmd)
    steps = sorted((s for s in sc.run.steps if not (
        standard and s.gcs.split()[:1] and s.gcs.split()[0] in _COMPANION_STEPS)),
        key=lambda s: s.at_s)
    stop, old = install_stop_handlers()
    logs = {n: open(run_dir / f"{n}.log", "w") for n in ("vehicle", "companion")}
    children = {}
    wall0 = time.perf_counter()
    cpu0 = time.process_time()  # this process's CPU in flight (summary.json "cpu_s")
    progress = _Progress(sc.duration_s, not a.no_progress)
    events, error = [], None
    sim_t = 0.0
    # when the clock started (the t = 0 commands done): the flight's wall time counts from
    # it; before it is start-up (companion up, reference loaded, a sequence measured)
    clock0 = None
    session = gs = keepalive = truth_rec = None
    try:
        # children ignore the terminal's Ctrl-C: this process stops them in order
        def start(name, cmd):
            children[name] = subprocess.Popen(cmd, env=env, stdout=logs[name],
                                              stderr=subprocess.STDOUT,
                                              start_new_session=True,
                                              preexec_fn=_with_rt(_with_nice(
                                                  _preexec(), a.nice), a.rt_priority))

        if standard:  # the companion listens first: it sees the stream from its start
            start("companion", ccmd)
            if not _wait_line(run_dir / "companion.log", "sitl companion: MAVLink",
                              children["companion"]):
                raise GcsError("the companion did not come up (see companion.log)")
            start("vehicle", vcmd)
        else:
            start("vehicle", vcmd)
            start("companion", ccmd)
        session = open_session(connect=[endpoint], config_file=a.zenoh_config)
        gs = GroundStation(session=session, sysid=a.sysid, timeout=10.0)
        clk = session.declare_subscriber(keys.key("clock", a.sysid),
                                         zenoh.handlers.RingChannel(64))
        ack = session.declare_publisher(keys.key("clock/ack", a.sysid), express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        if lockstep:  # a step's command may take long: the clock must not time out on it
            keepalive = _KeepAlive(ack, "gcs")
        meta = {"scenario": str(scen_path), "scenario_name": sc.name, "seed": sc.seed,
                "clock": "lockstep" if lockstep else "realtime"}
        if standard:
            # the companion has no zenoh: this ground station logs the vehicle's ground
            # truth itself (flight.mcap: /truth only; the companion's log is companion/)
            from vtrack.logs.recorder import FlightRecorder
            truth_rec = FlightRecorder(run_dir, time.time(), dict(
                meta, companion_link="standard", note="ground truth logged by sitl run; "
                "the companion's own log is companion/flight.mcap"))
            truth_sub = session.declare_subscriber(keys.key("truth", a.sysid),
                                                   zenoh.handlers.FifoChannel(100000))
        # the companion answers once it is up (imports take a second or two)
        deadline = time.monotonic() + 60
        while not standard and gs.companion_state() is None:
            if stop["flag"] or time.monotonic() > deadline or \
                    any(p.poll() is not None for p in children.values()):
                raise GcsError("the companion did not come up (see companion.log)")
        paused = "--paused" in vcmd
        if standard and paused and not _wait_line(
                run_dir / "companion.log", "sitl companion: link ready",
                children["companion"]):  # (hover thrust read, TIMESYNC answered)
            raise GcsError("the companion's link did not come up (see companion.log)")
        parser = gcs_parser()
        i = 0
        last_tick = -1
        promised = -1  # the step this holder promised to acknowledge next ("until")
        tel_paused = False
        truth_ring = None  # the progress line's sim time once the clock is not heard
        while not stop["flag"]:
            if children["vehicle"].poll() is not None:
                break
            if children["companion"].poll() is not None and not (
                    standard and children["companion"].returncode == 0):
                raise GcsError(f"the companion exited ({children['companion'].returncode}); "
                               "see companion.log")
            if truth_rec is not None:
                while (ts := truth_sub.try_recv()) is not None:
                    data = ts.payload.to_bytes()
                    try:
                        truth_rec.json("/truth", float(json.loads(data)["t"]), data)
                    except (ValueError, KeyError, TypeError):
                        pass
            if clk is None:
                # nothing left to do at any tick (no command, no mission): the clock and
                # the telemetry are not listened to (250 ticks a second, each with its
                # telemetry attached, were most of this process's CPU in flight); only
                # the progress line reads the sim time, from the 50 Hz ground truth
                if truth_ring is not None and (ts := truth_ring.try_recv()) is not None:
                    sim_t = _truth_t(ts.payload.to_bytes(), sim_t)
                progress.update(sim_t)
                time.sleep(0.05)
                continue
            smp = clk.try_recv() if lockstep else None
            if lockstep and smp is None:
                if mission is None:
                    gs.link.discard()  # telemetry only matters to a command's acks
                time.sleep(0.002)
                progress.update(sim_t)
                continue
            if lockstep:
                try:
                    tick = parse_tick(smp.payload.to_bytes())
                except BadSample:
                    continue  # not a tick: a stranger's sample on the clock key
                if tick.step < last_tick:
                    continue
                last_tick, sim_t = tick.step, tick.t_ns * 1e-9
            else:
                st = gs.link.latest.get("ODOMETRY")
                gs.link.pump()
                sim_t = st.time_usec * 1e-6 if st is not None else 0.0
                time.sleep(0.01)
            if lockstep:
                gs.lockstep_step = last_tick  # companion commands served after this tick
            if mission is not None:
                mission.step(gs, sim_t, events)
            while i < len(steps) and steps[i].at_s <= sim_t + 1e-9:
                line = steps[i].gcs.replace("{run_dir}", str(run_dir)).replace(
                    "{sequence}", str(Path(a.sequence).resolve()) if a.sequence else "")
                out = run_command(gs, parser.parse_args(shlex.split(line)))
                events.append([sim_t, f"gcs {line}: {out}"])
                i += 1
            if paused and (i >= len(steps) or steps[i].at_s > 0):
                ack.put(json.dumps({"step": 0, "client": "gcs"}))  # play (vehicle --paused)
                events.append([sim_t, "gcs: clock started"])
                clock0 = time.perf_counter()  # the flight's wall time counts from here
                paused = False
                replay = time.monotonic() + 0.25
            elif standard and "--paused" in vcmd and sim_t == 0.0 and \
                    time.monotonic() > replay:  # not heard yet (this session had only
                ack.put(json.dumps({"step": 0, "client": "gcs"}))  # just connected):
                replay = time.monotonic() + 0.25                   # again until it runs
            if lockstep:
                period = a.lockstep_period
                nxt = FOREVER if i >= len(steps) else \
                    max(last_tick + 1, int(steps[i].at_s / period))
                if mission is not None:
                    nxt = min(nxt, last_tick + mission.every_ticks(period))
                # a holder is waited for only at the step it promised (AckGate): say it
                # again when the clock reaches that step or the promise gets shorter,
                # not every tick (one zenoh delivery and a JSON parse a tick saved)
                if holder_ack_due(last_tick, promised, nxt):
                    ack.put(json.dumps({"step": last_tick, "client": "gcs", "until": nxt}))
                    promised = nxt
                    if clock0 is None:  # tick 0 released: the flight's clock runs
                        clock0 = time.perf_counter()
                if i >= len(steps) and mission is None and not tel_paused:
                    gs.link.pause()  # no command left: the vehicle's telemetry unheard
                    tel_paused = True
                    clk.undeclare()  # and its clock: this holder promised FOREVER
                    clk = None
                    if progress.enabled:
                        truth_ring = session.declare_subscriber(
                            keys.key("truth", a.sysid), zenoh.handlers.RingChannel(1))
            progress.update(sim_t)
    except GcsError as e:
        error = str(e)
    except SessionError as e:
        error = str(e)
    finally:
        if keepalive is not None:
            keepalive.close()
        interrupted = stop["flag"] or error is not None
        try:
            if truth_rec is not None:
                truth_rec.close()
            if gs is not None and not standard:
                try:
                    gs.companion("record.stop", timeout=10.0)
                except GcsError as e:
                    events.append([sim_t, f"record stop: {e}"])
        finally:
            _stop_children(children, hurry=lambda: stop["count"] >= 2)
            if gs is not None:
                gs.close()
            if session is not None:
                session.close()
            for f in logs.values():
                f.close()
    try:
        return _finish(a, sc, run_dir, wall0, progress, sim_t, events, interrupted, stop,
                       error, children, cpu_flight=time.process_time() - cpu0,
                       clock0=clock0)
    finally:
        if stop["flag"]:
            # interrupted: a late Ctrl-C while exiting stays harmless.  Ignored, not a
            # Python handler: the interpreter resets Python handlers to the default at
            # shutdown, and a signal then would kill the process (exit -2, no summary line)
            for s in old:
                signal.signal(s, signal.SIG_IGN)
        else:
            for s, h in old.items():
                signal.signal(s, h)


class _Mission:
    """record-circle: the ground station flies the vehicle's own position controller
    along ``[trajectory]`` with SET_POSITION_TARGET_LOCAL_NED (position, velocity, yaw
    along the path) at ``rate_hz``; after ``offboard_after`` s of setpoints it asks for
    OFFBOARD, and the path's clock starts when OFFBOARD is granted."""

    def __init__(self, sc, rate_hz: float = 20.0, offboard_after: float = 1.2):
        from vtrack.ladder.model_tracking import desired_path
        self.sc, self.path = sc, desired_path(sc)
        self.rate_hz, self.offboard_after = rate_hz, offboard_after
        self.t_first = self.t_path0 = None
        self.next_t = 0.0

    def every_ticks(self, period: float) -> int:
        return max(1, int(round(1.0 / (self.rate_hz * period))))

    def step(self, gs, sim_t: float, events: list):
        import math

        from vtrack.ladder.model_tracking import desired_pose
        from vtrack.wire.mav import PX4, mavlink

        if sim_t + 1e-9 < self.next_t:
            return
        self.next_t = sim_t + 1.0 / self.rate_hz
        if self.t_first is None:
            self.t_first = sim_t
        tp = 0.0 if self.t_path0 is None else sim_t - self.t_path0
        x, R, _p, _t, v = desired_pose(self.path, self.sc, tp)
        yaw = math.atan2(R[1, 0], R[0, 0])
        if self.t_path0 is None:
            v = 0.0 * v
        gs.link.position_setpoint(float(x[0]), float(x[1]), float(x[2]), yaw, float(v[0]),
                                  float(v[1]), float(v[2]))
        if self.t_path0 is None and sim_t - self.t_first >= self.offboard_after:
            gs.command("offboard", mavlink.MAV_CMD_DO_SET_MODE,
                       mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4.MAIN_OFFBOARD)
            self.t_path0 = sim_t
            events.append([sim_t, "record: OFFBOARD, the path's clock starts"])
