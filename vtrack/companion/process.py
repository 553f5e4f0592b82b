"""``sitl companion``: the process shell around :class:`vtrack.companion.core.Companion`.

It sees only what a real onboard computer would: camera frames (JPEG + FrameMeta) and the
vehicle's MAVLink telemetry, over zenoh.  The core does the rest; this module opens the
session (:class:`.links.Links`), runs one loop per clock mode and writes the exit
summary:

- :func:`run_lockstep` — one control period per vehicle tick.  Each frame's vision runs
  on a worker thread (``--vision-thread``, the default; OpenCV releases the GIL, so
  vision overlaps the control thread and the vehicle's stepping), started as the frame
  arrives (its arrival wakes the wait for the clock; :data:`EARLY_VISION`), in arrival
  order; the frame is logged and counted at the tick that counts it, after that tick's
  ack, and its result is joined and applied ``vision_latency_s`` after exposure, by a
  later tick, so a run is reproducible (the same results at the same ticks, thread or
  not, started early or not).
- :func:`run_realtime` — control periods at ``control_rate_hz`` of wall time; a worker
  thread takes the newest frame (older ones are dropped), so a frame in progress never
  delays a command.

The companion's state goes out on ``<fleet>/vehicle/<sysid>/companion/state`` at 10 Hz
(sim time); commands are served from ``companion/command`` (vtrack/companion/command_api).

**No command delays a setpoint** in real time: the heavy ones (reference and sequence
load: decoding, measuring) are prepared by a :class:`.links.CommandWorker` thread, and
their result is applied on the control thread at the next control period.  In lockstep a
command is still served synchronously between two ticks (so a run is reproducible), and a
background thread keeps the vehicle's clock alive meanwhile: a keep-alive on
``clock/ack`` every 0.5 s (vtrack/wire/lockstep.py), so the vehicle's ack timeout bounds
silence, not work.

**Liveness** (:class:`.links.Liveness`): once the vehicle has been heard, the companion
expects a telemetry sample or a clock tick (a waiting vehicle re-publishes its tick every
0.25 s) at least every ``--vehicle-timeout`` wall seconds (default 3), time it spends
serving a command itself not counted.  A silent vehicle (killed, stopped, unplugged): streaming
stops, and by default the log is closed and the process exits with status 3 and one line;
``--on-vehicle-loss idle`` keeps it running, idle, until a new follow/track.

Paths of ``record.start`` and ``sequence.load`` are confined to ``--data-dir`` (default
``./companion-data``; vtrack/companion/command_api.py).
"""

from __future__ import annotations

import argparse
import collections
import json
import signal
import sys
import threading
import time

import numpy as np

from vtrack.companion.config import CompanionConfig
from vtrack.companion.core import Companion
from vtrack.wire import keys
from vtrack.companion.links import CommandWorker, Links, Liveness
from vtrack.companion.realtime import run_realtime  # (real time: its own module)
from vtrack.wire.lockstep import BadSample, parse_tick
from vtrack.wire.timing import Stages, thread_cpu

__all__ = ["main", "build_parser", "make_companion", "Links", "run_lockstep", "run_realtime",
           "CommandWorker", "Liveness"]

