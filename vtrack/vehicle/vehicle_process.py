"""``sitl vehicle``: the vehicle process — a thin shell around :class:`VehicleSim`.

It wires the simulation to
- zenoh (key space in :mod:`vtrack.wire.keys`): MAVLink out/in, camera frames, ground truth,
  and, in lockstep, the clock;
- UDP MAVLink links carrying the same stream, by default as PX4 SITL: to 127.0.0.1:14550
  (QGroundControl, MAVProxy) and 127.0.0.1:14540 (MAVSDK), both shifted by sysid − 1, each
  link answering whoever last sent to it;
- a clock: ``realtime`` (``--speed`` × wall time), ``lockstep`` (after each
  ``--lockstep-period`` of sim time the vehicle publishes a tick on ``clock`` — with the
  number of frames it counts, so clients can wait for them: with the render thread,
  those still rendering at the tick are published as they finish — and waits
  until ``--lockstep-clients`` clients have acknowledged it on ``clock/ack``: a client's
  MAVLink for the period rides on its ack as the sample's attachment, applied as the ack
  is taken, so the run is reproducible; MAVLink on ``mavlink/in`` is applied too), or
  ``free`` (as fast as possible).

- the camera's MAVLink protocol (component 100, in VehicleSim) and, with ``--video
  udp://HOST:PORT``, a live H.264 RTP stream of its frames (camera/stream.py).

On start it prints its endpoints on stderr (``zenoh on tcp/127.0.0.1:7447, MAVLink UDP →
127.0.0.1:14550, 127.0.0.1:14540``); a zenoh port already in use is one line naming it
and the flag to change it (exit status 2).

SIGINT and SIGTERM stop it cleanly: the loop ends, the zenoh session and sockets close,
and a summary (counters of packets, rejections, frames) is printed on stderr.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import time

from vtrack.wire import keys
from vtrack.wire.lockstep import Tick, TickTelemetry, tel_stamp
from vtrack.wire.session import DEFAULT_ENDPOINT
from vtrack.wire.timing import thread_cpu

__all__ = ["main", "build_parser", "default_endpoint"]


def default_endpoint(sysid: int) -> str:
    """tcp/127.0.0.1:7447 for vehicle 1, shifted by sysid − 1 for the others."""
    host, port = DEFAULT_ENDPOINT.rsplit(":", 1)
    return f"{host}:{int(port) + sysid - 1}"


def _hostport(s: str):
    host, _, port = s.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {s!r}")
    return host, int(port)


def _param(s: str):
    name, eq, val = s.partition("=")
    try:
        return name, float(val)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {s!r}") from None


class UdpLink:
    """One UDP MAVLink link, as PX4 SITL's: it always sends to its configured remote
    (QGroundControl's 14550, MAVSDK's 14540) and also answers up to ``MAX_PARTNERS`` peers
    that sent it valid MAVLink within ``PARTNER_S`` s (a tool on another port).  A stranger
    can add itself as a partner but never takes the telemetry away from the configured
    remote.  Closed by default: bound to loopback when the remote is on loopback."""

    MAX_PARTNERS = 4
    PARTNER_S = 10.0

    def __init__(self, remote):
        self.remote = tuple(remote)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        loop = self.remote[0].startswith("127.") or self.remote[0] == "localhost"
        self.sock.bind(("127.0.0.1" if loop else "0.0.0.0", 0))
        self.sock.setblocking(False)
        self.sent = self.received = 0
        self.partners: dict = {}  # (host, port) -> wall time last heard with valid MAVLink

    def destinations(self, now: float | None = None) -> list:
        now = time.monotonic() if now is None else now
        for a in [a for a, t in self.partners.items() if now - t > self.PARTNER_S]:
            del self.partners[a]
        return [self.remote] + [a for a in self.partners if a != self.remote]

    def heard(self, addr, now: float | None = None):
        """``addr`` sent valid MAVLink: answer it too (bounded, oldest forgotten)."""
        self.partners[tuple(addr)] = time.monotonic() if now is None else now
        while len(self.partners) > self.MAX_PARTNERS:
            del self.partners[min(self.partners, key=self.partners.get)]

    def send(self, data: bytes):
        for dest in self.destinations():
            try:
                self.sock.sendto(data, dest)
                self.sent += 1
            except OSError:
                pass  # nobody listening yet (ICMP port unreachable): keep flying

    def recv_all(self):
        """[(datagram, sender address)] waiting on the socket."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out  # e.g. ECONNREFUSED reported late on Linux
            self.received += 1
            out.append((data, addr))

    def close(self):
        self.sock.close()


