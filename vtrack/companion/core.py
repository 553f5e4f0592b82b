"""The companion's logic on decoded inputs: no zenoh, no threads, no wall clock in control.

Inputs go through :meth:`Companion.feed_mavlink`, :meth:`Companion.feed_frame` (lockstep),
:meth:`Companion.on_vision`, :meth:`Companion.command` and :meth:`Companion.tick`; each
returns or queues the MAVLink packets to send, and a recorder, when one runs, logs each
input in that order (``sitl replay`` drives the same methods from a log).  Time ``t`` is
the vehicle's sim time (s), taken from ODOMETRY's ``time_usec`` and the lockstep tick.

Modes (:class:`vtrack.wire.records.CompanionState`): idle → waiting (for vision) →
engaging (streaming the hold setpoint, asking for OFFBOARD after ``offboard_after_s``) →
following (the law runs) ⇄ holding (vision lost > ``loss_hold_s``) → stopped (lost >
``loss_stop_s``: streaming ends, the vehicle's offboard-loss failsafe takes over).

**The pilot always wins** (:class:`Engagement`): once OFFBOARD was granted for a follow
or track (COMMAND_ACK of our request, or a HEARTBEAT in OFFBOARD), the first autopilot
HEARTBEAT whose custom_mode is not OFFBOARD — the pilot, a ground-station command, a
failsafe — preempts the companion; so do, at any time in the session, a COMMAND_ACK by
which the vehicle accepts someone else's mode command (DO_SET_MODE, NAV_LAND,
NAV_RETURN_TO_LAUNCH, NAV_LOITER_UNLIM, NAV_TAKEOFF, ARM_DISARM: seen within a step,
where the 1 Hz heartbeat may take a second), a heartbeat showing another mode than the
one it engaged from, and OFFBOARD not granted within ``offboard_timeout_s`` of the first
request.  Preempted, it
stops streaming, says why (STATUSTEXT, state ``preempted``), and never asks for OFFBOARD
again until a new ``follow``/``track`` command.  The vehicle emits a step's COMMAND_ACK
before that step's HEARTBEAT, on one ordered stream, so a heartbeat after the grant shows
the mode after it.
"""

from __future__ import annotations

import time

import numpy as np

from vtrack.companion import missions, reacquire
from vtrack.companion.commands import (attitude_target_msg, gimbal_rate_msg, hold_setpoint,
                                       pan_tilt_from_fields, pan_tilt_from_status,
                                       rates_and_thrust)
from vtrack.companion.config import CompanionConfig
from vtrack.companion.estimator.relative_pose import Telemetry
from vtrack.geometry.mavlink_gimbal import R_from_quat
from vtrack.wire.mav import (PX4, Codec, Parser, fields_unsigned, mavlink, packet_header,
                             split_packets)
from vtrack.wire.records import COUNTERS, CompanionReply, CompanionState, Event, px4_mode_name

__all__ = ["Companion", "Engagement", "COMP_COMPANION"]

COMP_COMPANION = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
COMP_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
# what on_mavlink reads, and −1 (not a packet's start: parsed, so it is counted bad)
# commands that change the vehicle's mode (or its arming): accepted for another sender, the
# pilot or a ground station has taken over
_MODE_COMMANDS = {mavlink.MAV_CMD_DO_SET_MODE: "mode change", mavlink.MAV_CMD_NAV_LAND: "land",
                  mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: "return to launch",
                  mavlink.MAV_CMD_NAV_LOITER_UNLIM: "loiter", mavlink.MAV_CMD_NAV_TAKEOFF: "takeoff",
                  mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "arm/disarm"}
_USED_IDS = {-1, mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
             mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
             mavlink.MAVLINK_MSG_ID_ODOMETRY}
# the two a control period, read from their fields (Companion.feed_mavlink)
_ODO, _ODO_CLS = mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLink_odometry_message
_GIM = mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS
_GIM_CLS = mavlink.MAVLink_gimbal_device_attitude_status_message