def build_parser(prog="sitl companion") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Run the onboard companion: vision, "
                                 "estimator and the seed's leader-follower controller, "
                                 "commanding the vehicle over MAVLink on zenoh.  Tuning and "
                                 "rates not given here come from the scenario's [companion] "
                                 "and [run] tables.")
    from vtrack.wire.mav import add_signing_argument
    add_signing_argument(ap)
    ap.add_argument("--scenario", default="leader-follow",
                    help="scenario for gains, d*, rates, tuning and the pattern's shape "
                         "(default leader-follow)")
    ap.add_argument("--reference", metavar="IMAGE",
                    help="reference image F* (PNG or JPEG) of the leader's pattern (else the "
                         "ground station loads one: gcs reference load)")
    ap.add_argument("--intrinsics", metavar="FILE",
                    help="the reference's intrinsics (OpenCV calibration YAML/JSON)")
    ap.add_argument("--follow", action="store_true",
                    help="start following at once (needs --reference); else wait for the "
                         "ground station's follow command")
    ap.add_argument("--record", metavar="DIR",
                    help="record flight.mcap and flight.tlog into DIR from the start")
    ap.add_argument("--sysid", type=int, default=1, help="vehicle's MAVLink system id")
    ap.add_argument("--fleet", default=keys.DEFAULT_FLEET, help="zenoh key prefix")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to connect to (repeatable; default: the vehicle's "
                         "tcp/127.0.0.1:7447 + sysid-1)")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="zenoh JSON5/YAML config file (TLS, access control, ...: "
                         "docs/DEPLOY.md); --connect endpoints are added to it")
    ap.add_argument("--data-dir", metavar="DIR", default="companion-data",
                    help="the only folder record and sequence paths may name (relative "
                         "paths are taken from it; default ./companion-data)")
    ap.add_argument("--lockstep", action="store_true",
                    help="answer the vehicle's lockstep ticks (run it with --clock lockstep)")
    ap.add_argument("--vision-thread", action=argparse.BooleanOptionalAction, default=True,
                    help="lockstep: run each frame's vision on a worker thread, joined at the "
                         "tick its result is due at (default on; the results are the same)")
    ap.add_argument("--vehicle-timeout", type=float, default=None, metavar="S",
                    help="wall seconds without telemetry or a clock tick after which the "
                         "vehicle is lost (default 3; with --lockstep 30, the vehicle's own "
                         "ack timeout: a lockstep pair goes at the slower one's pace, and "
                         "on a loaded machine a starved vehicle is slow, not gone)")
    ap.add_argument("--on-vehicle-loss", choices=("exit", "idle"), default="exit",
                    help="a lost vehicle: stop streaming, close the log and exit 3 "
                         "(default), or stop streaming and idle until it is back")
    t = ap.add_argument_group("rates and tuning (default: the scenario's)")
    t.add_argument("--control-rate", type=float, help="control periods per second in real "
                   "time (lockstep: one per tick); default [run] control_rate_hz")
    t.add_argument("--telemetry-rate", type=float, help="ODOMETRY and gimbal status rate "
                   "asked of the vehicle (Hz); default [run] telemetry_rate_hz")
    t.add_argument("--vision-latency", type=float, help="lockstep only: sim seconds from "
                   "exposure to using a frame; default [companion] vision_latency_s")
    t.add_argument("--estimator-gain", type=float, help="share of each frame's innovation "
                   "taken by the estimator; default [companion] estimator_gain")
    t.add_argument("--estimator-drift-gain", type=float, help="gain of the estimator's "
                   "leader-motion drift rates (0: none); default [companion] estimator_drift_gain")
    t.add_argument("--estimator-spread-frames", type=float, help="spread each frame's "
                   "correction over this many frame periods (0: a step); default [companion] "
                   "estimator_spread_frames")
    t.add_argument("--offboard-after", type=float, help="seconds of streaming before asking "
                   "for OFFBOARD; default [companion] offboard_after_s")
    t.add_argument("--offboard-timeout", type=float, help="seconds from the first OFFBOARD "
                   "request without a grant before giving up; default [companion] "
                   "offboard_timeout_s")
    t.add_argument("--loss-hold", type=float, help="seconds without vision before holding; "
                   "default [companion] loss_hold_s")
    t.add_argument("--loss-stop", type=float, help="seconds without vision before streaming "
                   "stops (vehicle failsafe); default [companion] loss_stop_s")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many sim seconds (0: until stopped)")
    ap.add_argument("--stats-out", metavar="FILE", help="write the exit summary as JSON here")
    s = ap.add_argument_group(
        "standard link (a real drone: no zenoh; vtrack/companion/standard_link.py)")
    s.add_argument("--mavlink", metavar="URL",
                   help="fly over this pymavlink connection instead of zenoh: "
                        "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyX[,BAUD]; "
                        "real time only, needs --follow (no command API)")
    s.add_argument("--video", metavar="URL",
                   help="with --mavlink: frames from a video source decoded by FFmpeg "
                        "(PyAV): an SDP file (RTP/H.264), rtsp://, udp:// (MPEG-TS), "
                        "/dev/videoN or a file")
    s.add_argument("--calibration", metavar="FILE",
                   help="with --video: the camera's OpenCV calibration YAML (camera_matrix, "
                        "distortion_coefficients, image_width, image_height)")
    s.add_argument("--video-demux", choices=("auto", "ffmpeg"), default="auto",
                   help="an SDP of RTP/H.264: depacketize on the RTP marker bit, a frame "
                        "less latency (auto, default) or with FFmpeg's RTP demuxer (ffmpeg)")
    s.add_argument("--video-delay", type=float, default=0.0, metavar="S",
                   help="the video pipeline's least exposure → decoded delay, subtracted "
                        "from the mapped exposure times (default 0)")
    s.add_argument("--hover-thrust", type=float, metavar="T",
                   help="PX4's normalised hover thrust (default: MPC_THR_HOVER read from "
                        "the autopilot, else the airframe's m g / thrust_max)")
    s.add_argument("--pace", choices=("telemetry", "clock"), default="telemetry",
                   help="a control period per new autopilot state (ODOMETRY and its "
                        "gimbal status, as lockstep's ticks: default) or on a wall-clock "
                        "grid at control_rate_hz, a vision result running one at once "
                        "(clock, as before)")
    s.add_argument("--dry-run", action="store_true",
                   help="compute and log every command but send no setpoint, mode change "
                        "or gimbal command (ground checks, props off)")
    return ap


