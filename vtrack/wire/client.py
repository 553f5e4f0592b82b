"""A MAVLink client of one vehicle, over zenoh or UDP: what a ground station, a companion
or a test uses to talk to ``sitl vehicle``.

    with VehicleLink.zenoh(sysid=1, connect=["tcp/127.0.0.1:7447"]) as v:
        v.wait_heartbeat()
        v.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)      # → COMMAND_ACK result

Received messages are queued by a background reader (zenoh's channel, or a UDP socket
read on demand); :meth:`recv` pops the next message of the wanted types.  Sent messages
come from (``own_sysid``, ``own_compid``), 255/190 by default (a ground station).
"""

from __future__ import annotations

import collections
import math
import socket
import time

from . import keys
from .mav import PX4, Codec, Parser, mavlink, packet_header, split_packets

__all__ = ["VehicleLink", "LinkTimeout"]


class LinkTimeout(TimeoutError):
    pass


class VehicleLink:
    #: messages kept for :meth:`recv` (a ring: the oldest are forgotten).  ``sitl run`` in
    #: real time pumps the link every 10 ms to read the vehicle's time and rarely pops:
    #: unbounded, the queue held every telemetry message of the flight (+1.3 MB/s of RSS,
    #: bench/soak.py).  10^4 is ~14 s of sitl vehicle's full stream.
    QUEUE_MAX = 10000
    SENT_MAX = 10000  # (wall time, bytes) of the last packets sent, kept for inspection

    def __init__(self, sysid: int, send_fn, poll_fn, close_fn, own_sysid=255, own_compid=190):
        self.sysid = sysid
        self._send = send_fn
        self._poll = poll_fn  # () -> list[bytes]
        self._close = close_fn
        self.codec = Codec(own_sysid, own_compid)
        self.parser = Parser()
        self.queue: collections.deque = collections.deque(maxlen=self.QUEUE_MAX)
        self.latest: dict = {}  # type -> last message seen
        self.sent_raw: collections.deque = collections.deque(maxlen=self.SENT_MAX)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def zenoh(cls, sysid=1, connect=(), listen=(), fleet=keys.DEFAULT_FLEET, session=None,
              **kw):
        import zenoh

        from .session import open_session

        own = session is None
        s = session or open_session(listen, connect)
        from .bounded import BoundedChannel

        # bounded by count and bytes (wire/bounded.py): 8192 samples is 8 s of the vehicle's
        # real-time stream (a sample a physics step); the byte bound counts payloads only,
        # and each queued sample also holds ~2-3 kB of zenoh and Python: 10^5 of them grew
        # `sitl run` 357 → 678 MB in a soak on an overloaded box (bench/soak.py)
        q = BoundedChannel(8192, 8 << 20)
        pub = s.declare_publisher(keys.key("mavlink/in", sysid, fleet), express=True,
                                  priority=zenoh.Priority.INTERACTIVE_HIGH,
                                  congestion_control=zenoh.CongestionControl.BLOCK)

        key = keys.key("mavlink/out", sysid, fleet)
        subs = [s.declare_subscriber(key, q.callback)]

        def poll():
            out = []
            while True:
                smp = q.try_recv()
                if smp is None:
                    return out
                out.append(smp.payload.to_bytes())

        def listen(on: bool):
            if on and not subs:
                subs.append(s.declare_subscriber(key, q.callback))
            elif not on and subs:
                subs.pop().undeclare()

        def close():
            listen(False)
            pub.undeclare()
            if own:
                s.close()

        link = cls(sysid, pub.put, poll, close, **kw)
        link.session = s
        link._listen = listen
        return link

    @classmethod
    def udp(cls, sysid=1, bind=("127.0.0.1", 14550), **kw):
        """Listen on ``bind`` (like QGroundControl on 14550) and answer the vehicle there."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(bind)
        sock.setblocking(False)
        peer = {"addr": None}

        def poll():
            out = []
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError, OSError):
                    return out
                peer["addr"] = addr
                out.append(data)

        def send(data):
            if peer["addr"] is None:
                raise LinkTimeout("no packet from the vehicle yet: its address is unknown")
            sock.sendto(data, peer["addr"])

        link = cls(sysid, send, poll, sock.close, **kw)
        link.sock = sock
        return link

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self._close()

    # ------------------------------------------------------------------ I/O
    def send(self, msg):
        data = self.codec.pack(msg)
        self.send_raw(data)

    def send_raw(self, data: bytes):
        self.sent_raw.append((time.time(), data))
        self._send(data)

    def pause(self):
        """Stop receiving the vehicle's telemetry (zenoh: the subscriber undeclared, so the
        vehicle sends it to no one here; ``sitl run`` once its last command is done);
        :meth:`resume` takes it up again.  A UDP link keeps its socket."""
        listen = getattr(self, "_listen", None)
        if listen is not None:
            listen(False)

    def resume(self):
        listen = getattr(self, "_listen", None)
        if listen is not None:
            listen(True)

    def discard(self) -> int:
        """Drop what has arrived, unparsed but for the autopilot's HEARTBEATs, the newest
        kept in ``latest`` (a client that only needs the acks of the commands it sends
        later: keeps the queue from growing); returns how many samples."""
        got = self._poll()
        for data in reversed(got):
            hb = [p for p in split_packets(data) if packet_header(p) == (0, self.sysid, 1)]
            if hb:
                for m in self.parser.feed(hb[-1]):
                    self.latest[m.get_type()] = m
                break
        return len(got)

    def pump(self):
        for data in self._poll():
            for m in self.parser.feed(data):
                if m.get_srcSystem() != self.sysid:
                    continue
                self.latest[m.get_type()] = m
                self.queue.append(m)

    def recv(self, types=None, timeout=5.0, cond=None):
        """Next message of the given types (and satisfying ``cond``) from the vehicle."""
        if isinstance(types, str):
            types = (types,)
        deadline = time.monotonic() + timeout
        while True:
            self.pump()
            while self.queue:
                m = self.queue.popleft()
                if (types is None or m.get_type() in types) and (cond is None or cond(m)):
                    return m
            if time.monotonic() > deadline:
                raise LinkTimeout(f"no {types or 'message'} within {timeout:g} s")
            time.sleep(0.0002)

    def drain(self):
        self.pump()
        self.queue.clear()

    def wait_heartbeat(self, timeout=10.0):
        return self.recv("HEARTBEAT", timeout, cond=lambda m: m.get_srcComponent() == 1)

    def command(self, command, p1=0.0, p2=0.0, p3=0.0, p4=0.0, p5=0.0, p6=0.0, p7=0.0,
                target_component=1, timeout=5.0):
        """COMMAND_LONG; returns the matching COMMAND_ACK's result."""
        self.send(mavlink.MAVLink_command_long_message(self.sysid, target_component, command, 0,
                                                       p1, p2, p3, p4, p5, p6, p7))
        ack = self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == command)
        return ack.result

    def set_mode(self, main, sub=0, timeout=5.0):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                            main, sub, timeout=timeout)

    def set_param(self, name: str, value: float, timeout=5.0):
        self.send(mavlink.MAVLink_param_set_message(self.sysid, 1, name.encode(), value,
                                                    mavlink.MAV_PARAM_TYPE_REAL32))
        return self.recv("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name).param_value

    @staticmethod
    def mode_of(hb) -> tuple:
        return PX4.decode(hb.custom_mode)

    @staticmethod
    def armed_of(hb) -> bool:
        return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def rates_setpoint(self, roll_rate, pitch_rate, yaw_rate, thrust):
        self.send(mavlink.MAVLink_set_attitude_target_message(
            0, self.sysid, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            [1.0, 0.0, 0.0, 0.0], roll_rate, pitch_rate, yaw_rate, thrust))

    def position_setpoint(self, x, y, z, yaw=math.nan, vx=0.0, vy=0.0, vz=0.0):
        mask = 0b110111000000 if math.isnan(yaw) else 0b100111000000
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, self.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, x, y, z, vx, vy, vz, 0, 0, 0,
            0.0 if math.isnan(yaw) else yaw, 0.0))

    def gimbal_rates(self, wx, wy, wz):
        """GIMBAL_MANAGER_SET_ATTITUDE with a NaN quaternion: angular velocity only."""
        nan = math.nan
        self.send(mavlink.MAVLink_gimbal_manager_set_attitude_message(
            self.sysid, 1, 0, 0, [nan, nan, nan, nan], wx, wy, wz))
