"""``sitl companion``: the onboard companion process for leader-following.

It sees only what a real onboard computer would: camera frames (JPEG + FrameMeta) and
the vehicle's MAVLink telemetry (ODOMETRY for v_IF^F and ω_IF^F, GIMBAL_DEVICE_ATTITUDE_
STATUS for θ_c, θ̇_c, HEARTBEAT for mode and arming), over zenoh.  Every control period
it runs the estimator (autopilot/estimator) and the seed's law (autopilot/control) and
streams SET_ATTITUDE_TARGET (type_mask 128: ω_n, thrust) and GIMBAL_MANAGER_SET_ATTITUDE
(J_c θ̇_c); once the stream has flowed for ``--offboard-after`` s it asks for OFFBOARD.

Vision runs off the control path: in real time a worker thread takes the newest frame
(older ones are dropped), so a frame in progress never delays a command.  In lockstep
the frame is processed before the tick is acknowledged (reproducible), and its result
is applied ``--vision-latency`` s after exposure, as it would arrive in real time.

Vision lost for longer than ``--loss-hold`` s: hold (zero rates, hover thrust, gimbal
still).  Lost for longer than ``--loss-stop`` s: stop streaming, so the vehicle's
offboard-loss failsafe takes over (hold, then land).  Events go out as STATUSTEXT; the
state (mode, vision quality, x̄_h, e_θ, estimator age) is published on
``<fleet>/vehicle/<sysid>/companion/state`` at 10 Hz.

Ground-station commands arrive on the queryable ``<fleet>/vehicle/<sysid>/companion/
command`` (JSON ``{"cmd", "args"}``, an uploaded file as the attachment) and are answered
with ``{"ok": bool, "reason": str, ...}``: ``follow``, ``stop``, ``track``,
``reference.load``, ``reference.capture``, ``sequence.load``, ``record.start``,
``record.stop``, ``state`` (see :meth:`Companion.command`).  Without ``--follow`` the
companion starts idle (no setpoints) until ``follow``; without ``--reference`` it has
nothing to follow until ``reference.load`` or ``reference.capture``.

``record.start`` writes ``flight.mcap`` and ``flight.tlog`` (flightlog/recorder.py) with
every input in the order the companion consumed it, so ``sitl replay`` of a lockstep log
reproduces its commands exactly.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time

import numpy as np

from vtrack.companion.commands import pan_tilt_from_status
from vtrack.geometry.mavlink_gimbal import R_from_quat
from vtrack.wire import keys
from vtrack.wire.mav import PX4, packet_header, split_packets
from vtrack.wire.timing import Stages

__all__ = ["main", "build_parser", "Companion"]

COMP_COMPANION = 191  # MAV_COMP_ID_ONBOARD_COMPUTER


def build_parser(prog="sitl companion") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Run the onboard companion: vision, "
                                 "estimator and the seed's leader-follower controller, "
                                 "commanding the vehicle over MAVLink on zenoh.")
    ap.add_argument("--scenario", default="leader-follow",
                    help="scenario for gains, d* and the pattern's shape (default leader-follow)")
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
    ap.add_argument("--lockstep", action="store_true",
                    help="answer the vehicle's lockstep ticks (run it with --clock lockstep)")
    ap.add_argument("--control-rate", type=float, default=100.0,
                    help="control periods per second in real time (lockstep: one per tick)")
    ap.add_argument("--telemetry-rate", type=float, default=250.0,
                    help="ODOMETRY and gimbal status rate asked of the vehicle (Hz)")
    ap.add_argument("--vision-latency", type=float, default=0.02,
                    help="lockstep only: sim seconds from exposure to using a frame")
    ap.add_argument("--estimator-gain", type=float, default=0.12,
                    help="share of each frame's innovation taken by the estimator")
    ap.add_argument("--offboard-after", type=float, default=1.2,
                    help="seconds of streaming before asking for OFFBOARD")
    ap.add_argument("--loss-hold", type=float, default=1.0,
                    help="seconds without vision before holding (default 1; the engagement "
                         "transient from the seed's 5 m start can hide the pattern for ~0.5 s, "
                         "and holding then, at 0.5, made 4 of 5 perturbed starts diverge)")
    ap.add_argument("--loss-stop", type=float, default=3.0,
                    help="seconds without vision before streaming stops (vehicle failsafe)")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many sim seconds (0: until stopped)")
    ap.add_argument("--stats-out", metavar="FILE", help="write the exit summary as JSON here")
    return ap


_USED_IDS = {-1, 0, 77, 285, 331}  # not a packet's start (parsed, so it is counted bad),
#   HEARTBEAT, COMMAND_ACK, GIMBAL_DEVICE_ATTITUDE_STATUS, ODOMETRY: what on_mavlink reads


class Companion:
    """The companion's logic on decoded inputs; the shell below wires it to zenoh.

    Inputs go through :meth:`feed_mavlink`, :meth:`feed_frame` (lockstep),
    :meth:`on_vision`, :meth:`command` and :meth:`tick`; a recorder, when one runs,
    logs each in that order (``sitl replay`` drives the same methods from a log)."""

    def __init__(self, sc, ref, sysid, args):
        from vtrack.companion.control.leader_follower import Gains, check_remark6
        from vtrack.wire.mav import Codec, Parser

        self.sc, self.sysid, self.args = sc, sysid, args
        self.g = Gains.from_scenario(sc)
        check_remark6(self.g.delta, sc.gimbal.pan_limit_rad)
        self.codec = Codec(sysid, COMP_COMPANION)
        self.parser = Parser()
        self.thrust_max = sc.vehicle.thrust_max_n
        self.hover = sc.vehicle.mass_kg * sc.vehicle.gravity_m_s2 / self.thrust_max
        self.ref = self.vision = self.est = None
        self.odo = None  # (t, v, w)
        self._tel_pending = False
        self.intervals_requested = False
        self.gim = (0.0, 0.0, 0.0, 0.0)  # pan, tilt, pan rate, tilt rate
        self.hb = None
        self.offboard_acked = None  # sim time our OFFBOARD request was acknowledged
        self.t = 0.0
        self.follow_requested = False
        self.follow_since = None
        self.stream_since = None
        self.streaming = False
        self.last_ok = None
        self.mode = "idle"
        self.last_offboard_request = -1e9
        self.events: list = []
        self.counts = {"frames_in": 0, "frames": 0, "vision_ok": 0, "setpoints": 0,
                       "ticks": 0, "commands": 0}
        self.last_result = None
        self.last_frame = None  # (jpeg, FrameMeta) of the newest frame
        self.pending: list = []  # lockstep: (t_available, VisionResult)
        self.sequence = None
        self.desired = None  # DesiredTrack: R̄_d(t), x̄_dh(t) of the sequence against F*
        self.track_t0 = None  # when the tracker engaged: the sequence's time origin
        self.att = None  # R_I^F (body → inertial) from ODOMETRY, for gravity feed-forward
        self.recorder = None
        self._recorder_closing = None
        self.recorder_busy_s = 0.0  # wall time spent writing logs (closed recorders)
        self.vision_ms: list = []  # per processed frame
        self.outbox: list = []
        if ref is not None:
            self.set_reference(ref)
        if getattr(args, "follow", False):
            if ref is None:
                raise ValueError("--follow needs --reference and --intrinsics")
            self._start_following()

    def set_reference(self, ref):
        from vtrack.companion.estimator.relative_pose import RelativePoseEstimator
        from vtrack.companion.vision.pipeline import LeaderVision

        self.ref = ref
        if self.tracking_mode:
            from vtrack.companion.vision.markers import GroundVision
            self.vision = GroundVision(ref)
            d_star = ref.d_star if ref.d_star else -float(self.sc.reference.position_m[2])
        else:
            L = self.sc.leader
            self.vision = LeaderVision(ref, inner_ratio=L.pattern_inner_m / L.pattern_outer_m)
            d_star = ref.d_star if ref.d_star and ref.d_star > 0 else \
                self.sc.follow.desired_height_m
        self.est = RelativePoseEstimator(d_star, gain=self.args.estimator_gain)
        self.last_ok = None
        self.pending = []
        if self.sequence is not None and self.tracking_mode:
            self._measure_sequence()

    @property
    def tracking_mode(self) -> bool:
        """Trajectory tracking (Appendix I: ground markers, a desired sequence) or leader
        following, by the scenario's mode."""
        return self.sc.mode == "track"

    def _measure_sequence(self):
        from vtrack.companion.vision.sequence import desired_track
        self.desired = desired_track(self.sequence, self.vision)

    def _start_following(self):
        self.offboard_acked = None
        self.follow_requested = True
        self.follow_since = self.t
        self.stream_since = None
        self.mode = "waiting"

    # ---------------------------------------------------------------- inputs
    def feed_mavlink(self, data: bytes):
        """Raw MAVLink bytes from the vehicle (a zenoh ``mavlink/out`` sample: a physics
        step's packets), logged and handled packet by packet."""
        for pkt in split_packets(data):
            if self.recorder is not None:
                self.recorder.mavlink("out", self.t, pkt)
            if packet_header(pkt)[0] not in _USED_IDS:
                continue  # a message the companion does not use: not parsed
            for m in self.parser.feed(pkt):
                if m.get_srcSystem() == self.sysid:
                    self.on_mavlink(m)

    def feed_frame(self, data: bytes, meta, meta_json: bytes | None = None,
                   latency: float = 0.0):
        """A camera frame, processed now (lockstep) and used ``latency`` s after exposure."""
        if self.recorder is not None:
            self.recorder.frame(meta.t_exposure_s, data, meta_json or meta.to_json())
        self.last_frame = (data, meta)
        self.counts["frames_in"] += 1
        if self.vision is not None:
            t0 = time.perf_counter()
            r = self.vision.process(data, meta)
            self.vision_ms.append(1e3 * (time.perf_counter() - t0))
            self.pending.append((meta.t_exposure_s + latency, r))

    def tick(self, tick: dict) -> list[bytes]:
        """A lockstep tick: time moves on, due vision results apply, one control period."""
        if self.recorder is not None:
            self.recorder.json("/clock", tick["t_ns"] * 1e-9, tick)
        self.t = max(self.t, tick["t_ns"] * 1e-9)
        while self.pending and self.pending[0][0] <= self.t + 1e-9:
            self.on_vision(self.pending.pop(0)[1])
        self.counts["ticks"] += 1
        return self.control()

    def on_mavlink(self, msg):
        t = msg.get_type()
        if t == "ODOMETRY":
            self._flush_telemetry()
            self.t = msg.time_usec * 1e-6
            self.odo = (self.t, np.array([msg.vx, msg.vy, msg.vz]),
                        np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))
            if self.tracking_mode:
                self.att = R_from_quat(msg.q)
            self._tel_pending = True  # handed over once the same step's gimbal status is in
        elif t == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            self.gim = pan_tilt_from_status(msg)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.hb = msg
            if PX4.decode(msg.custom_mode)[0] != PX4.MAIN_OFFBOARD and \
                    self.offboard_acked is not None and self.t - self.offboard_acked > 1.5:
                self.offboard_acked = None  # the heartbeat says it left OFFBOARD since
        elif t == "COMMAND_ACK" and msg.command == 176 and msg.result == 0 and \
                getattr(msg, "target_component", COMP_COMPANION) in (0, COMP_COMPANION):
            # MAV_CMD_DO_SET_MODE accepted: we asked only for OFFBOARD.  PX4 sends
            # HEARTBEAT at 1 Hz, so waiting for it would engage up to a second late.
            self.offboard_acked = self.t

    def _flush_telemetry(self):
        """Hand the last ODOMETRY sample, with the newest gimbal state, to the estimator.
        The vehicle sends a step's gimbal status after its ODOMETRY, so a sample waits
        for the next ODOMETRY or control period instead of taking a stale gimbal rate."""
        if not self._tel_pending or self.est is None:
            return
        self._tel_pending = False
        from vtrack.companion.estimator.relative_pose import Telemetry

        t, v, w = self.odo
        p, tl, pr, tr = self.gim
        self.est.on_telemetry(Telemetry(t, v, w, p, tl, pr, tr))

    def on_vision(self, r):
        self.counts["frames"] += 1
        self.last_result = r
        if r.ok and self.est is not None:
            self.counts["vision_ok"] += 1
            self.est.on_measurement(r.t_exposure_s, r.R_bar, r.xbar_h)
            if self.last_ok is None or self.t - self.last_ok > self.args.loss_hold:
                self.event("Vision: markers acquired" if self.tracking_mode else
                           "Vision: leader acquired")
            self.last_ok = r.t_exposure_s

    # ---------------------------------------------------------------- commands
    def command(self, cmd: str, args: dict | None = None, blob: bytes | None = None) -> dict:
        """A ground-station command; returns the reply (never raises)."""
        args = args or {}
        try:
            reply = self._command(cmd, args, blob)
        except Exception as e:  # a bad upload must never take the companion down
            reply = {"ok": False, "reason": f"{cmd}: {type(e).__name__}: {e}"}
        self.counts["commands"] += 1
        rec = self.recorder or self._recorder_closing
        if rec is not None:
            import base64
            rec.json("/companion/command", self.t, {
                "cmd": cmd, "args": args, "reply": reply,
                "attachment": base64.b64encode(blob).decode() if blob else None})
        if self._recorder_closing is not None:
            self.recorder_busy_s += self._recorder_closing.busy_s
            self._recorder_closing.close()
            self._recorder_closing = None
        return reply

    def _command(self, cmd, args, blob) -> dict:
        from vtrack.companion.vision.result import VisionError

        if cmd == "state":
            return {"ok": True, "state": self.state()}
        if cmd == "follow":
            if self.tracking_mode:
                return {"ok": False, "reason": f"scenario {self.sc.name!r} is trajectory "
                        "tracking: use track"}
            if self.ref is None:
                return {"ok": False, "reason": "no reference image loaded (gcs reference load "
                        "FILE --intrinsics FILE, or gcs reference capture)"}
            if self.follow_requested:
                return {"ok": True, "reason": "already following"}
            self.last_ok = None  # a fresh start: wait for vision again
            self._start_following()
            self.events.append((self.t, "follow requested"))
            return {"ok": True}
        if cmd == "stop":
            if not self.follow_requested:
                return {"ok": True, "reason": "not following"}
            self.follow_requested = False
            self.offboard_acked = None
            self.streaming = False
            self.mode = "idle"
            self.events.append((self.t, "stopped by the ground station"))
            self.outbox.append(self._set_mode_msg(4, 3))  # AUTO.LOITER: hold where it is
            return {"ok": True}
        if cmd == "track":
            if self.sequence is None:
                return {"ok": False, "reason": "no desired image sequence loaded (gcs "
                        "sequence load PATH)"}
            if not self.tracking_mode:
                return {"ok": False, "reason": f"scenario {self.sc.name!r} is leader "
                        "following: use follow"}
            if self.ref is None or self.desired is None:
                return {"ok": False, "reason": "no reference image loaded (gcs reference load "
                        "FILE --intrinsics FILE)"}
            if self.follow_requested:
                return {"ok": True, "reason": "already tracking"}
            self.last_ok = None
            self.track_t0 = None
            self._start_following()
            self.events.append((self.t, "track requested"))
            return {"ok": True, "frames": len(self.desired.t_s),
                    "duration_s": self.desired.duration_s}
        if cmd == "reference.load":
            if not blob:
                return {"ok": False, "reason": "no image uploaded"}
            if len(blob) > 64 * 2 ** 20:
                return {"ok": False, "reason": f"image of {len(blob)} bytes: over 64 MiB"}
            try:
                ref = self._reference_from_upload(blob, args)
            except VisionError as e:
                return {"ok": False, "reason": f"reference rejected: {e}"}
            self.set_reference(ref)
            self.events.append((self.t, "reference loaded"))
            return {"ok": True, "d_star_m": self.est.d_star,
                    "features": int(len(ref.points)) if hasattr(ref, "points") else
                    4 * len(ref.markers)}
        if cmd == "reference.capture":
            if self.last_frame is None:
                return {"ok": False, "reason": "no camera frame received yet"}
            from vtrack.companion.vision.frames import decode_grey
            from vtrack.companion.vision.reference import leader_reference

            data, meta = self.last_frame
            L = self.sc.leader
            try:
                img = decode_grey(data, meta.width, meta.height)
                K = meta.intrinsics
                A = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1.0]])
                if self.tracking_mode:
                    from vtrack.companion.vision.markers import marker_reference
                    ref = marker_reference(img, A, source=f"frame {meta.seq}")
                else:
                    ref = leader_reference(img, A, None, L.pattern_outer_m,
                                           L.pattern_inner_m, f"frame {meta.seq}")
            except VisionError as e:
                return {"ok": False, "reason": f"frame {meta.seq} rejected as reference: {e}"}
            self.set_reference(ref)
            self.events.append((self.t, f"reference captured from frame {meta.seq}"))
            return {"ok": True, "frame": meta.seq, "d_star_m": self.est.d_star}
        if cmd == "sequence.load":
            from vtrack.companion.vision.sequence import SequenceError, load_sequence
            try:
                seq = load_sequence(args.get("path", ""))
                if self.tracking_mode and self.vision is not None:
                    from vtrack.companion.vision.sequence import desired_track
                    self.desired = desired_track(seq, self.vision)
            except SequenceError as e:
                return {"ok": False, "reason": f"sequence rejected: {e}"}
            self.sequence = seq
            out = {"ok": True, "frames": len(seq), "duration_s": seq.duration_s}
            if self.desired is not None:
                out["measured"] = len(self.desired.t_s)
            return out
        if cmd == "record.start":
            if self.recorder is not None:
                return {"ok": False, "reason": f"already recording to {self.recorder.folder}"}
            from vtrack.logs.recorder import FlightRecorder
            folder = args.get("dir") or f"logs/flight-{time.strftime('%Y%m%d-%H%M%S')}"
            meta = {"scenario": self.sc.name, "sysid": self.sysid,
                    "companion_args": json.dumps(vars(self.args)), **args.get("metadata", {})}
            self.recorder = FlightRecorder(folder, args.get("epoch_unix"), meta)
            return {"ok": True, "dir": str(self.recorder.folder)}
        if cmd == "record.stop":
            if self.recorder is None:
                return {"ok": False, "reason": "not recording"}
            rec, self.recorder = self.recorder, None
            self._recorder_closing = rec  # closed once this command is logged
            return {"ok": True, "dir": str(rec.folder), "messages": rec.counts}
        return {"ok": False, "reason": f"unknown command {cmd!r}"}

    def _reference_from_upload(self, blob, args):
        import tempfile

        from vtrack.companion.vision.reference import load_leader_reference
        from vtrack.companion.vision.result import Reason, VisionError

        intr = args.get("intrinsics")
        if not intr:
            raise VisionError(Reason.INTRINSICS, "no intrinsics uploaded")
        ext = ".json" if str(args.get("intrinsics_name", "")).endswith(".json") else ".yaml"
        with tempfile.TemporaryDirectory() as d:
            img_p, intr_p = f"{d}/reference.img", f"{d}/intrinsics{ext}"
            with open(img_p, "wb") as f:
                f.write(blob)
            with open(intr_p, "w") as f:
                f.write(intr)
            L = self.sc.leader
            if self.tracking_mode:
                from vtrack.companion.vision.markers import load_marker_reference
                ref = load_marker_reference(img_p, intr_p)
            else:
                ref = load_leader_reference(img_p, intr_p, L.pattern_outer_m,
                                            L.pattern_inner_m)
        ref.source = str(args.get("image_name", "upload"))
        return ref

    def _set_mode_msg(self, main, sub=0):
        from vtrack.wire.mav import mavlink
        return self.codec.pack(mavlink.MAVLink_command_long_message(
            self.sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))

    def event(self, text):
        self.events.append((self.t, text))
        self.outbox.append(self._statustext(text))

    def _statustext(self, text):
        from vtrack.wire.mav import mavlink
        return self.codec.pack(mavlink.MAVLink_statustext_message(
            mavlink.MAV_SEVERITY_INFO, text[:50].encode(), 0, 0))

    # ---------------------------------------------------------------- control
    def control(self) -> list[bytes]:
        """One control period: the packets to send (logged as ``/mavlink/in``)."""
        out = self._control()
        if self.recorder is not None:
            for pkt in out:
                self.recorder.mavlink("in", self.t, pkt)
        return out

    def _control(self) -> list[bytes]:
        from vtrack.companion.commands import (attitude_target_msg, gimbal_rate_msg, hold_setpoint,
                                        rates_and_thrust)
        from vtrack.companion.control.leader_follower import LFState, control_inputs
        from vtrack.wire.mav import PX4, mavlink

        out, self.outbox = self.outbox, []
        if self.odo is None:
            return out
        self._flush_telemetry()
        if not self.intervals_requested:
            # The estimator integrates v, ω and the gimbal's rates between frames: ask for
            # them at the telemetry rate (PX4 streams ODOMETRY at 30 Hz by default).
            self.intervals_requested = True
            for mid in (mavlink.MAVLINK_MSG_ID_ODOMETRY,
                        mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS):
                out.append(self.codec.pack(mavlink.MAVLink_command_long_message(
                    self.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                    1e6 / self.args.telemetry_rate, 0, 0, 0, 0, 0)))
        t = self.t
        if not self.follow_requested:
            if self.mode != "stopped":
                self.mode = "idle"
            return out
        seen = self.last_ok if self.last_ok is not None else self.follow_since
        lost_for = t - seen
        if lost_for > self.args.loss_stop:
            # the vehicle's failsafe takes over; following again needs a new `follow`
            # (never re-engage on our own out of a failsafe)
            self.streaming = False
            self.follow_requested = False
            self.offboard_acked = None
            self.mode = "stopped"
            out.append(self._statustext("Vision lost: stopping setpoints"))
            self.events.append((t, "stopped streaming"))
            return out
        pan, tilt, _, _ = self.gim
        in_offboard = (self.hb is not None and PX4.decode(self.hb.custom_mode)[0] ==
                       PX4.MAIN_OFFBOARD) or self.offboard_acked is not None
        # The law runs only once the vehicle flies our setpoints: before OFFBOARD the
        # stream is the hold setpoint, so the gimbal does not turn under a body that is
        # still in position hold (which would sweep the leader out of view).
        if self.est.valid and self.last_ok is not None and lost_for <= self.args.loss_hold \
                and in_offboard:
            Rb, xh = self.est.estimate(t)
            if self.tracking_mode:
                from vtrack.companion.control import trajectory_tracker as tt
                if self.track_t0 is None:
                    self.track_t0 = t
                    self.events.append((t, "tracking: sequence time starts"))
                Rd, xd = self.desired.at(t - self.track_t0)
                Un, *_ = tt.control_inputs(tt.TTState(Rb, xh, Rd, xd, self.odo[1], self.odo[2],
                                                      pan, tilt, self.att), self.g)
            else:
                Un, *_ = control_inputs(LFState(Rb, xh, self.odo[1], self.odo[2], pan, tilt),
                                        self.g)
            rates, thrust = rates_and_thrust(Un, self.thrust_max)
            pr, tr = float(Un[4]), float(Un[5])
            if self.mode != "following":
                self.mode = "following"
        else:
            rates, thrust = hold_setpoint(self.sc.vehicle.mass_kg, self.sc.vehicle.gravity_m_s2,
                                          self.thrust_max)
            pr = tr = 0.0
            if self.mode == "following":
                out.append(self._statustext("Vision lost: holding"))
                self.events.append((t, "holding"))
            self.mode = ("engaging" if self.last_ok is not None and lost_for <=
                         self.args.loss_hold else "holding" if self.last_ok is not None
                         else "waiting")
        self.streaming = True
        out.append(self.codec.pack(attitude_target_msg(self.sysid, t * 1000, rates, thrust)))
        out.append(self.codec.pack(gimbal_rate_msg(self.sysid, pan, pr, tr)))
        self.counts["setpoints"] += 1
        if self.stream_since is None:
            self.stream_since = t
        if not in_offboard and t - self.stream_since >= self.args.offboard_after and \
                t - self.last_offboard_request > 1.0:
            self.last_offboard_request = t
            out.append(self.codec.pack(mavlink.MAVLink_command_long_message(
                self.sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4.MAIN_OFFBOARD, 0, 0, 0, 0, 0)))
            self.events.append((t, "requested OFFBOARD"))
        return out

    def state(self) -> dict:
        r = self.last_result
        valid = self.est is not None and self.est.valid
        d = {"t": self.t, "mode": self.mode, "streaming": self.streaming,
             "reference": None if self.ref is None else {"source": self.ref.source,
                                                         "d_star_m": self.est.d_star},
             "sequence": None if self.sequence is None else {
                 "source": self.sequence.source, "frames": len(self.sequence)},
             "recording": None if self.recorder is None else str(self.recorder.folder),
             "estimator_age_s": self.est.age(self.t) if valid else None,
             "vision": None if r is None else {"ok": r.ok, "reason": r.reason,
                                               "features": r.features_used,
                                               "reproj_rms_px": r.reproj_rms_px if r.ok else None,
                                               "path": r.path},
             **self.counts}
        if valid:
            from vtrack.geometry.so3 import log_so3
            Rb, xh = self.est.estimate(self.t)
            d["xbar_h"] = [float(v) for v in xh]
            d["e_theta"] = [float(v) for v in log_so3(Rb)]
        return d


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from vtrack import config as scn
    from vtrack.companion.vision.reference import load_leader_reference
    from vtrack.companion.vision.result import VisionError

    try:
        sc = scn.load(args.scenario)
        L = sc.leader
        if bool(args.reference) != bool(args.intrinsics):
            raise ValueError("--reference and --intrinsics go together")
        if not args.reference:
            ref = None
        elif sc.mode == "track":
            from vtrack.companion.vision.markers import load_marker_reference
            ref = load_marker_reference(args.reference, args.intrinsics)
        else:
            ref = load_leader_reference(args.reference, args.intrinsics, L.pattern_outer_m,
                                        L.pattern_inner_m)
        comp = Companion(sc, ref, args.sysid, args)
    except (scn.ScenarioError, VisionError, ValueError) as e:
        print(f"sitl companion: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())

    import zenoh

    from vtrack.wire.frame_meta import FrameMeta
    from vtrack.wire.session import open_session

    connect = args.connect or [f"tcp/127.0.0.1:{7447 + args.sysid - 1}"]
    session = open_session(connect=connect)
    worker = None
    try:
        k = lambda s: keys.key(s, args.sysid, args.fleet)  # noqa: E731
        sub_tel = session.declare_subscriber(k("mavlink/out"), zenoh.handlers.FifoChannel(100000))
        cam_handler = zenoh.handlers.FifoChannel(1000) if args.lockstep else \
            zenoh.handlers.RingChannel(1)
        sub_cam = session.declare_subscriber(k("camera/jpeg"), cam_handler)
        sub_clk = session.declare_subscriber(k("clock"), zenoh.handlers.FifoChannel(10000))
        # logged only (never used for control): ground truth and others' MAVLink
        sub_truth = session.declare_subscriber(k("truth"), zenoh.handlers.FifoChannel(100000))
        sub_others = session.declare_subscriber(k("mavlink/in"),
                                                zenoh.handlers.FifoChannel(100000))
        qbl = session.declare_queryable(k("companion/command"), zenoh.handlers.FifoChannel(100))
        pub_in = session.declare_publisher(k("mavlink/in"), express=True,
                                           priority=zenoh.Priority.INTERACTIVE_HIGH,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        pub_ack = session.declare_publisher(k("clock/ack"), express=True,
                                            priority=zenoh.Priority.INTERACTIVE_HIGH,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        pub_state = session.declare_publisher(k("companion/state"))
        results: queue.Queue = queue.Queue()
        frames_in: queue.Queue = queue.Queue(maxsize=1)
        own = set()  # packets we sent, to tell them from others' on mavlink/in

        stages = Stages()

        def drain_tel():
            t0 = time.perf_counter()
            while (smp := sub_tel.try_recv()) is not None:
                comp.feed_mavlink(smp.payload.to_bytes())
            stages.add("telemetry in", time.perf_counter() - t0)

        def drain_logged():
            rec = comp.recorder
            while (smp := sub_truth.try_recv()) is not None:
                if rec is not None:
                    data = smp.payload.to_bytes()
                    rec.json("/truth", json.loads(data)["t"], data)
            while (smp := sub_others.try_recv()) is not None:
                data = smp.payload.to_bytes()
                if data in own:
                    own.discard(data)
                elif rec is not None:
                    for pkt in split_packets(data):
                        rec.mavlink("in", comp.t, pkt)

        def serve_commands():
            while (q := qbl.try_recv()) is not None:
                try:
                    req = json.loads(q.payload.to_bytes()) if q.payload is not None else {}
                    blob = q.attachment.to_bytes() if q.attachment is not None else None
                    reply = comp.command(str(req.get("cmd", "")), req.get("args") or {}, blob)
                except (ValueError, AttributeError) as e:
                    reply = {"ok": False, "reason": f"malformed command: {e}"}
                q.reply(q.key_expr, json.dumps(reply, default=str))
                q.drop()
            # packets a command produced (a mode change, STATUSTEXT) go out with the next
            # control period, which logs them

        def take_frames():
            out = []
            while (smp := sub_cam.try_recv()) is not None:
                meta_json = smp.attachment.to_bytes()
                out.append((smp.payload.to_bytes(), FrameMeta.from_json(meta_json), meta_json))
            return out

        def send(packets):
            for pkt in packets:
                own.add(pkt)
                pub_in.put(pkt)
            if len(own) > 10000:
                own.clear()

        if args.record:
            comp.command("record.start", {"dir": args.record})
        if not args.lockstep:
            def vision_loop():
                while not stop.is_set():
                    try:
                        data, meta = frames_in.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    vis = comp.vision
                    if vis is not None:
                        t0 = time.perf_counter()
                        r = vis.process(data, meta)
                        comp.vision_ms.append(1e3 * (time.perf_counter() - t0))
                        results.put(r)

            worker = threading.Thread(target=vision_loop, name="vision", daemon=True)
            worker.start()
        frames_seen = 0
        last_state = -1.0
        last_tick = -1
        period = 1.0 / args.control_rate
        next_t = time.perf_counter()
        while not stop.is_set():
            serve_commands()
            if args.lockstep:
                smp = sub_clk.try_recv()
                if smp is None:
                    drain_tel()
                    drain_logged()
                    t0 = time.perf_counter()
                    time.sleep(0.0002)
                    stages.add("waiting for the clock", time.perf_counter() - t0)
                    continue
                tick = json.loads(smp.payload.to_bytes())
                if tick["step"] <= last_tick:
                    # a re-published tick: its ack may have been lost — answer it again
                    pub_ack.put(json.dumps({"step": tick["step"], "client": "companion"}))
                    continue
                last_tick = tick["step"]
                drain_tel()
                # every frame the vehicle has published before this tick, in order (the
                # tick says how many), so that a lockstep run is reproducible
                want = int(tick.get("frames", 0))
                deadline = time.perf_counter() + 5.0
                new_frames = []
                while frames_seen < want and time.perf_counter() < deadline:
                    got = take_frames()
                    if not got:
                        time.sleep(0.0002)
                    frames_seen += len(got)
                    new_frames += got
                with stages("control"):
                    send(comp.tick(tick))
                pub_ack.put(json.dumps({"step": last_tick, "client": "companion"}))
                # vision after the ack, while the vehicle steps on: its result is due
                # --vision-latency after exposure, by a later tick, so the run stays
                # reproducible (and the log keeps this order for replay)
                for data, meta, meta_json in new_frames:
                    with stages("vision (after the ack)"):
                        comp.feed_frame(data, meta, meta_json, args.vision_latency)
                with stages("log truth + others' MAVLink"):
                    drain_logged()
            else:
                now = time.perf_counter()
                if now < next_t:
                    time.sleep(min(next_t - now, 0.002))
                    continue
                next_t += period
                drain_tel()
                drain_logged()
                got = take_frames()
                comp.counts["frames_in"] += len(got)
                for data, meta, meta_json in got[-1:]:
                    comp.last_frame = (data, meta)
                    if comp.recorder is not None:
                        comp.recorder.frame(meta.t_exposure_s, data, meta_json)
                    try:
                        frames_in.put_nowait((data, meta))
                    except queue.Full:
                        pass  # the worker is busy: this frame is dropped
                while not results.empty():
                    comp.on_vision(results.get())
                n_rt = comp.counts["ticks"]
                send(comp.tick({"step": n_rt, "t_ns": int(round(comp.t * 1e9))}))
            if comp.t - last_state >= 0.1:
                last_state = comp.t
                st = comp.state()
                pub_state.put(json.dumps(st))
                if comp.recorder is not None:
                    comp.recorder.json("/companion/state", comp.t, st)
            if args.duration and comp.t >= args.duration:
                break
        if comp.recorder is not None:
            stages.add("recorder (inside the above)", comp.recorder.busy_s)
        stages.add("recorder (inside the above)", comp.recorder_busy_s)
        summary = {"t": comp.t, **comp.counts, "mode": comp.mode, "events": comp.events[-30:],
                   "vision_ms": _percentiles(comp.vision_ms), "stages": stages.as_dict()}
        print("sitl companion: " + json.dumps(summary), file=sys.stderr)
        if args.stats_out:
            with open(args.stats_out, "w") as f:
                json.dump(summary, f, indent=2)
        return 0
    finally:
        stop.set()
        if worker is not None:
            worker.join(timeout=2)
        if comp.recorder is not None:
            comp.recorder.close()
        session.close()


def _percentiles(xs) -> dict | None:
    if not xs:
        return None
    a = np.asarray(xs, dtype=float)
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)),
            "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99))}


if __name__ == "__main__":
    sys.exit(main())