def make_companion(args) -> Companion:
    """The core from parsed flags: scenario, config, reference.  Raises ScenarioError,
    VisionError or ValueError with the reason to print."""
    from vtrack import config as scn

    import math

    if not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid {args.sysid}: a MAVLink system id is 1..255")
    if args.vehicle_timeout is None:
        args.vehicle_timeout = LOCKSTEP_VEHICLE_TIMEOUT_S if args.lockstep else 3.0
    for flag in ("duration", "vehicle_timeout"):
        v = getattr(args, flag)
        if not (math.isfinite(v) and (v > 0 or (flag == "duration" and v == 0))):
            raise ValueError(f"--{flag.replace('_', '-')} {v:g}: must be a finite number "
                             + (">= 0" if flag == "duration" else "> 0"))
    sc = scn.load(args.scenario)
    cfg = CompanionConfig.from_args(sc, args)
    for name in ("control_rate_hz", "telemetry_rate_hz"):
        v = getattr(cfg, name)
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"--{name[:-3].replace('_', '-')} {v:g}: must be a finite "
                             "number > 0")
    if bool(args.reference) != bool(args.intrinsics):
        raise ValueError("--reference and --intrinsics go together")
    from vtrack.companion.missions import for_scenario
    try:
        ref = for_scenario(sc).load_reference(args.reference, args.intrinsics) \
            if args.reference else None
    except SystemError:  # OpenCV's parser on a garbage file (cv2.error is caught below)
        raise ValueError(f"{args.intrinsics}: not an OpenCV calibration file (YAML/JSON)") \
            from None
    launch = {k: v for k, v in vars(args).items() if k not in ("reference", "intrinsics")}
    return Companion(sc, ref, cfg, follow=args.follow, launch=launch,
                     data_dir=_data_dir(args.data_dir))


def _data_dir(path: str):
    from pathlib import Path

    d = Path(path).resolve()  # created by the first record.start that needs it
    if d.exists() and not d.is_dir():
        raise ValueError(f"--data-dir {path}: exists and is not a folder")
    return d