def build_parser(prog="sitl vehicle") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Run one simulated vehicle: physics, "
                                 "pan-tilt camera, and a PX4-compatible flight controller "
                                 "speaking MAVLink over zenoh and UDP.")
    from vtrack.wire.mav import add_signing_argument
    add_signing_argument(ap)
    ap.add_argument("--scenario", default="leader-follow",
                    help="scenario name from scenarios/ or a TOML path (default leader-follow)")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    ap.add_argument("--fleet", default=keys.DEFAULT_FLEET, help="zenoh key prefix (default vtrack)")
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh endpoint to listen on (repeatable; default "
                         "tcp/127.0.0.1:7447 shifted by sysid-1)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to connect to, e.g. a router (repeatable)")
    ap.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file")
    ap.add_argument("--clock", choices=("realtime", "lockstep", "free"), default="realtime",
                    help="realtime (default), lockstep with the companion, or free-running")
    ap.add_argument("--speed", type=float, default=1.0, help="real-time factor in realtime mode")
    ap.add_argument("--paused", action="store_true",
                    help="realtime: start paused (as gz sim without -r) — the clock stays at "
                         "0, commands answered, until an ack of step 0 on clock/ack (sitl run "
                         "sends it once the scenario's t = 0 steps are done) or "
                         "--lockstep-timeout s")
    ap.add_argument("--lockstep-clients", type=int, default=1,
                    help="clients that must acknowledge each lockstep tick (default 1)")
    ap.add_argument("--lockstep-period", type=float, default=0.01,
                    help="sim seconds between lockstep ticks (default 0.01)")
    ap.add_argument("--lockstep-pipeline", action=argparse.BooleanOptionalAction, default=None,
                    help="pipelined lockstep: integrate a period while the clients compute; "
                         "their commands, attached to their acks, apply one period later "
                         "(default: the scenario's run.lockstep_pipeline)")
    ap.add_argument("--lockstep-lag", type=int, default=None, metavar="N",
                    help="pipelined lockstep's depth: at tick S wait for the acks of S - N, "
                         "so a client's commands apply N periods late (1 or 2; default: "
                         "$VTRACK_LOCKSTEP_LAG, else 1).  2 hides the hand-off's latency "
                         "behind a second period of integration")
    ap.add_argument("--lockstep-frame-lag", type=int, default=None, metavar="N",
                    help="lockstep with the render thread: a frame exposed in period P is "
                         "counted (and its render joined) by tick P + 1 + N (1 or 2; default: "
                         "$VTRACK_LOCKSTEP_FRAME_LAG, else 1).  2 gives a render two periods; "
                         "the run is the same as long as the companion's vision_latency_s "
                         "is at least N + 1 periods")
    ap.add_argument("--lockstep-timeout", type=float, default=30.0,
                    help="wall seconds to wait for a tick's acks before giving up and exiting "
                         "(default 30)")
    ap.add_argument("--mavlink-udp", action="append", type=_hostport, default=None,
                    metavar="HOST:PORT", help="UDP MAVLink remote (repeatable); replaces the "
                    "defaults 127.0.0.1:14550 and 127.0.0.1:14540 (each + sysid-1)")
    ap.add_argument("--no-udp", action="store_true", help="no UDP MAVLink links")
    ap.add_argument("--render-thread", action=argparse.BooleanOptionalAction, default=True,
                    help="render and encode camera frames on a worker thread while the "
                         "physics steps on (default on; in lockstep a frame is published "
                         "one tick later than inline, before the tick that counts it)")
    ap.add_argument("--start", choices=("ground", "air"), default="ground",
                    help="ground: disarmed below the scenario's start (default); air: armed, "
                         "holding at the scenario's start pose")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many simulated seconds (default 0: run until stopped)")
    ap.add_argument("--no-camera", action="store_true", help="do not render camera frames")
    ap.add_argument("--camera-rate", type=float, help="frames per second (default: scenario's)")
    ap.add_argument("--truth-rate", type=float, default=50.0,
                    help="ground-truth samples per second on zenoh (default 50, 0 = off)")
    ap.add_argument("--param", action="append", type=_param, default=[], metavar="NAME=VALUE",
                    help="set a flight-controller parameter at start (repeatable)")
    ap.add_argument("--home", default="47.397742,8.545594,488.0", metavar="LAT,LON,ALT",
                    help="home position (deg, deg, m AMSL of the ground)")
    ap.add_argument("--stats-out", metavar="FILE", help="write the exit summary as JSON here")
    ap.add_argument("--video", metavar="udp://HOST:PORT", type=_video_url, default=None,
                    help="stream the camera live as H.264 over RTP to HOST:PORT (the viewer's "
                         "address; QGroundControl listens on udp://127.0.0.1:5600); default off")
    ap.add_argument("--video-sdp", metavar="FILE",
                    help="with --video: write the stream's SDP here (for ffplay, VLC)")
    return ap


