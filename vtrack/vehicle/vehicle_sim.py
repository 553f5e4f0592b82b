"""One simulated vehicle, no I/O: physics, gimbal, flight controller, telemetry, camera.

``VehicleSim.receive(bytes)`` feeds raw MAVLink from any link; ``VehicleSim.step()``
advances one physics step and returns what to send: ``(mavlink_bytes, frames)``.  The
process shell (:mod:`vtrack.vehicle.vehicle_process`) wires it to zenoh, UDP and a clock.

Start states: ``"ground"`` puts the vehicle on the ground below the scenario's start,
disarmed, level, with the scenario's yaw (as PX4 SITL boots); ``"air"`` starts at the
scenario's exact pose (the seed's initial conditions), armed and holding there.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from vtrack.geometry.so3 import R_to_rpy, rot_z
from vtrack.wire.mav import Codec, Parser, mavlink
from vtrack.wire.timing import Stages
from .camera.camera_protocol import CameraComponent, for_camera
from .camera.sensor import CameraSensor
from .flight_control.mission import Geo
from .flight_control.px4 import (COMP_AUTOPILOT, COMP_GIMBAL, FlightController, Params,
                                 scenario_params)
from .physics.from_scenario import gimbal_params, initial_state, quad_params
from .telemetry import Home, Telemetry
from .physics.gimbal import gimbal_step
from .physics.ground_contact import apply_ground_contact
from .physics.quadrotor import QuadState, saturate4, step_saturated
from .world.leader import Leader

__all__ = ["VehicleSim"]


class VehicleSim:
    def __init__(self, sc, sysid: int = 1, start: str = "ground", home: Home = Home(),
                 params: dict | None = None, camera: bool = True, camera_rate: float | None = None):
        self.sc = sc
        self.sysid = sysid
        self.qp = quad_params(sc)
        self.gp = gimbal_params(sc)
        self.dt = 1.0 / sc.vehicle.physics_rate_hz
        self.k = 0  # physics step index; t = k * dt
        self.leader = Leader.from_scenario(sc) if sc.mode == "leader-follow" else None
        q, g = initial_state(sc, self.leader)
        # the scenario's rate-loop gains, then explicit parameters (--param) over them
        self.fc = FlightController(sysid, self.qp, self.gp,
                                   Params({**scenario_params(sc), **(params or {})}))
        if start == "ground":
            yaw = float(R_to_rpy(q.R)[2])
            q = QuadState(x=np.array([q.x[0], q.x[1], 0.0]), R=rot_z(yaw))
        elif start == "air":
            self.fc.armed = True
            self.fc.hold_sp, self.fc.hold_yaw = q.x.copy(), float(R_to_rpy(q.R)[2])
        else:
            raise ValueError(f"start must be 'ground' or 'air', got {start!r}")
        self.q, self.g = q, g
        self.on_ground = start == "ground"
        self.fc.home = np.array([q.x[0], q.x[1], 0.0])
        self.fc.home_amsl = home.alt_m
        self.fc.home_global = Geo(home.lat_deg, home.lon_deg, home.alt_m)
        self.telemetry = Telemetry(sysid, self.fc, home, self.qp)
        self.telemetry.home_x = self.fc.home.copy()
        self.codecs = {COMP_AUTOPILOT: Codec(sysid, COMP_AUTOPILOT),
                       COMP_GIMBAL: Codec(sysid, COMP_GIMBAL)}
        self.parser = Parser()
        self.forward: list[bytes] = []  # other components' STATUSTEXT, routed to the links
        self.camera = CameraSensor.from_scenario(sc) if camera else None
        # the MAVLink camera protocol, component 100 (camera_protocol.py); the shell sets
        # camera_mav.streaming and .bitrate_source when it runs a VideoStreamer (video)
        self.camera_mav = CameraComponent.from_scenario(sc, sysid, fps=camera_rate) \
            if camera else None
        self.video = None
        self.received_types: dict = {}  # message name → count (_count_in)
        self.frame_period = 1.0 / (camera_rate or sc.camera.rate_hz)
        self.next_frame_t = 0.0  # frames at their own rate, on the first step at or after
        self.u1, self._tau = 0.0, (0.0, 0.0, 0.0)  # the inputs applied over the last step
        self.frames_published = 0
        self.stages = Stages()  # wall time per part of step(), for the exit summary
        self._emitted_k = -1  # the step whose telemetry emit() has sent
        # a worker thread that renders and encodes frames while the physics steps on
        # (OpenCV releases the GIL); set by the shell (start_render_thread), else inline
        self.render_pool = None
        self._own_pool = True  # the render pool is this vehicle's (shut down with it)
        self._in_flight: list = []  # (t_exposure, Future of a Frame or None), in order
        # render thread: called there with each frame as soon as it is encoded (the
        # shell publishes it from that thread: a frame the companion waits for need not
        # wait for the main loop's next step); such frames come back from take_frames
        # too, marked published (Frame.published), in order
        self.frame_sink = None
        self._hold_frames = False  # lockstep: the shell takes them (take_frames) at ticks

    def start_render_thread(self, hold: bool = False, pool=None):
        """Render frames on a worker thread: :meth:`step` then returns only the frames
        already finished (none with ``hold``), and :meth:`take_frames` the ones exposed
        before a time (the lockstep shell publishes a period's frames before the next
        period's tick).  ``pool``: an executor shared with other airframes (``sitl fleet
        --render-threads``), which its owner shuts down; by default a thread of this
        vehicle's own."""
        from concurrent.futures import ThreadPoolExecutor

        self._hold_frames = hold
        self._own_pool = pool is None
        self.render_pool = pool or ThreadPoolExecutor(1, thread_name_prefix="render")

    def stop_render_thread(self):
        if self.render_pool is not None:
            if self._own_pool:
                self.render_pool.shutdown(wait=True)
            else:
                self.take_frames()  # this vehicle's renders, joined
            self.render_pool = None

    def take_frames(self, before_t: float | None = None, wait: bool = True) -> list:
        """The rendered frames exposed before ``before_t`` (all if None), in order; with
        ``wait`` it joins their renders, else it stops at the first unfinished one."""
        out = []
        while self._in_flight and (before_t is None or self._in_flight[0][0] < before_t):
            fut = self._in_flight[0][1]
            if not wait and not fut.done():
                break
            self._in_flight.pop(0)
            t0 = time.perf_counter()
            fr = fut.result()
            self.stages.add("waiting for the render", time.perf_counter() - t0)
            if fr is not None:
                out.append(fr)
        return out

    def frames_before(self, before_t: float) -> int:
        """How many frames exposed before ``before_t`` are rendering or rendered, not yet
        taken (:meth:`take_frames`)."""
        return sum(1 for t, _ in self._in_flight if t < before_t)

    def _capture(self, t, x, R, g, ls, fault):
        t0 = time.perf_counter()
        fr = self.camera.capture(t, x, R, g, ls)
        if fault == 2:  # 2 = corrupt frames: the JPEG cut short after its header
            fr = dataclasses.replace(fr, jpeg=fr.jpeg[:600])
        self.stages.add("camera render+encode", time.perf_counter() - t0)
        sink = self.frame_sink
        if sink is not None and self.render_pool is not None:  # (on the render thread)
            sink(fr)
            fr = dataclasses.replace(fr, published=True)
        return fr

    @property
    def tau(self) -> np.ndarray:
        """The torques applied over the last step (N·m, F), saturated."""
        return np.array(self._tau)

    @tau.setter
    def tau(self, value):
        self._tau = tuple(float(v) for v in value)

    @property
    def t(self) -> float:
        return self.k * self.dt

    def receive(self, data: bytes) -> int:
        """Raw MAVLink bytes from any link; returns how many messages were accepted."""
        msgs = self.parser.feed(data)
        for m in msgs:
            self._count_in(m)
            if m.get_type() == "STATUSTEXT" and m.get_srcComponent() != COMP_AUTOPILOT:
                self.forward.append(bytes(m.get_msgbuf()))  # routed on, as PX4 does
                continue
            if self.camera_mav is not None and for_camera(m, self.sysid):
                self.forward += self.camera_mav.answer(m, self.t)  # ack + message, from 100
                continue
            if m.get_type() == "SETUP_SIGNING":
                self._setup_signing(m)
                continue
            try:
                self.fc.handle(m, self.t, self.q, self.g, self.on_ground)
            except Exception as e:  # a malformed field must never stop the vehicle
                self.fc.rejected += 1
                self.fc.statustext(4, f"Rejected {m.get_type()[:24]}: {type(e).__name__}")
        return len(msgs)

    def _count_in(self, m):
        """What reached the vehicle, by message (COMMAND_LONG/INT by command): the exit
        summary's ``mavlink_in_types`` (a dry-run companion is tested against it)."""
        name = m.get_type()
        if name in ("COMMAND_LONG", "COMMAND_INT"):
            e = mavlink.enums["MAV_CMD"]
            name = f"{name}/{e[m.command].name if m.command in e else m.command}"
        self.received_types[name] = self.received_types.get(name, 0) + 1

    def _setup_signing(self, m):
        """SETUP_SIGNING (MAVLink 2 signing): refused while armed, as PX4 does; otherwise
        the key signs everything from now on and unsigned input is refused."""
        if m.target_system not in (0, self.sysid):
            return
        if self.fc.armed:
            self.fc.statustext(4, "SETUP_SIGNING refused: vehicle armed", self.t)
            return
        from vtrack.wire.mav import UNSIGNED_ALLOWED, _now_10us, set_signing

        key = bytes(m.secret_key)
        if len(key) != 32 or not any(key):  # all zeros: signing off, as the spec says
            set_signing(None)
            for mav in [self.parser.mav] + [c.mav for c in self.codecs.values()]:
                mav.signing.secret_key, mav.signing.sign_outgoing = None, False
            self.fc.statustext(6, "Signing disabled", self.t)
            return
        set_signing(key)
        for c in self.codecs.values():
            c.mav.signing.secret_key, c.mav.signing.sign_outgoing = key, True
            c.mav.signing.timestamp = max(int(m.initial_timestamp), _now_10us())
        sig = self.parser.mav.signing
        sig.secret_key, sig.timestamp = key, max(int(m.initial_timestamp), _now_10us())
        sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED
        self.fc.statustext(6, "Signing enabled", self.t)

    def _pack(self, pairs) -> list[bytes]:
        return [self.codecs[c].pack(m) for c, m in pairs]

    def heartbeat(self) -> list[bytes]:
        """The autopilot's HEARTBEAT now, outside the telemetry schedule (a paused
        vehicle sends it at 1 Hz of wall time: a ``udpin:`` peer finds it by it, as it
        finds PX4 before any stream is asked for)."""
        self.telemetry.pending.append((mavlink.MAVLINK_MSG_ID_HEARTBEAT, None))
        return self._pack(self.telemetry.due(self.t, self.q, self.g, self.on_ground,
                                             scheduled=False))

    def replies(self) -> list[bytes]:
        """Packets answering what was received since the last step (acks, values...)."""
        if not self.fc.outbox and not self.forward:
            return []  # most steps
        out = self._pack(self.fc.outbox) + self.forward
        self.fc.outbox.clear()
        self.forward = []
        return out

    def emit(self) -> list[bytes]:
        """Replies to what was received (acks first, as PX4), then the telemetry due at the
        current time t, sampled from the state *at* t (including messages those commands
        requested).  The lockstep shell calls it before publishing a tick, so a client
        computing the period that starts at t sees the state at t, not one sampled a
        telemetry interval earlier; :meth:`step` calls it if nobody did."""
        t0 = time.perf_counter()
        out = self.replies()
        scheduled = self._emitted_k != self.k
        self._emitted_k = self.k
        out += self._pack(self.telemetry.due(self.t, self.q, self.g, self.on_ground, scheduled))
        if self.camera_mav is not None and scheduled:
            out += self.camera_mav.due(self.t)  # its 1 Hz HEARTBEAT (after the autopilot's)
        self.stages.add("telemetry", time.perf_counter() - t0)
        return out

    def step(self):
        """Advance one physics step.  Returns (list of MAVLink packets, list of frames)."""
        t = self.t
        out = self.emit()
        t1 = time.perf_counter()
        frames = []
        if self.camera is not None and t + 1e-9 >= self.next_frame_t:
            self.next_frame_t += self.frame_period
            ls = self.leader.state(t) if self.leader else None
            fault = int(self.fc.params.get("SIM_CAM_FAIL"))
            if fault != 1:  # SIM_CAM_FAIL: 1 = the camera delivers nothing
                self.frames_published += 1
                if self.render_pool is None:
                    frames.append(self._capture(t, self.q.x, self.q.R, self.g, ls, fault))
                else:  # the state is immutable (each step makes new arrays): no copies
                    self._in_flight.append((t, self.render_pool.submit(
                        self._capture, t, self.q.x, self.q.R, self.g, ls, fault)))
            t1 = time.perf_counter()
        if self._in_flight and not self._hold_frames:
            frames += self.take_frames(wait=False)
        u1, tau, pr, tr = self.fc.control(t, self.dt, self.q, self.g, self.on_ground)
        out += self._pack(self.fc.outbox)
        self.fc.outbox.clear()
        u1, t0, t1_, t2 = saturate4(u1, *tau, self.qp)
        self.u1, self._tau = u1, (t0, t1_, t2)
        self.telemetry.last_u1 = u1
        self.fc.battery_update(self.dt, u1, self.on_ground, t)  # the thrust applied
        q = step_saturated(self.q, u1, t0, t1_, t2, self.dt, self.qp)  # saturated above
        self.q, self.on_ground = apply_ground_contact(q, self.u1, self.qp)
        self.g = gimbal_step(self.g, pr, tr, self.dt, self.gp)
        self.k += 1
        self.stages.add("flight control+physics", time.perf_counter() - t1)
        return out, frames

    def truth(self) -> dict:
        """Ground truth for logs and metrics (never read by the companion)."""
        d = {"t": self.t, "x_IF_I": self.q.x.tolist(), "R_I_F": self.q.R.ravel().tolist(),
             "v_IF_F": self.q.v.tolist(), "w_IF_F": self.q.w.tolist(),
             "pan": self.g.pan, "tilt": self.g.tilt, "pan_rate": self.g.pan_rate,
             "tilt_rate": self.g.tilt_rate, "u1": self.u1, "tau": self.tau.tolist(),
             "armed": self.fc.armed, "mode": self.fc.mode_name(), "on_ground": self.on_ground}
        if self.leader:
            ls = self.leader.state(self.t)
            d.update({"x_IL_I": ls.x_IL_I.tolist(), "R_I_L": ls.R_I_L.ravel().tolist(),
                      "v_IL_I": ls.v_IL_I.tolist()})
        return d

    def truth_json(self) -> bytes:
        return json.dumps(self.truth(), separators=(",", ":")).encode()

    def __repr__(self):
        return (f"VehicleSim(sysid={self.sysid}, t={self.t:.3f}, mode={self.fc.mode_name()}, "
                f"armed={self.fc.armed})")


