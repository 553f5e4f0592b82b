"""The companion's zenoh side (:class:`Links`): its keys (subscribers, publishers),
the drains of telemetry, logged samples, camera frames and commands, the lockstep
keep-alive on ``clock/ack``, and the wiring of the real-time :class:`CommandWorker`;
with :class:`Liveness`, the vehicle-silence bound.  Used by
:mod:`vtrack.companion.process`, whose module docstring describes the behaviour."""

from __future__ import annotations

import collections
import json
import queue
import threading
import time

from vtrack.wire import keys
from vtrack.wire.lockstep import parse_tel_stamp
from vtrack.wire.mav import split_packets

__all__ = ["Links", "Liveness", "CommandWorker", "QUEUE_BYTES"]

#: byte bound of each inbound queue (vtrack/wire/bounded.py), ≥ 10 s of what a flight
#: sends there at its highest rate (1 kHz telemetry ≈ 0.2 MB/s; 30 frames/s of ≈ 45 KB;
#: a reference upload is at most 64 MiB, so the command queue holds one and a half)
QUEUE_BYTES = {"mavlink/out": 8 << 20, "mavlink/in": 4 << 20, "truth": 4 << 20,
               "clock": 8 << 20, "camera/jpeg": 48 << 20, "companion/command": 96 << 20}


class Liveness:
    """Is the vehicle still there?  ``heard()`` on every telemetry sample or clock tick,
    ``busy_until(now)`` after work of our own (a synchronous command); ``lost(now)`` once
    it has been heard and then silent for ``bound`` wall seconds.  A gap of more than
    ``ASLEEP_S`` between two ``lost`` checks (the loop checks every period) is *our*
    silence, not the vehicle's (SIGSTOP, a suspended VM, a starved process): what the
    vehicle sent meanwhile is still queued, unread, so the count starts again then —
    at most once in two bounds, so that a loop starved all the time still finds a dead
    vehicle (within two bounds and a gap)."""

    ASLEEP_S = 0.5

    def __init__(self, bound: float):
        self.bound, self.last = bound, None
        self._checked: float | None = None
        self._woke: float | None = None
        self.asleep = 0  # gaps of our own seen

    def heard(self, now: float | None = None):
        self.last = time.perf_counter() if now is None else now

    def busy_until(self, now: float):
        if self.last is not None:
            self.last = max(self.last, now)

    def lost(self, now: float) -> bool:
        if self._checked is not None and now - self._checked > self.ASLEEP_S and \
                self.last is not None and (self._woke is None or
                                           now - self._woke > 2 * self.bound):
            self.asleep += 1
            self._woke = now
            self.last = max(self.last, now)
        self._checked = now
        return self.last is not None and now - self.last > self.bound


class CommandWorker:
    """Heavy commands prepared on a thread of their own (command_api.prepare), applied on
    the control thread (:meth:`apply_done`, once a period).  One job at a time: the next
    is prepared only once the previous one's result is applied, so each sees the core as
    its predecessor left it."""

    def __init__(self, comp):
        from vtrack.companion.command_api import prepare

        self.comp, self._prepare = comp, prepare
        self.jobs: queue.Queue = queue.Queue()
        self.done: queue.Queue = queue.Queue()
        self.applied = threading.Event()
        self.closed = False
        self.thread = threading.Thread(target=self._loop, name="commands", daemon=True)
        self.thread.start()

    def submit(self, query, cmd):
        self.jobs.put((query, cmd))

    def _loop(self):
        while True:
            item = self.jobs.get()
            if item is None or self.closed:
                return
            query, cmd = item
            prepared = self._prepare(self.comp, cmd)
            self.applied.clear()
            self.done.put((query, cmd, prepared))
            self.applied.wait()

    def apply_done(self):
        """Control thread: apply what is prepared and reply; returns how many."""
        from vtrack.companion.command_api import dispatch

        n = 0
        while True:
            try:
                query, cmd, prepared = self.done.get_nowait()
            except queue.Empty:
                return n
            try:
                query.reply(query.key_expr, dispatch(self.comp, cmd, prepared=prepared)
                            .to_json())
            finally:
                query.drop()
                self.applied.set()
            n += 1

    def close(self):
        self.closed = True
        self.jobs.put(None)
        self.applied.set()
        self.thread.join(timeout=2)