def _video_url(s: str):
    rest = s[len("udp://"):] if s.startswith("udp://") else None
    host, _, port = (rest or "").rpartition(":")
    if rest is None or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected udp://HOST:PORT, got {s!r}")
    return host, int(port)


def _start_video(args, sim):
    """The live RTP stream of --video, wired to the camera protocol; None without it.
    Raises SystemExit(2) with one line when it cannot run."""
    if args.video is None:
        return None
    if sim.camera_mav is None:
        print("sitl vehicle: --video needs the camera (drop --no-camera)", file=sys.stderr)
        raise SystemExit(2)
    try:
        from .camera.stream import VideoStreamer
        K = sim.camera_mav.K
        video = VideoStreamer(K.width, K.height, fps=sim.camera_mav.fps, dest=args.video)
        video.start()
    except ImportError as e:
        print(f"sitl vehicle: --video needs PyAV (pip install 'vtrack[video]'): {e}",
              file=sys.stderr)
        raise SystemExit(2) from None
    except (OSError, ValueError) as e:
        print(f"sitl vehicle: video: cannot send to udp://{args.video[0]}:{args.video[1]}: "
              f"{e}", file=sys.stderr)
        raise SystemExit(2) from None
    sim.camera_mav.streaming = True
    sim.camera_mav.bitrate_source = video.bitrate
    sim.camera_mav.uri = f"udp://0.0.0.0:{args.video[1]}"  # where the viewer listens
    sim.video = video
    if args.video_sdp:
        video.write_sdp(args.video_sdp)
    return video


def _zenoh_error(e, listen) -> str:
    """One line for a zenoh session that would not open (a port in use above all)."""
    import re
    text = str(e)
    m = re.search(r"bound to (\S+?):? ?\[", text) or re.search(r"(tcp/[0-9.:\[\]a-f]+)", text)
    ep = m.group(1).rstrip(":") if m else ", ".join(listen)
    if "in use" in text.lower():
        return (f"zenoh endpoint {ep} is already in use (another vehicle running?); choose "
                f"another with --listen ENDPOINT, or give a second vehicle --sysid N")
    return f"cannot open the zenoh session on {ep}: {text.splitlines()[0][:200]}"


def endpoints_line(listen, remotes, video=None) -> str:
    """``zenoh on tcp/127.0.0.1:7447, MAVLink UDP → 127.0.0.1:14550, 127.0.0.1:14540``."""
    udp = ", ".join(f"{h}:{p}" for h, p in remotes) if remotes else "off"
    line = f"zenoh on {', '.join(listen)}, MAVLink UDP → {udp}"
    if video is not None:
        line += f", video RTP → udp://{video[0]}:{video[1]}"
    return line