#: the key orders of a lockstep tick's dict (vtrack.wire.lockstep.Tick.as_dict)
_TICK_KEYS = {("step", "t_ns", "frames") + f for f in
              ((), ("pipelined",), ("telemetry",), ("pipelined", "telemetry"))}


def _tick_json(tick: dict):
    """``json.dumps(tick, separators=(",", ":")).encode()`` of a lockstep tick (the
    recorder's bytes for ``/clock``), formatted directly for the usual one (three ints,
    then flags that are true; one a tick: ≈ 2.5 → 0.6 µs); anything else is the dict
    itself, which the recorder serialises."""
    if tuple(tick) not in _TICK_KEYS or not all(
            type(tick[k]) is int for k in ("step", "t_ns", "frames")) or not all(
            tick[k] is True for k in ("pipelined", "telemetry") if k in tick):
        return tick
    s = f'{{"step":{tick["step"]},"t_ns":{tick["t_ns"]},"frames":{tick["frames"]}'
    for k in ("pipelined", "telemetry"):
        if k in tick:
            s += f',"{k}":true'
    return (s + "}").encode()


class Engagement:
    """OFFBOARD for one follow/track session, and the preemption rule (module docstring).
    Pure: sim times in, decisions out."""

    def __init__(self, cfg: CompanionConfig):
        self.cfg = cfg
        self.granted_at = None  # sim time OFFBOARD was granted
        self.first_request = None
        self.last_request = -1e9
        self.mode_seen = None  # the vehicle's custom_mode while engaging
        self.preempted: str | None = None  # why, once preempted

    @property
    def in_offboard(self) -> bool:
        return self.granted_at is not None and self.preempted is None

    def on_heartbeat(self, t: float, custom_mode: int):
        if self.preempted is not None:
            return
        if PX4.decode(custom_mode)[0] == PX4.MAIN_OFFBOARD:
            if self.granted_at is None:
                self.granted_at = t
        elif self.granted_at is not None:
            self.preempted = f"vehicle left OFFBOARD for {px4_mode_name(custom_mode)}"
        elif self.mode_seen is None:
            self.mode_seen = custom_mode
        elif custom_mode != self.mode_seen:
            self.preempted = f"mode changed to {px4_mode_name(custom_mode)} while engaging"

    def on_foreign_command(self, t: float, command: int, sender: tuple):
        """The vehicle accepted another sender's mode command (``sender``: its sysid,
        compid): seen at once, where the heartbeat would take up to a second."""
        if self.preempted is None:
            self.preempted = f"{_MODE_COMMANDS[command]} by {sender[0]}/{sender[1]}"

    def on_ack(self, t: float):
        """Our OFFBOARD request was accepted (PX4 sends HEARTBEAT at 1 Hz: waiting for it
        would engage up to a second late)."""
        if self.first_request is not None and self.preempted is None and \
                self.granted_at is None:
            self.granted_at = t

    def should_request(self, t: float, stream_since: float) -> bool:
        """Ask for OFFBOARD now?  (Records the request; may preempt on the timeout.)"""
        if self.in_offboard or self.preempted is not None:
            return False
        if self.first_request is not None and \
                t - self.first_request > self.cfg.offboard_timeout_s:
            self.preempted = f"OFFBOARD not granted within {self.cfg.offboard_timeout_s:g} s"
            return False
        if t - stream_since >= self.cfg.offboard_after_s and \
                t - self.last_request > self.cfg.offboard_retry_s:
            self.last_request = t
            if self.first_request is None:
                self.first_request = t
            return True
        return False