#: Lockstep: the longest the companion sleeps between ticks with nothing queued, s.  A
#: tick wakes it at once (the clock channel's event); this bounds only how late a ground
#: command, the log's truth samples and the vehicle-lost check (3 s) are looked at.  It
#: was 1 ms: three companions of a fleet waiting on one world woke ≈ 8 times a tick for
#: nothing, ≈ 40 µs of Python each (docs/FLEET.md, "Where the CPU goes").
IDLE_WAIT_S = 0.01
# --vehicle-timeout's default in lockstep (sitl vehicle's --lockstep-timeout default): under
# a full test suite beside two CPU hogs and other benches (load 20-30), 3 s of a starved
# vehicle's silence ended 7 lockstep flights with "vehicle lost" (make test-under-load)
LOCKSTEP_VEHICLE_TIMEOUT_S = 30.0
#: Lockstep with a vision thread: sys.setswitchinterval (CPython's default 5 ms), the
#: longest the control thread waits for the GIL once it asks for it back.  A/B of
#: bench/sitl_run.py --duration 30, two rounds (load 9-12), companion CPU per simulated s:
#: 5 ms 347, 316; 0.5 ms 300, 301; 0.1 ms 350, 294 (env VTRACK_SWITCH_INTERVAL_S, benches)
SWITCH_INTERVAL_S = float(__import__("os").environ.get("VTRACK_SWITCH_INTERVAL_S", "0.0005"))
#: Lockstep with a vision thread: a frame's vision starts as the frame arrives (its
#: arrival wakes the wait for the clock), not after the ack of the tick that counts it;
#: the result is still applied at the tick its latency says, so a run is the same byte
#: for byte (issue 12, docs/DESIGN.md turn 12).  VTRACK_EARLY_VISION=0: as before (A/B)
EARLY_VISION = __import__("os").environ.get("VTRACK_EARLY_VISION", "1") != "0"


def _tick_of(smp) -> dict | None:
    """A validated tick (vtrack.wire.lockstep), as the dict Companion.tick takes."""
    try:
        return parse_tick(smp.payload.to_bytes()).as_dict()
    except BadSample:
        return None


def run_lockstep(comp, links, args, stop, stages):
    """One control period per tick, until ``stop`` or ``--duration``."""
    frames_seen, last_tick, last_state = 0, -1, -1.0
    from vtrack.wire.images import one_opencv_thread

    one_opencv_thread()  # as the vehicle and the real-time companion (tune_runtime)
    if getattr(args, "vision_thread", False):
        from concurrent.futures import ThreadPoolExecutor

        # the control thread gives the GIL up many times a tick (each zenoh put, a lock,
        # a wait) and then queues behind the vision thread's Python for up to the switch
        # interval: 5 ms by default, a tick's budget 4 ms of sim time
        sys.setswitchinterval(SWITCH_INTERVAL_S)

        comp.vision_pool = ThreadPoolExecutor(1, thread_name_prefix="vision")
    cpu0 = thread_cpu()
    try:
        _lockstep_loop(comp, links, args, stop, stages, frames_seen, last_tick, last_state)
    finally:
        # CPU of each thread over the loop, before the vision thread ends (the summary)
        comp.thread_cpu_s = {n: round(v - cpu0.get(n, 0.0), 3) for n, v in thread_cpu().items()}
        if comp.vision_pool is not None:
            comp.vision_pool.shutdown(wait=True, cancel_futures=True)
            comp.vision_pool = None


class _Inbox:
    """Lockstep, vision started on arrival (:data:`EARLY_VISION`): the camera samples
    taken ahead of the tick that counts them, in arrival order, one entry a sample:
    ``[frame or None (a bad sample), started, time taken]`` (``started``:
    ``Companion.start_vision``'s)."""

    def __init__(self, comp, links):
        self.comp, self.links = comp, links
        self.q = collections.deque()

    def take(self, limit: int | None = None) -> int:
        """Take what has arrived (at most ``limit`` entries queued), start its vision."""
        lim = None if limit is None else self.links.taken + max(0, limit - len(self.q))
        got = self.links.take_frames(limit=lim, placeholders=True)
        now = time.perf_counter()
        self.q.extend([f, None, now] for f in got)
        if got:
            self.start()
        return len(got)

    def start(self):
        """Every queued frame's vision started on the current vision, in order: a frame
        started on another one (a reference loaded meanwhile: every queued frame then
        was) is started again, so the current vision sees them in arrival order."""
        v = self.comp.vision
        if v is None:
            return
        for e in self.q:
            if e[0] is not None and (e[1] is None or e[1][0] is not v):
                e[1] = self.comp.start_vision(e[0][0], e[0][1])

    def pop(self, n: int, stages=None) -> list:
        """The first ``n`` entries' frames, as ``(data, meta, meta_json, started)``;
        ``stages`` gets how long each was in hand before its tick (its vision's head start
        over starting it at the tick)."""
        self.start()
        out = []
        now = time.perf_counter()
        for _ in range(min(n, len(self.q))):
            f, st, t_in = self.q.popleft()
            if f is not None:
                out.append((*f, st))
                if stages is not None:
                    stages.add("frames in hand before their tick", now - t_in)
        return out