class Links:
    """The companion's zenoh keys: subscribers, publishers, and the packets it sent (to
    tell them from others' on ``mavlink/in``, which are logged only)."""

    def __init__(self, session, sysid: int, fleet: str, lockstep: bool,
                 vehicle_timeout: float = 3.0, frame_wakes: bool = False):
        import zenoh

        from vtrack.wire.bounded import BoundedChannel as Q
        from vtrack.wire.wake import WakeChannel

        P = zenoh.Priority.INTERACTIVE_HIGH
        k = lambda s: keys.key(s, sysid, fleet)  # noqa: E731
        # every inbound queue bounded by bytes as well as by count (QUEUE_BYTES; beyond,
        # the oldest are dropped and counted): a flood cannot take the memory
        # each queue filled directly on the session's receiving thread (handler()), so
        # a lockstep tick never overtakes the telemetry sent before it
        self.tel = Q(100000, QUEUE_BYTES["mavlink/out"])
        if lockstep:
            # the tick wakes the loop at once, queued on zenoh's side and read in a
            # GIL-free recv() (vtrack/wire/handoff.py): the receive thread takes no GIL for
            # it.  Bounded by count: ticks come one a period and are read each period (a
            # tick re-published every 0.25 s while this side is busy); the callback queues
            # below still run on the same receive thread, so what the vehicle published
            # before a tick is queued before the tick reaches the ring
            from vtrack.wire.handoff import HandoffChannel

            self.clk = HandoffChannel(session, k("clock"), capacity=256)
        else:
            self.clk = WakeChannel(100000, QUEUE_BYTES["clock"])
        # lockstep: a frame's arrival wakes the wait for the clock (``frame_wakes``), so
        # its vision starts as it arrives, not at the tick that counts it (process.py)
        self.cam = Q(1000, QUEUE_BYTES["camera/jpeg"],
                     on_sample=self.clk.wake if frame_wakes else None) if lockstep else None
        # logged only (never used for control): ground truth and others' MAVLink
        self.truth = Q(100000, QUEUE_BYTES["truth"])
        self.others = Q(100000, QUEUE_BYTES["mavlink/in"])
        # a command wakes the lockstep wait for the clock (it is served at the loop's top)
        self.qbl = Q(100, QUEUE_BYTES["companion/command"],
                     on_sample=self.clk.wake if lockstep else None)
        # lockstep: the last tick computed (None in real time), and the commands stamped
        # with a later tick, held until it is computed (serve_commands)
        self.last_tick: int | None = -1 if lockstep else None
        self.deferred: list = []
        self._tel_later: collections.deque = collections.deque()  # (stamp, bytes)
        self.queues = {"mavlink/out": self.tel, "clock": self.clk, "truth": self.truth,
                       "mavlink/in": self.others, "companion/command": self.qbl}
        if lockstep:
            del self.queues["clock"]  # subscribed already (HandoffChannel), drops uncounted
        # lockstep: called on the receiving thread (arrival order across keys, for a
        # reproducible run); real time: from zenoh-python's callback thread, so the
        # receiving thread never waits for the GIL — called directly, it stalled every
        # key of the link behind the interpreter, the camera's frames too (real time
        # stalls, vtrack/companion/realtime.py)
        hd = (lambda ch: ch.handler()) if lockstep else \
            (lambda ch: zenoh.handlers.Callback(ch.callback, indirect=True))
        self._subs = [session.declare_subscriber(k(key), hd(ch))
                      for key, ch in self.queues.items() if key != "companion/command"]
        self._tel_sub = self._subs[0]  # mavlink/out: undeclared once ticks carry it
        self.tel_on_ticks = False

        if self.cam is None:  # real time: the newest frame only
            self.cam = session.declare_subscriber(k("camera/jpeg"),
                                                  zenoh.handlers.RingChannel(1))
        else:
            self.queues["camera/jpeg"] = self.cam
            self._subs.append(session.declare_subscriber(k("camera/jpeg"), self.cam.handler()))
        self._qbl = session.declare_queryable(k("companion/command"), self.qbl.callback)
        block = zenoh.CongestionControl.BLOCK
        self.pub_in = session.declare_publisher(k("mavlink/in"), express=True, priority=P,
                                                congestion_control=block)
        self.pub_ack = session.declare_publisher(k("clock/ack"), express=True, priority=P,
                                                 congestion_control=block)
        self.pub_state = session.declare_publisher(k("companion/state"))
        self.own: dict = {}  # packets we sent (bytes -> copies) not yet seen coming back
        self.bad = 0  # inbound samples dropped as malformed
        self.rejected_frames = 0  # camera frames refused by their header (size bounds)
        self.lost: str | None = None  # why the vehicle was lost, once it was
        self.taken = 0  # camera samples received, valid or not (lockstep's frame count)
        self.frames_missing = 0  # lockstep: frames a tick counted that never arrived
        self.alive = Liveness(vehicle_timeout)
        self.worker: CommandWorker | None = None  # real time: heavy commands off-thread
        self._keepalive_stop = threading.Event()
        self._keepalive = None
        if lockstep:
            self._keepalive = threading.Thread(target=self._keep_alive, name="keep-alive",
                                               daemon=True)
            self._keepalive.start()

    def _keep_alive(self):
        """Lockstep: the vehicle's ack timeout measures our silence, not our work."""
        from vtrack.wire.lockstep import KEEPALIVE_S, keepalive_json

        msg = keepalive_json("companion")
        while not self._keepalive_stop.wait(KEEPALIVE_S):
            try:
                self.pub_ack.put(msg)
            except Exception:  # the session is closing
                return

    def close(self):
        self._keepalive_stop.set()
        if self._keepalive is not None:
            self._keepalive.join(timeout=2)
        if self.worker is not None:
            self.worker.close()
        if hasattr(self.clk, "close"):  # lockstep's HandoffChannel: its waker thread
            self.clk.close()

    def drain_tel(self, comp, stages, upto: int | None = None):
        """Feed the vehicle's MAVLink to the companion.  Lockstep (``upto`` = the tick
        being computed, or the last one): only the samples stamped for a tick ≤ ``upto``
        (vtrack.wire.lockstep.tel_stamp); later ones wait, in order, for their tick."""
        if self.tel_on_ticks and not self._tel_later and not len(self.tel):
            return  # the ticks carry the telemetry and nothing is queued: every idle loop
        t0 = time.perf_counter()
        n = 0
        later = self._tel_later
        for smp in self.tel.drain():  # what is queued now: a flood cannot hold the loop
            n += 1
            att = smp.attachment
            later.append((parse_tel_stamp(att.to_bytes()) if att is not None else None,
                          smp.payload.to_bytes()))
        while later and (upto is None or later[0][0] is None or later[0][0] <= upto):
            comp.feed_mavlink(later.popleft()[1])
        if n:
            self.alive.heard()
        stages.add("telemetry in", time.perf_counter() - t0)

    def tick_telemetry(self, comp, stages, step: int, data: bytes | None):
        """Lockstep, a tick that carries its telemetry (``"telemetry": true``,
        vtrack.wire.lockstep): feed it.  At the first such tick ``mavlink/out`` is no
        longer listened to (one zenoh delivery a tick saved); what had arrived there is
        fed if it was stamped for an earlier tick and dropped if not (the ticks carry it)."""
        t0 = time.perf_counter()
        if not self.tel_on_ticks:
            self.tel_on_ticks = True
            self._subs.remove(self._tel_sub)
            self._tel_sub.undeclare()
            while (smp := self.tel.try_recv()) is not None:
                att = smp.attachment
                self._tel_later.append((parse_tel_stamp(att.to_bytes()) if att is not None
                                        else None, smp.payload.to_bytes()))
            for stamp, blob in self._tel_later:
                if stamp is None or stamp < step:
                    comp.feed_mavlink(blob)
            self._tel_later.clear()
        if data:
            comp.feed_mavlink(data)
        stages.add("telemetry in", time.perf_counter() - t0)

    def drain_logged(self, comp):
        rec = comp.recorder
        for smp in self.truth.drain():
            if rec is not None:
                data = smp.payload.to_bytes()
                try:
                    rec.json("/truth", float(json.loads(data)["t"]), data)
                except (ValueError, KeyError, TypeError, RecursionError, OverflowError):
                    self.bad += 1
        for smp in self.others.drain():
            data = smp.payload.to_bytes()
            n = self.own.get(data, 0)
            if n:  # our own packet coming back: logged once already, when sent
                if n == 1:
                    del self.own[data]
                else:
                    self.own[data] = n - 1
            elif rec is not None:
                for pkt in split_packets(data):
                    rec.mavlink("in", comp.t, pkt)

    def serve_commands(self, comp) -> int:
        """Answer queued commands; returns how many were served here.  Packets a command
        produced (a mode change, STATUSTEXT) go out with the next control period, which
        logs them.  With a worker (real time), heavy commands go to it and their results
        are applied here, at the next call."""
        if self.worker is None and not self.deferred and not len(self.qbl):
            return 0  # nothing queued (every loop of the lockstep companion): no more work
        from vtrack.companion.command_api import HEAVY, dispatch, parse

        n = self.worker.apply_done() if self.worker is not None else 0
        due = []
        if self.deferred and self.last_tick is not None:
            due = [d for d in self.deferred if d[1].step <= self.last_tick]
            self.deferred = [d for d in self.deferred if d[1].step > self.last_tick]
        for q in self.qbl.drain():
            payload = q.payload.to_bytes() if q.payload is not None else None
            blob = q.attachment.to_bytes() if q.attachment is not None else None
            cmd = parse(payload, blob)
            if not isinstance(cmd, str) and cmd.step is not None and \
                    self.last_tick is not None and cmd.step > self.last_tick:
                # lockstep: issued at a tick not computed yet; served once it is, so the
                # command applies from the period after it in every run
                self.deferred.append((q, cmd))
                continue
            due.append((q, cmd))
        if due and self.last_tick is not None:
            # lockstep: log what arrived before the command first (a record.stop after the
            # flight must not leave the last ground truth unlogged: the clock's wait wakes
            # for a command at once, but for the logged keys only every WAKER_PERIOD_S)
            self.drain_logged(comp)
        for q, cmd in due:
            if not isinstance(cmd, str) and cmd.cmd in HEAVY and self.worker is not None:
                self.worker.submit(q, cmd)  # replied once applied
                continue
            try:
                q.reply(q.key_expr, cmd if isinstance(cmd, str) else
                        dispatch(comp, cmd).to_json())
            finally:
                q.drop()
            n += 1
        return n

    def take_frames(self, limit: int | None = None, placeholders: bool = False) -> list:
        """The camera samples received (at most ``limit``: lockstep takes exactly the
        frames a tick counts, never the next period's), checked; bad ones counted (and,
        with ``placeholders``, listed as None: one entry a sample)."""
        from vtrack.wire.frame_meta import FrameMeta

        from vtrack.wire import images

        out = []
        while (limit is None or self.taken < limit) and \
                (smp := self.cam.try_recv()) is not None:
            self.taken += 1
            try:
                meta_json = smp.attachment.to_bytes()
                meta = FrameMeta.from_json(meta_json)
                data = smp.payload.to_bytes()
            except (AttributeError, ValueError, TypeError, KeyError):
                self.bad += 1  # a frame without (valid) metadata
                if placeholders:
                    out.append(None)
                continue
            try:
                images.check(data)  # before anything decodes it
            except images.ImageRejected:
                self.rejected_frames += 1
                if placeholders:
                    out.append(None)
                continue
            out.append((data, meta, meta_json))
        return out

    def send(self, packets):
        for pkt in packets:
            self.own[pkt] = self.own.get(pkt, 0) + 1  # a multiset: the same bytes may go twice
            self.pub_in.put(pkt)
        if len(self.own) > 10000:
            self.own.clear()

    def ack(self, step: int, attach: bytes | None = None):
        """Answer tick ``step``; in pipelined lockstep the period's MAVLink rides on the ack
        (``attach``) so the vehicle applies exactly it, one period later."""
        msg = f'{{"step": {int(step)}, "client": "companion"}}'  # json.dumps's bytes, faster
        if attach:
            self.pub_ack.put(msg, attachment=attach)
        else:
            self.pub_ack.put(msg)
