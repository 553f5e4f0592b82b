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

from transport import keys

__all__ = ["main", "build_parser", "Companion"]

COMP_COMPANION = 191  # MAV_COMP_ID_ONBOARD_COMPUTER


def build_parser(prog="sitl companion") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Run the onboard companion: vision, "
                                 "estimator and the seed's leader-follower controller, "
                                 "commanding the vehicle over MAVLink on zenoh.")
    ap.add_argument("--scenario", default="leader-follow",
                    help="scenario for gains, d* and the pattern's shape (default leader-follow)")
    ap.add_argument("--reference", required=True, metavar="IMAGE",
                    help="reference image F* (PNG or JPEG) of the leader's pattern")
    ap.add_argument("--intrinsics", required=True, metavar="FILE",
                    help="the reference's intrinsics (OpenCV calibration YAML/JSON)")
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
    ap.add_argument("--loss-hold", type=float, default=0.5,
                    help="seconds without vision before holding")
    ap.add_argument("--loss-stop", type=float, default=3.0,
                    help="seconds without vision before streaming stops (vehicle failsafe)")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many sim seconds (0: until stopped)")
    ap.add_argument("--stats-out", metavar="FILE", help="write the exit summary as JSON here")
    return ap


class Companion:
    """The companion's logic on decoded inputs; the shell below wires it to zenoh."""

    def __init__(self, sc, ref, sysid, args):
        from autopilot.control.leader_follower import Gains, check_remark6
        from autopilot.estimator.relative_pose import RelativePoseEstimator
        from autopilot.vision.pipeline import LeaderVision
        from transport.mav import Codec

        self.sc, self.sysid, self.args = sc, sysid, args
        self.g = Gains.from_scenario(sc)
        check_remark6(self.g.delta, sc.gimbal.pan_limit_rad)
        L = sc.leader
        self.vision = LeaderVision(ref, inner_ratio=L.pattern_inner_m / L.pattern_outer_m)
        d_star = ref.d_star if ref.d_star and ref.d_star > 0 else sc.follow.desired_height_m
        self.est = RelativePoseEstimator(d_star, gain=args.estimator_gain)
        self.codec = Codec(sysid, COMP_COMPANION)
        self.thrust_max = sc.vehicle.thrust_max_n
        self.hover = sc.vehicle.mass_kg * sc.vehicle.gravity_m_s2 / self.thrust_max
        self.odo = None  # (t, v, w)
        self._tel_pending = False
        self.intervals_requested = False
        self.gim = (0.0, 0.0, 0.0, 0.0)  # pan, tilt, pan rate, tilt rate
        self.hb = None
        self.t = 0.0
        self.stream_since = None
        self.streaming = True
        self.last_ok = None
        self.mode = "waiting"
        self.last_offboard_request = -1e9
        self.events: list = []
        self.counts = {"frames": 0, "vision_ok": 0, "setpoints": 0, "ticks": 0}
        self.last_result = None
        self.outbox: list = []

    # ---------------------------------------------------------------- inputs
    def on_mavlink(self, msg):
        t = msg.get_type()
        if t == "ODOMETRY":
            self._flush_telemetry()
            self.t = msg.time_usec * 1e-6
            self.odo = (self.t, np.array([msg.vx, msg.vy, msg.vz]),
                        np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))
            self._tel_pending = True  # handed over once the same step's gimbal status is in
        elif t == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            from autopilot.commands import pan_tilt_from_status
            self.gim = pan_tilt_from_status(msg)
        elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.hb = msg

    def _flush_telemetry(self):
        """Hand the last ODOMETRY sample, with the newest gimbal state, to the estimator.
        The vehicle sends a step's gimbal status after its ODOMETRY, so a sample waits
        for the next ODOMETRY or control period instead of taking a stale gimbal rate."""
        if not self._tel_pending:
            return
        self._tel_pending = False
        from autopilot.estimator.relative_pose import Telemetry

        t, v, w = self.odo
        p, tl, pr, tr = self.gim
        self.est.on_telemetry(Telemetry(t, v, w, p, tl, pr, tr))

    def on_vision(self, r):
        self.counts["frames"] += 1
        self.last_result = r
        if r.ok:
            self.counts["vision_ok"] += 1
            self.est.on_measurement(r.t_exposure_s, r.R_bar, r.xbar_h)
            if self.last_ok is None or self.t - self.last_ok > self.args.loss_hold:
                self.event("Vision: leader acquired")
            self.last_ok = r.t_exposure_s

    def event(self, text):
        self.events.append((self.t, text))
        self.outbox.append(self._statustext(text))

    def _statustext(self, text):
        from transport.mav import mavlink
        return self.codec.pack(mavlink.MAVLink_statustext_message(
            mavlink.MAV_SEVERITY_INFO, text[:50].encode(), 0, 0))

    # ---------------------------------------------------------------- control
    def control(self) -> list[bytes]:
        """One control period: the packets to send."""
        from autopilot.commands import (attitude_target_msg, gimbal_rate_msg, hold_setpoint,
                                        rates_and_thrust)
        from autopilot.control.leader_follower import LFState, control_inputs
        from transport.mav import PX4, mavlink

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
        lost_for = float("inf") if self.last_ok is None else t - self.last_ok
        if lost_for > self.args.loss_stop and self.last_ok is not None:
            if self.streaming:
                self.streaming = False
                self.mode = "stopped"
                out.append(self._statustext("Vision lost: stopping setpoints"))
                self.events.append((t, "stopped streaming"))
            return out
        pan, tilt, _, _ = self.gim
        in_offboard = self.hb is not None and PX4.decode(self.hb.custom_mode)[0] == \
            PX4.MAIN_OFFBOARD
        # The law runs only once the vehicle flies our setpoints: before OFFBOARD the
        # stream is the hold setpoint, so the gimbal does not turn under a body that is
        # still in position hold (which would sweep the leader out of view).
        if self.est.valid and lost_for <= self.args.loss_hold and in_offboard:
            Rb, xh = self.est.estimate(t)
            Un, *_ = control_inputs(LFState(Rb, xh, self.odo[1], self.odo[2], pan, tilt), self.g)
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
        d = {"t": self.t, "mode": self.mode, "streaming": self.streaming,
             "estimator_age_s": self.est.age(self.t) if self.est.valid else None,
             "vision": None if r is None else {"ok": r.ok, "reason": r.reason,
                                               "features": r.features_used,
                                               "reproj_rms_px": r.reproj_rms_px if r.ok else None,
                                               "path": r.path},
             **self.counts}
        if self.est.valid:
            from geometry.so3 import log_so3
            Rb, xh = self.est.estimate(self.t)
            d["xbar_h"] = [float(v) for v in xh]
            d["e_theta"] = [float(v) for v in log_so3(Rb)]
        return d


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import scenario as scn
    from autopilot.vision.reference import load_leader_reference
    from autopilot.vision.result import VisionError

    try:
        sc = scn.load(args.scenario)
        L = sc.leader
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

    from transport.frame_meta import FrameMeta
    from transport.mav import Parser
    from transport.session import open_session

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
        pub_in = session.declare_publisher(k("mavlink/in"), express=True,
                                           priority=zenoh.Priority.INTERACTIVE_HIGH,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        pub_ack = session.declare_publisher(k("clock/ack"), express=True,
                                            priority=zenoh.Priority.INTERACTIVE_HIGH,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        pub_state = session.declare_publisher(k("companion/state"))
        parser = Parser()
        results: queue.Queue = queue.Queue()
        frames_in: queue.Queue = queue.Queue(maxsize=1)

        def drain_tel():
            while (s := sub_tel.try_recv()) is not None:
                for m in parser.feed(s.payload.to_bytes()):
                    if m.get_srcSystem() == args.sysid:
                        comp.on_mavlink(m)

        def take_frames():
            out = []
            while (s := sub_cam.try_recv()) is not None:
                out.append((s.payload.to_bytes(), FrameMeta.from_json(s.attachment.to_bytes())))
            return out

        if not args.lockstep:
            def vision_loop():
                while not stop.is_set():
                    try:
                        data, meta = frames_in.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    results.put(comp.vision.process(data, meta))

            worker = threading.Thread(target=vision_loop, name="vision", daemon=True)
            worker.start()
        pending = []  # lockstep: (t_available, result)
        frames_seen = 0
        last_state = -1.0
        last_tick = -1
        period = 1.0 / args.control_rate
        next_t = time.perf_counter()
        while not stop.is_set():
            if args.lockstep:
                smp = sub_clk.try_recv()
                if smp is None:
                    drain_tel()
                    time.sleep(0.0002)
                    continue
                tick = json.loads(smp.payload.to_bytes())
                if tick["step"] <= last_tick:
                    # a re-published tick: its ack may have been lost — answer it again
                    pub_ack.put(json.dumps({"step": tick["step"], "client": "companion"}))
                    continue
                last_tick = tick["step"]
                drain_tel()
                comp.t = max(comp.t, tick["t_ns"] * 1e-9)
                # every frame the vehicle has published before this tick, in order (the
                # tick says how many), so that a lockstep run is reproducible
                want = int(tick.get("frames", 0))
                deadline = time.perf_counter() + 5.0
                while frames_seen < want and time.perf_counter() < deadline:
                    got = take_frames()
                    if not got:
                        time.sleep(0.0002)
                    for data, meta in got:
                        frames_seen += 1
                        pending.append((meta.t_exposure_s + args.vision_latency,
                                        comp.vision.process(data, meta)))
                while pending and pending[0][0] <= comp.t + 1e-9:
                    comp.on_vision(pending.pop(0)[1])
                comp.counts["ticks"] += 1
            else:
                now = time.perf_counter()
                if now < next_t:
                    time.sleep(min(next_t - now, 0.002))
                    continue
                next_t += period
                drain_tel()
                for data, meta in take_frames()[-1:]:
                    try:
                        frames_in.put_nowait((data, meta))
                    except queue.Full:
                        pass  # the worker is busy: this frame is dropped
                while not results.empty():
                    comp.on_vision(results.get())
            for pkt in comp.control():
                pub_in.put(pkt)
            if args.lockstep:
                pub_ack.put(json.dumps({"step": last_tick, "client": "companion"}))
            if comp.t - last_state >= 0.1:
                last_state = comp.t
                pub_state.put(json.dumps(comp.state()))
            if args.duration and comp.t >= args.duration:
                break
        summary = {"t": comp.t, **comp.counts, "mode": comp.mode, "events": comp.events[-30:]}
        print("sitl companion: " + json.dumps(summary), file=sys.stderr)
        if args.stats_out:
            with open(args.stats_out, "w") as f:
                json.dump(summary, f, indent=2)
        return 0
    finally:
        stop.set()
        if worker is not None:
            worker.join(timeout=2)
        session.close()


if __name__ == "__main__":
    sys.exit(main())