def _lockstep_loop(comp, links, args, stop, stages, frames_seen, last_tick, last_state):
    from vtrack.wire.ticktrace import open_trace
    trace = open_trace("companion")  # $VTRACK_TICK_TRACE (measuring): None when unset
    ns = time.perf_counter_ns
    w0 = last_put = 0
    inbox = _Inbox(comp, links) if EARLY_VISION and comp.vision_pool is not None else None
    while not stop.is_set():
        if links.serve_commands(comp):
            links.alive.busy_until(time.perf_counter())  # our own work is not silence
        if inbox is not None:
            inbox.take()  # frames that arrived ahead of their tick: their vision starts
        smp = links.clk.try_recv()
        if smp is None:
            links.drain_tel(comp, stages, upto=last_tick)
            links.drain_logged(comp)
            if links.alive.lost(time.perf_counter()):
                if not _vehicle_lost(comp, links, args):
                    return
            t0 = time.perf_counter()
            if trace is not None:
                w0 = ns()
            links.clk.wait(IDLE_WAIT_S)  # woken by the tick at once
            stages.add("waiting for the clock", time.perf_counter() - t0)
            continue
        if trace is not None:
            t_in = ns()  # the tick in hand; began waiting (now, if it did not wait)
            tr_row = [w0 if w0 > last_put else t_in, t_in, time.thread_time_ns()]
        tick = _tick_of(smp)
        if tick is None:
            links.bad += 1
            continue
        links.alive.heard()
        if tick["step"] <= last_tick:
            links.ack(tick["step"])  # a re-published tick: its ack may have been lost
            continue
        last_tick = tick["step"]
        if last_tick >= 1 and comp.startup_cpu_s is None:
            # the clock has left tick 0, where it is held for the t = 0 commands (a
            # reference, a sequence measured): what this process spent until now is
            # start-up, not flight (summary.json ``startup_cpu_s``)
            comp.startup_cpu_s = round(time.process_time(), 3)
        # the state at the tick, not later: the tick's own attachment, or (a vehicle whose
        # ticks do not carry it: the fleet's world) mavlink/out up to this tick
        if tick.get("telemetry"):
            att = smp.attachment
            links.tick_telemetry(comp, stages, last_tick,
                                 att.to_bytes() if att is not None else None)
        else:
            links.drain_tel(comp, stages, upto=last_tick)
        # every frame the vehicle has published before this tick, in order (the tick says
        # how many), so that a lockstep run is reproducible
        want = int(tick.get("frames", 0))
        new_frames = []
        if inbox is not None:
            need = want - frames_seen  # taken ahead already, or still to come
            if len(inbox.q) < need:
                deadline = time.perf_counter() + 5.0
            while len(inbox.q) < need and time.perf_counter() < deadline:
                if not inbox.take(limit=need):
                    links.cam.wait(0.002)  # woken by the frame's arrival
            k = min(need, len(inbox.q))
            new_frames = inbox.pop(k, stages)
            frames_seen += k
        if frames_seen < want and inbox is None:
            deadline = time.perf_counter() + 5.0
        while inbox is None and frames_seen < want and time.perf_counter() < deadline:
            before = links.taken
            got = links.take_frames(limit=links.taken + want - frames_seen)
            if links.taken == before:
                # woken by the frame's arrival (a 0.2 ms sleep polled: ≈ 0.47 ms a call
                # in cProfile, the GIL taken back from the vision thread each time)
                links.cam.wait(0.002)
            frames_seen += links.taken - before
            new_frames += got
        if frames_seen < want:
            # a frame the tick counts never came (5 s): count it lost and go on from the
            # tick's count, or every later tick would wait out this deadline again
            links.frames_missing += want - frames_seen
            print(f"sitl companion: tick {last_tick}: {want - frames_seen} camera frame(s) "
                  f"the vehicle published never arrived; counted lost", file=sys.stderr,
                  flush=True)
            frames_seen = want
        if trace is not None:
            tr_row.append(ns())  # the tick's frames in hand
        t0 = time.perf_counter()  # (not a `with stages(...)`: ≈ 2 µs a tick less)
        packets = comp.tick(tick)
        stages.add("control", time.perf_counter() - t0)
        # the period's packets ride on the ack: one zenoh sample a tick (a put costs
        # 20-200 µs here), applied by the vehicle as it takes the ack
        if trace is not None:
            tr_row += [ns(), time.thread_time_ns()]  # ack put begins
        links.ack(last_tick, b"".join(packets))
        links.last_tick = last_tick  # commands stamped with this tick may be served now
        if trace is not None:
            last_put = ns()  # ack put returned
            trace.rows.append([last_tick] + tr_row + [last_put, int(comp.vision_wait_s * 1e9)])
        # vision after the ack, while the vehicle steps on (the log keeps this order): on
        # the worker thread, or here
        for data, meta, meta_json, *started in new_frames:
            with stages("vision (after the ack)" if comp.vision_pool is None else
                        "frames handed to vision"):
                comp.feed_frame(data, meta, meta_json, comp.cfg.vision_latency_s,
                                started=started[0] if started else None)
        t0 = time.perf_counter()
        links.drain_logged(comp)
        stages.add("log truth + others' MAVLink", time.perf_counter() - t0)
        last_state = _publish_state(comp, links, last_state)
        if args.duration and comp.t >= args.duration:
            break