class Companion:
    """The companion's logic; ``vtrack.companion.process`` wires it to zenoh."""

    def __init__(self, sc, ref, cfg: CompanionConfig, follow: bool = False, launch=None,
                 data_dir=None):
        from vtrack.companion.control.leader_follower import Gains, check_remark6

        self.sc, self.cfg, self.sysid = sc, cfg, cfg.sysid
        # record.start / sequence.load paths are confined to it (None: not confined)
        self.data_dir = data_dir
        self.launch = dict(launch or {})  # the process's own options, for the log only
        self.mission = missions.for_scenario(sc)
        self.g = Gains.from_scenario(sc)
        check_remark6(self.g.delta, sc.gimbal.pan_limit_rad)
        self.codec = Codec(self.sysid, COMP_COMPANION)
        self.parser = Parser()
        self.thrust_max = sc.vehicle.thrust_max_n
        # u1 (N, ≤ 0 lifts) → the autopilot's normalised thrust; None: the linear
        # |u1| / thrust_max (vtrack's vehicle); the standard link sets PX4's (standard.py)
        self.thrust_of = None
        # the engagement of a follow/track session (the standard link's dry run swaps it)
        self.engagement_factory = Engagement
        self.ref = self.vision = self.est = None
        self.odo = None  # (t, v_IF^F, ω_IF^F)
        # R_I^F (body → inertial) from ODOMETRY, for gravity feed-forward: the attitude
        # quaternion is kept and the matrix made when read (the ``att`` property)
        self._att, self._att_q = None, None
        self._tel_pending = False
        self.intervals_requested = False
        self.gim = (0.0, 0.0, 0.0, 0.0)  # pan, tilt, pan rate, tilt rate (rad, rad/s)
        self.hb = None
        self.eng: Engagement | None = None  # while a follow/track session runs
        self.search = None  # controller.reacquire's searches of the session (reacquire.py)
        self.t = 0.0
        self.follow_requested = False
        self.follow_since = self.stream_since = self.last_ok = None
        self.streaming = False
        self.mode = "idle"
        self.preempted: str | None = None
        self.events: list = []  # (t, text): Event values, with a detail after ": "
        self.counts = {k: 0 for k in COUNTERS}
        self.last_result = None
        self.last_frame = None  # (jpeg, FrameMeta) of the newest frame
        self.pending: list = []  # lockstep: (t_available, VisionResult or its Future)
        # lockstep: a single worker thread that runs the vision of each frame while the
        # control thread goes on (set by the process shell; None = vision inline).  The
        # result is joined at the tick it is due at, so a run stays reproducible.
        self.vision_pool = None
        self.startup_cpu_s = None  # lockstep: process CPU when the clock left tick 0 (s)
        self.vision_wait_s = 0.0  # wall time the control thread waited for those results
        self.recorder = None
        self._recorder_closing = None
        self.recorder_busy_s = 0.0  # wall time spent writing logs (closed recorders)
        self.vision_ms: list = []  # per processed frame
        # exposure → command (ms of the vehicle's clock): from a frame's exposure to the
        # first setpoint computed with it (in real time at --speed 1, wall ms)
        self.exposure_to_command_ms: list = []
        self._fresh_exposure: float | None = None
        self.outbox: list = []
        if ref is not None:
            self.set_reference(ref)
        if follow:
            if ref is None:
                raise ValueError("--follow needs --reference and --intrinsics")
            self.start_following()

    @property
    def att(self):
        """R_I^F of the last ODOMETRY (None before one; only with ``wants_attitude``):
        ``R_from_quat`` of its quaternion, made at the first read (a leader-follow flight
        without feed-forward reads it only for ``/companion/state``, at 10 Hz)."""
        if self._att is None and self._att_q is not None:
            self._att = R_from_quat(self._att_q)
        return self._att

    @att.setter
    def att(self, R):
        self._att, self._att_q = R, None

    # ---------------------------------------------------------------- reference
    @property
    def tracking_mode(self) -> bool:
        return self.sc.mode == "track"

    @property
    def sequence(self):
        return self.mission.sequence

    @property
    def desired(self):
        return self.mission.desired

    def prepare_reference(self, ref):
        """What a new F* brings — its vision and the held sequence measured against it —
        computed without changing anything (may run off the control thread)."""
        vision = self.mission.make_vision(ref)
        measurer = self.mission.make_vision(ref) if self.mission.sequence is not None \
            else None
        return vision, self.mission.measure(self.mission.sequence, measurer)

    def vision_for_measuring(self):
        """A fresh vision on the current F* (None without one), for measuring a sequence
        off the control thread (the live one keeps its tracking state to itself)."""
        return None if self.ref is None else self.mission.make_vision(self.ref)

    def set_reference(self, ref, vision=None, desired=None):
        from vtrack.companion.estimator.relative_pose import RelativePoseEstimator

        self.ref = ref
        self.vision = vision if vision is not None else self.mission.make_vision(ref)
        self.est = RelativePoseEstimator(
            self.mission.d_star(ref), gain=self.cfg.estimator_gain,
            drift_gain=self.cfg.estimator_drift_gain,
            spread_s=self.cfg.estimator_spread_frames / self.sc.camera.rate_hz)
        self.mission.est = self.est  # the feed-forward reads its drift rates (issue 15)
        self.last_ok = None
        self.pending = []
        self.mission.on_reference(self.vision, desired)

    def vehicle_lost(self, why: str) -> list[bytes]:
        """The vehicle fell silent (no telemetry, no tick: the process shell decides):
        streaming stops; a new follow/track is needed once it is back."""
        if self.follow_requested:
            self.end_following("stopped")
        self.streaming = False
        self.events.append((self.t, f"vehicle lost: {why}"))
        return [self.statustext("Vehicle lost: stopping setpoints")]

    def start_following(self):
        """A follow/track session starts: a fresh engagement (and preemption)."""
        self.eng = self.engagement_factory(self.cfg)
        self.preempted = None
        self.follow_requested = True
        self.follow_since = self.t
        self.stream_since = None
        self.mode = "waiting"
        self.mission.on_engage()
        self.search = reacquire.new_session(self.sc) if self.mission.engage_cmd == "follow" \
            else None

    def end_following(self, mode: str):
        self.follow_requested = False
        self.streaming = False
        self.eng = None
        self.mode = mode

    # ---------------------------------------------------------------- inputs
    def feed_mavlink(self, data: bytes):
        """Raw MAVLink bytes from the vehicle (a zenoh ``mavlink/out`` sample: a physics
        step's packets), logged and handled packet by packet.

        ODOMETRY and GIMBAL_DEVICE_ATTITUDE_STATUS (one each a control period) are read
        from their payload's fields (:func:`vtrack.wire.mav.fields_unsigned`: the CRC
        checked, the same floats) without the parser's message object, unless signing is
        on; a bad CRC is dropped as the parser drops it.  Everything else as before."""
        pkts = split_packets(data)
        if self.recorder is not None:
            self.recorder.mavlink_many("out", self.t, pkts)  # one queued job, same bytes
        fast = self.parser.mav.signing.secret_key is None
        for pkt in pkts:
            mid, src, _comp = packet_header(pkt)
            if mid not in _USED_IDS:
                continue  # a message the companion does not use: not parsed
            if fast and (mid == _ODO or mid == _GIM):
                try:
                    f = fields_unsigned(pkt, _ODO_CLS if mid == _ODO else _GIM_CLS)
                except mavlink.MAVError:
                    self.parser.bad += 1
                    continue
                if f is not None:
                    self.parser.received += 1
                    if src != self.sysid:
                        continue
                    if mid == _ODO:  # time_usec, x, y, z, q[4], vx, vy, vz, p, q, r, ...
                        self._on_odometry(f[0], f[8], f[9], f[10], f[11], f[12], f[13],
                                          f[4:8])
                    else:  # time_boot_ms, q[4], ω_x, ω_y, ω_z, ...
                        self.gim = pan_tilt_from_fields(f[1:5], f[5], f[6], f[7])
                    continue
            for m in self.parser.feed(pkt):
                if m.get_srcSystem() == self.sysid:
                    self.on_mavlink(m)

    def start_vision(self, data: bytes, meta):
        """Lockstep with a vision thread: the frame's vision started now, on arrival, ahead
        of the tick that counts it (given back to :meth:`feed_frame` as ``started``).
        Returns ``(vision, Future)``, or None without a vision or a worker thread.  The
        caller starts frames in arrival order on one vision, so its tracking state sees
        the same frames in the same order as when they are fed at their tick."""
        if self.vision is None or self.vision_pool is None:
            return None
        return self.vision, self.vision_pool.submit(self._run_vision, self.vision, data, meta)

    def feed_frame(self, data: bytes, meta, meta_json: bytes | None = None,
                   latency: float = 0.0, started=None):
        """A camera frame, processed now (lockstep) and used ``latency`` s after exposure.
        Its header is checked first (vtrack/wire/images.py): an oversized one is dropped.
        ``started``: :meth:`start_vision`'s, used if it ran on the current vision."""
        from vtrack.wire import images
        try:
            images.check(data)
        except images.ImageRejected:
            self.counts["frames_in"] += 1
            return
        if self.recorder is not None:
            self.recorder.frame(meta.t_exposure_s, data, meta_json or meta.to_json())
        self.last_frame = (data, meta)
        self.counts["frames_in"] += 1
        if self.vision is not None:
            if started is not None and started[0] is self.vision:
                r = started[1]
            elif self.vision_pool is not None:
                r = self.vision_pool.submit(self._run_vision, self.vision, data, meta)
            else:
                r = self._run_vision(self.vision, data, meta)
            self.pending.append((meta.t_exposure_s + latency, r))

    def _run_vision(self, vision, data: bytes, meta):
        """One frame's vision (on the worker thread when there is one: it touches only
        ``vision``'s own tracking state and appends to ``vision_ms``)."""
        t0 = time.perf_counter()
        r = vision.process(data, meta)
        self.vision_ms.append(1e3 * (time.perf_counter() - t0))
        return r

    def tick(self, tick: dict) -> list[bytes]:
        """A lockstep tick: time moves on, due vision results apply, one control period."""
        if self.recorder is not None:
            self.recorder.json("/clock", tick["t_ns"] * 1e-9, _tick_json(tick))
        self.t = max(self.t, tick["t_ns"] * 1e-9)
        while self.pending and self.pending[0][0] <= self.t + 1e-9:
            r = self.pending.pop(0)[1]
            if hasattr(r, "result"):  # a Future: joined (waited for only if not done)
                t0 = time.perf_counter()
                r = r.result()
                self.vision_wait_s += time.perf_counter() - t0
            self.on_vision(r)
        self.counts["ticks"] += 1
        return self.control()

    def on_mavlink(self, msg):
        t = msg.get_type()
        if t == "ODOMETRY":
            self._on_odometry(msg.time_usec, msg.vx, msg.vy, msg.vz, msg.rollspeed,
                              msg.pitchspeed, msg.yawspeed, msg.q)
        elif t == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            self.gim = pan_tilt_from_status(msg)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == COMP_AUTOPILOT:
            self.hb = msg
            if self.eng is not None:
                self.eng.on_heartbeat(self.t, msg.custom_mode)
        elif t == "COMMAND_ACK" and msg.result == mavlink.MAV_RESULT_ACCEPTED and \
                self.eng is not None and msg.command in _MODE_COMMANDS:
            to = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
            if to[1] in (0, COMP_COMPANION) and to[0] in (0, self.sysid):
                if msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                    self.eng.on_ack(self.t)  # while following, the only mode we ask for
            else:
                self.eng.on_foreign_command(self.t, msg.command, to)

    def _on_odometry(self, time_usec, vx, vy, vz, wx, wy, wz, q):
        """An ODOMETRY's time, v_IF^F (m/s, F), ω_IF^F (rad/s, F) and attitude quaternion."""
        self._flush_telemetry()
        self.t = time_usec * 1e-6
        self.odo = (self.t, np.array([vx, vy, vz]), np.array([wx, wy, wz]))
        if self.mission.wants_attitude:
            self._att, self._att_q = None, list(q)  # R_from_quat(q) once it is read
        self._tel_pending = True  # handed over once the same step's gimbal status is in

    def _flush_telemetry(self):
        """Hand the last ODOMETRY sample, with the newest gimbal state, to the estimator.
        The vehicle sends a step's gimbal status after its ODOMETRY, so a sample waits
        for the next ODOMETRY or control period instead of taking a stale gimbal rate."""
        if not self._tel_pending or self.est is None:
            return
        self._tel_pending = False
        t, v, w = self.odo
        p, tl, pr, tr = self.gim
        self.est.on_telemetry(Telemetry(t, v, w, p, tl, pr, tr))

    def on_vision(self, r):
        self.counts["frames"] += 1
        self.last_result = r
        if r.ok and self.est is not None:
            self.counts["vision_ok"] += 1
            self.est.on_measurement(r.t_exposure_s, r.R_bar, r.xbar_h)
            self.mission.seen = r  # controller.visibility's features
            self._fresh_exposure = r.t_exposure_s
            if self.last_ok is None or self.t - self.last_ok > self.cfg.loss_hold_s:
                self.event(self.mission.acquired.value)
            self.last_ok = r.t_exposure_s

    # ---------------------------------------------------------------- commands
    def command(self, cmd, args: dict | None = None, blob: bytes | None = None
                ) -> CompanionReply:
        """A ground-station command (validated, served, logged); never raises."""
        from vtrack.companion.command_api import dispatch
        return dispatch(self, cmd, args, blob)

    def set_mode_msg(self, main: int, sub: int = 0) -> bytes:
        return self.codec.pack(mavlink.MAVLink_command_long_message(
            self.sysid, COMP_AUTOPILOT, mavlink.MAV_CMD_DO_SET_MODE, 0,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))

    def event(self, text: str):
        """An event for the log and, as STATUSTEXT, for MAVLink users."""
        self.events.append((self.t, text))
        self.outbox.append(self.statustext(text))

    def statustext(self, text: str) -> bytes:
        return self.codec.pack(mavlink.MAVLink_statustext_message(
            mavlink.MAV_SEVERITY_INFO, text[:50].encode(), 0, 0))

    # ---------------------------------------------------------------- control
    def control(self) -> list[bytes]:
        """One control period: the packets to send (logged as ``/mavlink/in``)."""
        out = self._control()
        if self.recorder is not None:
            self.recorder.mavlink_many("in", self.t, out)
        return out

    def _request_intervals(self) -> list[bytes]:
        # The estimator integrates v, ω and the gimbal's rates between frames: ask for
        # them at the telemetry rate (PX4 streams ODOMETRY at 30 Hz by default).
        self.intervals_requested = True
        return [self.codec.pack(mavlink.MAVLink_command_long_message(
            self.sysid, COMP_AUTOPILOT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
            1e6 / self.cfg.telemetry_rate_hz, 0, 0, 0, 0, 0))
            for mid in (mavlink.MAVLINK_MSG_ID_ODOMETRY,
                        mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS)]

    def _preempt(self, why: str) -> list[bytes]:
        self.end_following("preempted")
        self.preempted = why
        self.events.append((self.t, Event.PREEMPTED.text(why)))
        return [self.statustext(f"Preempted: {why}")]

    def _control(self) -> list[bytes]:
        out, self.outbox = self.outbox, []
        if self.odo is None:
            return out
        self._flush_telemetry()
        if not self.intervals_requested:
            out += self._request_intervals()
        t = self.t
        if not self.follow_requested:
            if self.mode not in ("stopped", "preempted"):
                self.mode = "idle"
            return out
        if self.eng.preempted:
            return out + self._preempt(self.eng.preempted)
        seen = self.last_ok if self.last_ok is not None else self.follow_since
        lost_for = t - seen
        # controller.reacquire: a search (none in the session: nothing to ask it)
        searching = reacquire.control(self, t, lost_for) if self.search is not None else None
        if searching is not None:
            return out + searching
        if lost_for > self.cfg.loss_stop_s:
            # the vehicle's failsafe takes over; following again needs a new `follow`
            # (never re-engage on our own out of a failsafe)
            self.end_following("stopped")
            out.append(self.statustext("Vision lost: stopping setpoints"))
            self.events.append((t, Event.STOPPED_STREAMING.value))
            return out
        pan, tilt, _, _ = self.gim
        in_offboard = self.eng.in_offboard
        # The law runs only once the vehicle flies our setpoints: before OFFBOARD the
        # stream is the hold setpoint, so the gimbal does not turn under a body that is
        # still in position hold (which would sweep the leader out of view).
        if self.est.valid and self.last_ok is not None and lost_for <= self.cfg.loss_hold_s \
                and in_offboard:
            Rb, xh = self.est.estimate(t)
            Un, ev = self.mission.law(self.g, t, Rb, xh, self.odo[1], self.odo[2], pan, tilt,
                                      self.att if self.mission.law_needs_attitude(self.g)
                                      else None)
            if ev is not None:
                self.events.append((t, ev.value))
            rates, thrust = rates_and_thrust(Un, self.thrust_max)
            if self.thrust_of is not None:
                thrust = self.thrust_of(float(Un[0]))
            pr, tr = float(Un[4]), float(Un[5])
            self.mode = "following"
            if self._fresh_exposure is not None:
                self.exposure_to_command_ms.append(1e3 * (t - self._fresh_exposure))
                self._fresh_exposure = None
        else:
            rates, thrust = hold_setpoint(self.sc.vehicle.mass_kg, self.sc.vehicle.gravity_m_s2,
                                          self.thrust_max)
            if self.thrust_of is not None:
                thrust = self.thrust_of(-self.sc.vehicle.mass_kg * self.sc.vehicle.gravity_m_s2)
            pr = tr = 0.0
            if self.mode == "following":
                out.append(self.statustext("Vision lost: holding"))
                self.events.append((t, Event.HOLDING.value))
            self.mode = ("engaging" if self.last_ok is not None and lost_for <=
                         self.cfg.loss_hold_s else "holding" if self.last_ok is not None
                         else "waiting")
        self.streaming = True
        out.append(self.codec.pack(attitude_target_msg(self.sysid, t * 1000, rates, thrust)))
        out.append(self.codec.pack(gimbal_rate_msg(self.sysid, pan, pr, tr)))
        self.counts["setpoints"] += 1
        if self.stream_since is None:
            self.stream_since = t
        if self.eng.should_request(t, self.stream_since):
            out.append(self.set_mode_msg(PX4.MAIN_OFFBOARD))
            self.events.append((t, Event.OFFBOARD_REQUESTED.value))
        elif self.eng.preempted:  # asked too long, never granted
            out += self._preempt(self.eng.preempted)
        return out

    def state(self) -> CompanionState:
        r = self.last_result
        valid = self.est is not None and self.est.valid
        extra = {}
        if valid:
            from vtrack.geometry.so3 import log_so3
            Rb, xh = self.est.estimate(self.t)
            extra = {"xbar_h": [float(v) for v in xh],
                     "e_theta": [float(v) for v in log_so3(Rb)]}
        seq = self.mission.sequence
        return CompanionState(
            t=self.t, mode=self.mode, streaming=self.streaming,
            reference=None if self.ref is None else {"source": self.ref.source,
                                                     "d_star_m": self.est.d_star},
            sequence=None if seq is None else {"source": seq.source, "frames": len(seq)},
            recording=None if self.recorder is None else str(self.recorder.folder),
            estimator_age_s=self.est.age(self.t) if valid else None,
            vision=None if r is None else {"ok": r.ok, "reason": r.reason,
                                           "features": r.features_used,
                                           "reproj_rms_px": r.reproj_rms_px if r.ok else None,
                                           "path": r.path},
            preempted=self.preempted, **self.counts, **extra,
            feedforward=self.mission.feedforward_state(self.t, self.gim[0], self.gim[1],
                                                       self.att))