def _check(a) -> str | None:
    """Why the options cannot run (one line), or None (issue 13, the front door: as
    ``sitl run`` and ``sitl fleet`` check theirs)."""
    import math
    import os

    if not 1 <= a.sysid <= 255:
        return f"--sysid {a.sysid}: a MAVLink system id is 1..255"
    for flag in ("speed", "lockstep_period", "lockstep_timeout"):
        v = getattr(a, flag)
        if not math.isfinite(v) or v <= 0:
            return f"--{flag.replace('_', '-')} {v:g}: must be a finite number > 0"
    for flag in ("duration", "truth_rate"):
        v = getattr(a, flag)
        if not math.isfinite(v) or v < 0:
            return f"--{flag.replace('_', '-')} {v:g}: must be a finite number >= 0"
    if a.camera_rate is not None and not (math.isfinite(a.camera_rate) and a.camera_rate > 0):
        return f"--camera-rate {a.camera_rate:g}: must be a finite number > 0"
    for flag, env_name in (("lockstep_lag", "VTRACK_LOCKSTEP_LAG"),
                           ("lockstep_frame_lag", "VTRACK_LOCKSTEP_FRAME_LAG")):
        if getattr(a, flag) is None:  # the option's default: its variable, else 1
            env = os.environ.get(env_name, "").strip()
            try:
                setattr(a, flag, int(env) if env else 1)
            except ValueError:
                return f"{env_name}={env!r}: must be 1 or 2"
        if getattr(a, flag) not in (1, 2):
            return f"--{flag.replace('_', '-')} {getattr(a, flag)}: must be 1 or 2"
    if a.lockstep_clients < 1:
        return f"--lockstep-clients {a.lockstep_clients}: at least 1"
    if a.stats_out:
        d = os.path.dirname(os.path.abspath(a.stats_out))
        if not os.path.isdir(d) or os.path.isdir(a.stats_out):
            return f"--stats-out {a.stats_out}: cannot write there (no such folder, or a folder)"
    return None


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    why = _check(args)
    if why:
        print(f"sitl vehicle: {why}", file=sys.stderr)
        return 2
    from vtrack import config as scn
    from vtrack.wire.mav import apply_signing_argument
    from .telemetry import Home

    why = apply_signing_argument(args.signing_key)
    if why:
        print(f"sitl vehicle: {why}", file=sys.stderr)
        return 2
    from .vehicle_sim import VehicleSim

    from vtrack.wire.images import one_opencv_thread

    one_opencv_thread()
    try:
        sc = scn.load(args.scenario)
        lat, lon, alt = (float(v) for v in args.home.split(","))
        sim = VehicleSim(sc, args.sysid, args.start, Home(lat, lon, alt), dict(args.param),
                         camera=not args.no_camera, camera_rate=args.camera_rate)
    except (scn.ScenarioError, ValueError) as e:
        print(f"sitl vehicle: {e}", file=sys.stderr)
        return 2

    if args.lockstep_pipeline is None:
        args.lockstep_pipeline = bool(sc.run.lockstep_pipeline)
    lat = getattr(getattr(sc, "companion", None), "vision_latency_s", None)
    if args.clock == "lockstep" and args.lockstep_frame_lag > 1 and lat is not None and \
            lat < (1 + args.lockstep_frame_lag) * args.lockstep_period - 1e-9:
        # a frame counted that late reaches the companion after its result is due: the
        # run is still reproducible, but not the same as with --lockstep-frame-lag 1
        print(f"sitl vehicle: --lockstep-frame-lag {args.lockstep_frame_lag}: the scenario's "
              f"vision_latency_s {lat:g} is under {1 + args.lockstep_frame_lag} periods "
              f"({(1 + args.lockstep_frame_lag) * args.lockstep_period:g} s); frames will "
              f"be used later than their latency says", file=sys.stderr)
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    import zenoh

    from vtrack.wire.session import open_session

    listen = args.listen if args.listen is not None else [default_endpoint(args.sysid)]
    try:
        session = open_session(listen, args.connect, config_file=args.zenoh_config)
    except Exception as e:  # zenoh.ZError: a port in use, a bad endpoint
        print(f"sitl vehicle: {_zenoh_error(e, listen)}", file=sys.stderr)
        return 2
    links = []
    video = None
    try:
        if not args.no_udp:
            remotes = args.mavlink_udp or [("127.0.0.1", 14550 + args.sysid - 1),
                                           ("127.0.0.1", 14540 + args.sysid - 1)]
            try:
                links = [UdpLink(r) for r in remotes]
            except OSError as e:
                print(f"sitl vehicle: MAVLink UDP: cannot open a socket ({e.strerror}); "
                      f"change the remotes with --mavlink-udp HOST:PORT or use --no-udp",
                      file=sys.stderr)
                return 2
        try:
            video = _start_video(args, sim)
        except SystemExit as e:
            return int(e.code)
        print("sitl vehicle: " + endpoints_line(listen, [ln.remote for ln in links],
                                                args.video), file=sys.stderr, flush=True)
        k = lambda s: keys.key(s, args.sysid, args.fleet)  # noqa: E731
        pub_out = session.declare_publisher(k("mavlink/out"), express=True,
                                            priority=zenoh.Priority.INTERACTIVE_HIGH,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        pub_cam = session.declare_publisher(k("camera/jpeg"),
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        # truth is logged, never used for control; still never dropped (zenoh's default
        # congestion control drops a sample when the queue is full: a record flight's log
        # that lost its first truth sample moved track-circle's time origin by 20 ms)
        pub_truth = session.declare_publisher(k("truth"),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        pub_clock = session.declare_publisher(k("clock"), express=True,
                                              priority=zenoh.Priority.INTERACTIVE_HIGH,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        from vtrack.wire.handoff import HandoffChannel

        # clock/ack: the lockstep hand-off.  Queued on zenoh's side (a RingChannel: its
        # receive thread takes no GIL for an ack) and read by this loop blocking in
        # recv(), which releases the GIL (vtrack/wire/handoff.py): one GIL acquisition per
        # hand-off instead of two (the callback queue before session 10 waited for the GIL
        # on the receive thread, then again on this one).  Bounded by count (256 samples:
        # a few acks a tick are read every tick); a wait ends early by a local-only wake
        # sample: from mavlink/in's callback (below), from a UDP datagram or a deadline
        # (the waker thread, which select()s on the links' sockets)
        acks = HandoffChannel(session, k("clock/ack"), sockets=[ln.sock for ln in links])
        # mavlink/in: a byte-bounded queue called directly on zenoh's receiving thread
        # (BoundedChannel.handler), so it is filled in arrival order and a client's MAVLink
        # is queued before the ack it sends after it (same link, the ack at no higher
        # priority: the ack reaches the ring after this callback has queued the input).
        # Bounded by bytes and count: a flood the vehicle cannot parse as fast as it comes
        # (pymavlink, ~0.1-0.6 ms a sample) drops the oldest (counted: dropped_queue_full)
        # instead of queueing 10^5 samples (zenoh's FifoChannel(100000): +25 MB of RSS a
        # fuzz round).  A command sent after a flood still arrives; its COMMAND_ACK may
        # follow those of the flood's own commands (test_vehicle_fuzz: why it once saw
        # DENIED, docs/MAVLINK.md).  Each sample wakes a blocked wait for acks
        sub_in = _in_channel(IN_SAMPLES, IN_BYTES, acks.wake)
        in_sub = session.declare_subscriber(k("mavlink/in"), sub_in.handler())  # noqa: F841 (kept: declared)
        try:
            return _run(args, sim, stop, pub_out, pub_cam, pub_truth, pub_clock, sub_in,
                        acks, links)
        finally:
            acks.close()
    finally:
        for link in links:
            link.close()
        if video is not None:
            video.stop()
        session.close()


def _run(args, sim, stop, pub_out, pub_cam, pub_truth, pub_clock, sub_in, sub_ack, links):
    stats = {"mavlink_in_zenoh": 0, "mavlink_in_udp": 0, "mavlink_out": 0, "frames": 0,
             "lockstep_ticks": 0, "lockstep_timeouts": 0}

    def drain_inputs() -> int:
        n = 0
        while len(sub_in):  # (a deque's length: no lock, most physics steps have none)
            s = sub_in.try_recv()
            if s is None:
                break
            stats["mavlink_in_zenoh"] += 1
            sim.receive(s.payload.to_bytes())
            n += 1
        for link in links:
            for data, addr in link.recv_all():
                stats["mavlink_in_udp"] += 1
                if sim.receive(data):  # valid MAVLink (signed, with a key): answer it too
                    link.heard(addr)
                n += 1
        return n

    def publish_frames(frames):
        for fr in frames:
            if not fr.published:  # (the render thread's are put as they are encoded)
                pub_cam.put(fr.jpeg, attachment=fr.meta.to_json())
            stats["frames"] += 1
            if sim.video is not None:
                sim.video.push_jpeg(fr.jpeg, fr.meta.t_exposure_s)  # a queue put

    def publish(packets, stamp: int | None = None):
        # one zenoh sample per physics step holding that step's packets (a put costs
        # ~80 µs with a subscriber under load, whatever its size); one datagram per
        # packet on UDP, as PX4 SITL sends.  Lockstep: stamped with the first tick that
        # may use it (vtrack.wire.lockstep.tel_stamp)
        if packets:
            if stamp is None:
                pub_out.put(b"".join(packets))
            else:
                pub_out.put(b"".join(packets), attachment=tel_stamp(stamp))
        for pkt in packets:
            for link in links:
                link.send(pkt)
        stats["mavlink_out"] += len(packets)

    steps_per_tick = max(1, int(round(args.lockstep_period / sim.dt)))
    lockstep = args.clock == "lockstep"
    if getattr(args, "render_thread", False) and sim.camera is not None:
        sim.start_render_thread(hold=lockstep)  # lockstep: the ticks count them (below)
        # each frame put by the render thread as soon as it is encoded, in order (one
        # thread): a companion waiting for a frame its tick counts gets it then, not at
        # this loop's next physics step (or after its wait for acks); this loop still
        # joins the renders a tick counts before the next tick (take_frames), so every
        # frame is on the wire before that tick, as before
        sim.frame_sink = lambda fr: pub_cam.put(fr.jpeg, attachment=fr.meta.to_json())
    pipeline = lockstep and bool(getattr(args, "lockstep_pipeline", False))
    if lockstep:  # periods a client's commands apply late (0: not pipelined)
        stats["lockstep_lag"] = int(getattr(args, "lockstep_lag", 1) or 1) if pipeline else 0
    frame_lag = int(getattr(args, "lockstep_frame_lag", 1) or 1)
    if lockstep and sim.render_pool is not None:
        stats["lockstep_frame_lag"] = frame_lag
    attached: dict = {}  # step -> MAVLink blobs attached to its acks
    stats["mavlink_in_attached"] = 0
    due_t = None  # lockstep, render thread: the last tick counts the frames exposed before
    held: list = []  # lockstep: packets of the period's physics steps, sent with the tick
    tick_tel = TickTelemetry()  # lockstep: replies sent while waiting ride on the next tick
    released: dict = {}  # lockstep client -> first step it must acknowledge again
    truth_every = int(round(1.0 / (args.truth_rate * sim.dt))) if args.truth_rate > 0 else 0
    n_max = int(round(args.duration / sim.dt)) if args.duration > 0 else None
    if args.clock == "realtime" and getattr(args, "paused", False):
        hb = [0.0]  # paused: HEARTBEAT at 1 Hz of wall time (nothing else is scheduled)

        def serve_paused():
            if drain_inputs():
                publish(sim.replies())
            if time.perf_counter() >= hb[0]:
                hb[0] = time.perf_counter() + 1.0
                publish(sim.heartbeat())

        stats["paused_wall_s"] = _wait_for_go(sub_ack, args.lockstep_timeout, stop,
                                              serve_paused)
        stats["startup_cpu_s"] = round(time.process_time(), 3)  # (as lockstep's tick 0)
    wall0 = time.perf_counter()
    cpu0 = thread_cpu()
    result = 0
    from vtrack.wire.ticktrace import open_trace
    trace = open_trace("vehicle") if lockstep else None  # $VTRACK_TICK_TRACE (measuring)
    ns = time.perf_counter_ns
    while not stop["flag"] and (n_max is None or sim.k < n_max):
        if args.clock == "lockstep" and sim.k % steps_per_tick == 0:
            step_id = sim.k // steps_per_tick
            if trace is not None:
                tr_row = [step_id, ns(), time.thread_time_ns()]  # the period before done
            n_due = 0
            if sim.render_pool is not None:
                # render thread: this tick counts the frames exposed in the period before
                # last (a frame reaches the companion one period later than inline).  The
                # last tick's frames still rendering are waited for; this tick's are
                # published as their renders finish, while the physics steps on (below)
                if due_t is not None:
                    publish_frames(sim.take_frames(before_t=due_t))
                # --lockstep-frame-lag 2: one period later (the render gets two periods)
                due_t = sim.t - frame_lag * args.lockstep_period + 1e-9
                publish_frames(sim.take_frames(before_t=due_t, wait=False))
                n_due = sim.frames_before(due_t)
            # the period's packets in one sample (a put costs ~80 µs, whatever its size),
            # then the state at the tick's time, before the tick
            tel = held + sim.emit()
            t_tick = time.perf_counter()
            publish(tel, stamp=step_id)
            # and the same bytes on the tick itself, after the replies stamped for it: a
            # client reads its telemetry there, one sample a tick (vtrack.wire.lockstep)
            tel_bytes = tick_tel.attachment(tel)
            held.clear()
            tick = Tick(step_id, int(round(sim.t * 1e9)), stats["frames"] + n_due,
                        pipeline, telemetry=True).to_json()
            if trace is not None:
                tr_row += [ns(), time.thread_time_ns()]  # tick put begins
            pub_clock.put(tick, attachment=tel_bytes)
            sim.stages.add("tick publish", time.perf_counter() - t_tick)
            if trace is not None:
                tr_row.append(ns())  # tick put returned

            def while_waiting():
                # answer commands while the clock is held (a ground station that holds
                # the clock waits for its acks), at the current sim time
                if drain_inputs():
                    replies = sim.replies()
                    publish(replies, stamp=step_id + 1)  # after the tick: the next
                    tick_tel.replied(replies)  # and on the next tick

            t_wait = time.perf_counter()
            # pipelined: wait for the previous tick's acks (their commands apply now),
            # while the clients compute this one's; the first tick is waited for (the
            # clients join there), so its commands apply at once.  A holder (sitl run's
            # ground station) is waited for at this tick in both modes: what it sends
            # while it holds the clock applies here (vtrack.wire.lockstep.AckGate)
            # --lockstep-lag 2: wait for S − 2 (the clients have two periods of this
            # loop's integration to answer in; their commands apply two periods late)
            lag = min(int(getattr(args, "lockstep_lag", 1) or 1), step_id) if pipeline else 0
            wait_for = step_id - lag
            if n_due and lag == 0:  # the clients take this tick's frames before they ack it
                publish_frames(sim.take_frames(before_t=due_t))
            ok = _await_acks(
                sub_ack, step_id, args.lockstep_clients, args.lockstep_timeout, stop,
                # re-published with its telemetry for a client that joins late (at tick
                # 0 it may have subscribed after the tick: the same bytes either way)
                while_waiting, lambda: pub_clock.put(tick, attachment=tel_bytes), released,
                attached=attached,
                lag=lag,
                # woken by an ack, a mavlink/in sample (_in_channel) or a UDP datagram
                # (HandoffChannel's waker); else every 20-70 ms (republish, silence)
                poll_s=0.02, serve_last=True)
            if ok and step_id == 0:
                # the clock starts: what came before (scene, sessions, the clients' and
                # the ground station's t = 0 work at the held tick 0) is start-up, not flight
                stats["startup_cpu_s"] = round(time.process_time(), 3)
                stats["startup_wall_s"] = round(time.perf_counter() - wall0, 3)
            if ok and wait_for >= 0:
                # the period's MAVLink of each client rides on its ack (one sample a tick):
                # applied now, at the tick's time (pipelined: one period late)
                for blob in attached.pop(wait_for, []):
                    stats["mavlink_in_attached"] += 1
                    sim.receive(blob)
            sim.stages.add("lockstep wait" if step_id else "held at tick 0 (start-up)",
                           time.perf_counter() - t_wait)
            if trace is not None:
                # wait began, acks in hand and applied (wall, this thread's CPU)
                tr_row += [int(t_wait * 1e9), ns(), time.thread_time_ns(),
                           int(sim.stages.s.get("waiting for the render", 0.0) * 1e9)]
                trace.rows.append(tr_row)
            if not ok:
                if not stop["flag"]:
                    stats["lockstep_timeouts"] += 1
                    print(f"sitl vehicle: lockstep: no ack for step {step_id} within "
                          f"{args.lockstep_timeout:g} s; stopping", file=sys.stderr)
                    result = 3
                break
            stats["lockstep_ticks"] += 1
        t_in = time.perf_counter()
        drain_inputs()
        t_step = time.perf_counter()
        sim.stages.add("mavlink in", t_step - t_in)
        out, frames = sim.step()
        t_pub = time.perf_counter()
        if lockstep:
            held.extend(out)
        else:
            publish(out)
        publish_frames(frames)
        if due_t is not None:  # the last tick's frames whose renders have finished
            publish_frames(sim.take_frames(before_t=due_t, wait=False))
        if truth_every and sim.k % truth_every == 0:
            pub_truth.put(sim.truth_json())
        sim.stages.add("publish", time.perf_counter() - t_pub)
        if args.clock == "realtime":
            # Ahead of the wall clock: wait, but keep reading input and answer it at once
            # (at the current sim time), so a command's round trip is not a sleep long.
            while not stop["flag"]:
                ahead = sim.t / args.speed - (time.perf_counter() - wall0)
                if ahead <= 0.0:
                    break
                if drain_inputs():
                    publish(sim.replies())
                time.sleep(min(ahead, 0.0003))
    if held:
        publish(held)
    publish_frames(sim.take_frames())  # renders still in flight
    cpu1 = thread_cpu()  # (before the render thread ends)
    stats["lockstep_polls"] = released.get("polls", 0)  # wake-ups of the waits for acks
    sim.stop_render_thread()
    wall = time.perf_counter() - wall0
    gate = released.get("gate")
    if gate is not None:  # acks lost on the way (a later one answered) and acks refused
        stats["lockstep_late_answers"], stats["lockstep_acks_ignored"] = \
            gate.late_answers, gate.ignored
    summary = {"sysid": sim.sysid, "sim_time_s": sim.t, "wall_time_s": wall,
               "real_time_factor": sim.t / wall if wall > 0 else None, **stats,
               "parser_bad": sim.parser.bad, "parser_unknown": sim.parser.unknown,
               "parser_ok": sim.parser.received, "rejected": sim.fc.rejected,
               "foreign": sim.fc.foreign, "armed": sim.fc.armed, "mode": sim.fc.mode_name(),
               "events": sim.fc.events[-50:], "stages": sim.stages.as_dict(),
               "mavlink_in_types": dict(sorted(sim.received_types.items())),
               "cpu_s": time.process_time(),  # this process, all threads, user + sys
               # the flight loop's CPU per thread (main, render, zenoh's rx/tx/...), s
               "thread_cpu_s": {n: round(v - cpu0.get(n, 0.0), 3)
                                for n, v in sorted(cpu1.items(), key=lambda kv: -kv[1])}}
    full = {key: q.dropped for key, q in (("mavlink/in", sub_in), ("clock/ack", sub_ack))
            if getattr(q, "dropped", 0)}
    if full:
        summary["dropped_queue_full"] = full  # samples dropped by a full inbound queue
    if sim.video is not None:
        summary["video"] = sim.video.stats()
    if sim.camera_mav is not None:
        summary["camera_protocol"] = {"answered": sim.camera_mav.answered,
                                      "unsupported": sim.camera_mav.unsupported}
    print("sitl vehicle: " + json.dumps(summary), file=sys.stderr)
    if args.stats_out:
        with open(args.stats_out, "w") as f:
            json.dump(summary, f, indent=2)
    return result


def _wait_for_go(sub_ack, timeout, stop, serve) -> float:
    """``--paused``: hold the clock at 0 until any client acknowledges step 0 on
    ``clock/ack`` (a keep-alive does not count), serving input meanwhile; after
    ``timeout`` wall seconds without one, start anyway (said on stderr).  Returns the
    wall seconds paused."""
    from vtrack.wire.lockstep import BadSample, parse_ack

    t0 = time.perf_counter()
    while not stop["flag"]:
        s = sub_ack.try_recv()
        if s is not None:
            try:
                a = parse_ack(s.payload.to_bytes())
            except BadSample:
                continue
            if not a.alive and a.step == 0:
                break
            continue
        if time.perf_counter() - t0 > timeout:
            print(f"sitl vehicle: --paused: no start within {timeout:g} s; starting",
                  file=sys.stderr, flush=True)
            break
        serve()
        sub_ack.wait(0.002)
    return time.perf_counter() - t0


def _in_channel(maxlen: int, max_bytes: int, wake):
    """The ``mavlink/in`` queue (:class:`vtrack.wire.bounded.BoundedChannel`) whose every
    sample also calls ``wake`` (the ack channel's :meth:`WakeChannel.wake`): the lockstep
    wait for acks is woken by input as by an ack, so it needs no 1 ms timeout to read its
    input (a wake-up and a poll of every queue each time, 2-4 a tick before)."""
    from vtrack.wire.bounded import BoundedChannel

    return BoundedChannel(maxlen, max_bytes, on_sample=wake)


IN_SAMPLES = 4096  # mavlink/in samples queued at most (drained every physics step)
IN_BYTES = 4 << 20  # and bytes of them
MAX_ATTACHED = 65536  # bytes of MAVLink one ack may carry (a period's packets: ~100)


def _await_acks(sub_ack, step_id, n_clients, timeout, stop, while_waiting, republish,
                released=None, republish_every=0.25, attached=None, lag=0,
                poll_s=0.001, serve_last: bool = False) -> bool:
    """Wait for ``n_clients`` acks of ``step_id`` (``lag`` = 1, pipelined: of
    ``step_id − 1``, but a holder's of ``step_id``: :meth:`AckGate.waiting_for`).
    The tick is re-published every
    ``republish_every`` s meanwhile, so a client that joins late still sees it (clients
    must ignore ticks they have already answered).  An ack may carry ``"until": S``: that
    client need not acknowledge again before step S (a ground station that only holds the
    clock at its scheduled steps, see gcs/run.py).

    The acks go through :class:`vtrack.wire.lockstep.AckGate` (validated, a bad one
    dropped; the first ``n_clients`` names heard are the clients, others ignored), kept in
    ``released`` between calls.  ``timeout`` is a *silence* bound: it fails only when a
    client it waits for has sent neither an ack nor a keep-alive
    (``{"client": ..., "alive": true}``, which a client busy with a long command
    publishes) for ``timeout`` s of this wait."""
    from vtrack.wire.lockstep import AckGate, BadSample, parse_ack

    state = {} if released is None else released
    gate = state.get("gate")
    if gate is None:
        gate = state["gate"] = AckGate({}, admit=n_clients, started=time.perf_counter())
    now = time.perf_counter()
    wait0, next_pub = now, now + republish_every
    while not gate.answered(step_id, lag):
        s = sub_ack.try_recv()
        if s is None:
            now = time.perf_counter()
            if stop["flag"] or gate.silent_for(step_id, now, since=wait0, lag=lag) > timeout:
                return False
            if now > next_pub:
                republish()
                next_pub = now + republish_every
            while_waiting()
            state["polls"] = state.get("polls", 0) + 1
            if hasattr(sub_ack, "wait"):
                sub_ack.wait(poll_s)  # an ack wakes it at once; inputs every poll_s
            else:
                time.sleep(0.0002)
            continue
        try:
            ack = parse_ack(s.payload.to_bytes())
            if gate.offer(ack, time.perf_counter()) and attached is not None and \
                    ack.step is not None and s.attachment is not None and \
                    step_id - lag <= ack.step <= step_id + 1:
                # the client's MAVLink for that step rides on its ack (bounded: only for
                # the step waited for or the next, at most MAX_ATTACHED bytes)
                blob = s.attachment.to_bytes()
                if len(blob) <= MAX_ATTACHED:
                    attached.setdefault(ack.step, []).append(blob)
                else:
                    gate.ignored += 1
        except BadSample:
            gate.ignored += 1
    # what arrived before the last ack is served as in the wait, whether or not the wait
    # woke for it first: a client's mavlink/in sent before its ack is queued before the ack
    # (same link, one receive thread), and its replies then go out stamped for the next
    # tick in every run (read at once, the ack's ring could hand the ack over before the
    # wait had served the input: runs differed in the order of their replies).
    # ``serve_last``: sitl vehicle's HandoffChannel; the fleet's world (a WakeChannel) not
    if serve_last:
        while_waiting()
    gate.forget_before(step_id - 1 - lag)
    return True


if __name__ == "__main__":
    sys.exit(main())