def _vehicle_lost(comp, links, args) -> bool:
    """The vehicle fell silent: stop streaming; True to go on (idle), False to exit."""
    why = (f"no telemetry or clock tick for {links.alive.bound:g} s (wall)")
    links.send(comp.vehicle_lost(why))
    links.lost = why
    _publish_state(comp, links, -1e9)
    if args.on_vehicle_loss == "idle":
        links.alive.last = None  # wait for it to come back, say it again if it goes again
        print(f"sitl companion: vehicle lost: {why}; idle", file=sys.stderr, flush=True)
        return True
    return False


def _publish_state(comp, links, last_state: float) -> float:
    """The state at 10 Hz of sim time (also logged); returns when it was last sent."""
    if comp.t - last_state < 0.1:
        return last_state
    st = comp.state().to_dict()
    links.pub_state.put(json.dumps(st))
    if comp.recorder is not None:
        comp.recorder.json("/companion/state", comp.t, st)
    return comp.t


def summary(comp, stages, links=None) -> dict:
    if comp.recorder is not None:
        stages.add("recorder (its own thread)", comp.recorder.busy_s)
    stages.add("recorder (its own thread)", comp.recorder_busy_s)
    if comp.vision_wait_s:
        stages.add("waiting for vision (inside control)", comp.vision_wait_s)
    s = {"t": comp.t, **comp.counts, "mode": comp.mode, "events": comp.events[-30:],
         "vision_ms": _percentiles(comp.vision_ms),
         "exposure_to_command_ms": _percentiles(comp.exposure_to_command_ms),
         "stages": stages.as_dict(),
         "cpu_s": time.process_time()}  # this process, all threads, user + sys
    if getattr(comp, "startup_cpu_s", None) is not None:
        s["startup_cpu_s"] = comp.startup_cpu_s  # of cpu_s, before the clock left tick 0
    if getattr(comp, "thread_cpu_s", None):
        s["thread_cpu_s"] = comp.thread_cpu_s  # lockstep: each thread's CPU over the loop
    if comp.preempted:
        s["preempted"] = comp.preempted
    if links is not None and links.bad:
        s["bad_samples"] = links.bad
    if links is not None and links.rejected_frames:
        s["rejected_frames"] = links.rejected_frames
    if links is not None and links.frames_missing:
        s["frames_missing"] = links.frames_missing  # counted by a tick, never received
    full = {} if links is None else {k: q.dropped for k, q in links.queues.items() if q.dropped}
    if full:
        s["dropped_queue_full"] = full  # samples dropped by a full inbound queue, per key
    if links is not None and getattr(links, "lost", None):
        s["vehicle_lost"] = links.lost
    if getattr(comp, "realtime", None) is not None:
        s["realtime"] = comp.realtime.as_dict()  # lateness, wall exposure → command
    return s


def _record_args(args, comp) -> dict:
    """``record.start``'s arguments for ``--record``: the metadata ``sitl run`` used to
    send with the command (scenario file, name, seed, clock), so that a run can record from
    the companion's start — before its first tick, whose telemetry the estimator takes —
    and ``sitl replay`` feeds a fresh companion every input the live one had."""
    import time as _time

    return {"dir": args.record, "epoch_unix": _time.time(),
            "metadata": {"scenario": str(args.scenario), "scenario_name": comp.sc.name,
                         "seed": comp.sc.seed,
                         "clock": "lockstep" if getattr(args, "lockstep", False)
                         else "realtime"}}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.mavlink or args.video or args.calibration or args.dry_run:
        return main_standard(args)  # no zenoh at all on this path
    from vtrack import config as scn
    from vtrack.wire.mav import apply_signing_argument

    why = apply_signing_argument(args.signing_key)
    if why:
        print(f"sitl companion: {why}", file=sys.stderr)
        return 2
    from vtrack.companion.vision.result import VisionError
    from vtrack.wire.session import SessionError, check_config_file, open_session

    try:
        if args.zenoh_config:
            check_config_file(args.zenoh_config)
        comp = make_companion(args)
    except (scn.ScenarioError, VisionError, ValueError) as e:  # SessionError included
        print(f"sitl companion: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # cv2.error on a garbage reference: still one line
        print(f"sitl companion: {type(e).__name__}: {str(e).strip().splitlines()[-1][:200]}",
              file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())

    try:
        session = open_session(connect=args.connect or [
            f"tcp/127.0.0.1:{7447 + args.sysid - 1}"], config_file=args.zenoh_config)
    except SessionError as e:
        print(f"sitl companion: {e}", file=sys.stderr)
        return 2
    links = None
    try:
        links = Links(session, args.sysid, args.fleet, args.lockstep, args.vehicle_timeout,
                      frame_wakes=EARLY_VISION and bool(getattr(args, "vision_thread", False)))
        stages = Stages()
        if args.record:  # before the first tick is read: the log holds every input
            r = comp.command("record.start", _record_args(args, comp))
            if not r.ok:
                print(f"sitl companion: --record: {r.reason}", file=sys.stderr)
                return 2
        (run_lockstep if args.lockstep else run_realtime)(comp, links, args, stop, stages)
        if comp.recorder is not None and links.lost and args.on_vehicle_loss == "exit":
            comp.command("record.stop")  # closed cleanly, its last command logged
        s = summary(comp, stages, links)
        print("sitl companion: " + json.dumps(s), file=sys.stderr)
        if args.stats_out:
            with open(args.stats_out, "w") as f:
                json.dump(s, f, indent=2)
        if links.lost and args.on_vehicle_loss == "exit":
            print(f"sitl companion: vehicle lost: {links.lost}; stopped streaming, log "
                  "closed, exiting", file=sys.stderr)
            return 3
        return 0
    finally:
        stop.set()
        try:
            if links is not None:
                links.close()
            if comp.recorder is not None:
                comp.recorder.close()
        finally:
            session.close()  # always: an unclosed session keeps a crashed process alive


def _percentiles(xs) -> dict | None:
    if not xs:
        return None
    a = np.asarray(xs, dtype=float)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)),
            "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99))}


def main_standard(args) -> int:
    """``--mavlink URL [--video URL --calibration FILE] [--dry-run]``: the companion on
    standard interfaces only (vtrack/companion/standard_link.py); no zenoh is imported."""
    from vtrack import config as scn
    from vtrack.companion.standard import CalibrationError, load_calibration
    from vtrack.companion.standard_link import (LinkError, MavlinkLink, StandardLink,
                                                check_mavlink_url, open_video, run_standard)
    from vtrack.companion.vision.result import VisionError

    def fail(why: str, code: int = 2) -> int:
        print(f"sitl companion: {why}", file=sys.stderr)
        return code

    if not args.mavlink:
        return fail("--video, --calibration and --dry-run go with --mavlink URL")
    try:
        check_mavlink_url(args.mavlink)
    except ValueError as e:
        return fail(str(e))
    if args.lockstep:
        return fail("--lockstep needs vtrack's zenoh clock: not with --mavlink")
    if args.connect or args.zenoh_config:
        return fail("--connect/--zenoh-config are zenoh options: not with --mavlink")
    if args.video and not args.calibration:
        return fail("--video needs --calibration FILE (the camera's OpenCV calibration)")
    if args.calibration and not args.video:
        return fail("--calibration goes with --video URL")
    if not args.follow:
        return fail("--mavlink has no command API: give --follow (with --reference and "
                    "--intrinsics)")
    if args.hover_thrust is not None and not 0.0 < args.hover_thrust < 1.0:
        return fail(f"--hover-thrust {args.hover_thrust:g}: must be in (0, 1)")
    from vtrack.wire.mav import apply_signing_argument  # before any Codec/Parser is made

    why = apply_signing_argument(args.signing_key)
    if why:
        return fail(why)
    try:
        check_mavlink_url(args.mavlink)
        calib = load_calibration(args.calibration) if args.calibration else None
        comp = make_companion(args)
    except (scn.ScenarioError, VisionError, ValueError) as e:  # CalibrationError included
        return fail(str(e))
    except Exception as e:  # cv2.error on a garbage reference: still one line
        return fail(f"{type(e).__name__}: {str(e).strip().splitlines()[-1][:200]}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    link = None
    try:
        try:
            mav = MavlinkLink(args.mavlink, args.sysid)
            video = open_video(args.video, args.video_demux).start() if args.video else None
            link = StandardLink(comp, mav, video, calib, dry_run=args.dry_run,
                                video_delay_s=args.video_delay, hover=args.hover_thrust,
                                vehicle_timeout=args.vehicle_timeout)
        except (LinkError, ValueError) as e:
            return fail(str(e))
        if video is not None:
            video.opened.wait(15.0)  # FFmpeg has bound its sockets (or failed)
            if video.error:
                return fail(video.error)
        print(f"sitl companion: MAVLink {args.mavlink}, video {args.video or 'none'}"
              + (", DRY RUN (no setpoint, mode or gimbal command is sent)"
                 if args.dry_run else ""), file=sys.stderr, flush=True)
        if args.record:
            r = comp.command("record.start", _record_args(args, comp))
            if not r.ok:
                return fail(f"--record: {r.reason}")
        stages = Stages()
        try:
            run_standard(comp, link, args, stop, stages)
        except LinkError as e:
            return fail(str(e))
        if comp.recorder is not None:
            comp.command("record.stop")
        s = summary(comp, stages)
        s["standard_link"] = link.stats()
        s["zenoh_loaded"] = "zenoh" in sys.modules
        if link.lost:
            s["vehicle_lost"] = link.lost
        print("sitl companion: " + json.dumps(s), file=sys.stderr)
        if args.stats_out:
            with open(args.stats_out, "w") as f:
                json.dump(s, f, indent=2)
        if link.lost and args.on_vehicle_loss == "exit":
            return fail(f"vehicle lost: {link.lost}; stopped streaming, exiting", 3)
        return 0
    finally:
        stop.set()
        if link is not None:
            link.close()
        if comp.recorder is not None:
            comp.recorder.close()
