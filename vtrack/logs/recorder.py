"""Flight logs: ``flight.mcap`` and ``flight.tlog`` in a run folder (docs/LOGS.md).

The recorder runs in the companion (as PX4's logger runs on board) and writes what the
companion consumed, *in the order it consumed it*: that is what makes ``sitl replay``
exact for a lockstep log.  Log times are simulation time (ns).

MCAP channels (message encoding ``json``, schema encoding ``jsonschema``):

    /camera/image        foxglove.CompressedImage   the JPEG (base64), as Foxglove opens it
    /camera/meta         vtrack.FrameMeta           exposure time, intrinsics, pan/tilt
    /mavlink/out         vtrack.MavlinkPacket       raw MAVLink 2 from the vehicle
    /mavlink/in          vtrack.MavlinkPacket       raw MAVLink 2 to the vehicle (the
                                                    companion's and the ground station's)
    /truth               vtrack.Truth               ground truth of follower, gimbal, leader
    /companion/state     vtrack.CompanionState      mode, vision quality, x̄_h, e_θ, ...
    /clock               vtrack.ClockTick           lockstep ticks as the companion took them
    /companion/command   vtrack.Command             ground-station commands and the replies

``flight.tlog`` is the MAVLink stream both ways in the standard tlog layout (each packet
prefixed by its time as a big-endian uint64 of microseconds since the Unix epoch: the
run's wall-clock start plus simulation time), which pymavlink's ``mavlogdump.py`` and
QGroundControl's log replay read.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from pathlib import Path

from vtrack.wire.mav import packet_header

__all__ = ["FlightRecorder", "SCHEMAS", "TOPICS"]

_PACKET = {"type": "object", "properties": {
    "msgid": {"type": "integer"}, "name": {"type": "string"},
    "sysid": {"type": "integer"}, "compid": {"type": "integer"},
    "data": {"type": "string", "contentEncoding": "base64",
             "description": "the MAVLink 2 packet, bytes as sent"}}}

SCHEMAS = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "type": "object", "properties": {
            "timestamp": {"type": "object", "properties": {
                "sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"}}},
    "vtrack.FrameMeta": {"type": "object", "description": "transport/frame_meta.py"},
    "vtrack.MavlinkPacket": _PACKET,
    "vtrack.Truth": {"type": "object", "description": "simulator/vehicle_sim.py truth()"},
    "vtrack.CompanionState": {"type": "object", "description": "autopilot/companion.py state()"},
    "vtrack.ClockTick": {"type": "object", "properties": {
        "step": {"type": "integer"}, "t_ns": {"type": "integer"},
        "frames": {"type": "integer"}}},
    "vtrack.Command": {"type": "object", "properties": {
        "cmd": {"type": "string"}, "args": {"type": "object"},
        "attachment": {"type": ["string", "null"], "contentEncoding": "base64"},
        "reply": {"type": "object"}}},
}

TOPICS = {
    "/camera/image": "foxglove.CompressedImage",
    "/camera/meta": "vtrack.FrameMeta",
    "/mavlink/out": "vtrack.MavlinkPacket",
    "/mavlink/in": "vtrack.MavlinkPacket",
    "/truth": "vtrack.Truth",
    "/companion/state": "vtrack.CompanionState",
    "/clock": "vtrack.ClockTick",
    "/companion/command": "vtrack.Command",
}


class FlightRecorder:
    """Writes one run's ``flight.mcap`` and ``flight.tlog``; :meth:`close` finishes both
    (the MCAP summary and index are written then; a closed log is complete)."""

    def __init__(self, folder, epoch_unix: float | None = None, metadata: dict | None = None):
        from mcap.writer import CompressionType, Writer

        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.epoch = time.time() if epoch_unix is None else float(epoch_unix)
        self._mcap_f = open(self.folder / "flight.mcap", "wb")
        self._tlog = open(self.folder / "flight.tlog", "wb")
        # zstd chunks: 40 % smaller than uncompressed for +0.1 s per minute of flight
        self.w = Writer(self._mcap_f, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="vtrack")
        schema_ids = {name: self.w.register_schema(name, "jsonschema",
                                                   json.dumps(s).encode())
                      for name, s in SCHEMAS.items()}
        self.ch = {topic: self.w.register_channel(topic, "json", schema_ids[schema])
                   for topic, schema in TOPICS.items()}
        self.w.add_metadata("vtrack", {k: str(v) for k, v in (metadata or {}).items()})
        self.counts = {t: 0 for t in TOPICS}
        self.seq = 0
        self.closed = False
        self.busy_s = 0.0  # wall time spent in the recorder

    def _put(self, topic: str, t_s: float, obj):
        data = obj if isinstance(obj, bytes) else json.dumps(obj, separators=(",", ":")).encode()
        ns = max(0, int(round(t_s * 1e9)))
        self.w.add_message(self.ch[topic], log_time=ns, data=data, publish_time=ns,
                           sequence=self.seq)
        self.seq += 1
        self.counts[topic] += 1

    # ----------------------------------------------------------------- streams
    def mavlink(self, direction: str, t_s: float, data: bytes):
        """A raw MAVLink packet; ``direction`` "out" (from the vehicle) or "in"."""
        if self.closed:
            return
        t0 = time.perf_counter()
        msgid, sysid, compid = packet_header(data)
        self._put(f"/mavlink/{direction}", t_s, {
            "msgid": msgid, "sysid": sysid, "compid": compid,
            "data": base64.b64encode(data).decode()})
        self._tlog.write(struct.pack(">Q", int(round((self.epoch + t_s) * 1e6))) + data)
        self.busy_s += time.perf_counter() - t0

    def frame(self, t_s: float, jpeg: bytes, meta_json: bytes):
        if self.closed:
            return
        t0 = time.perf_counter()
        sec = int(t_s)
        self._put("/camera/image", t_s, {
            "timestamp": {"sec": sec, "nsec": int(round((t_s - sec) * 1e9))},
            "frame_id": "camera", "format": "jpeg", "data": base64.b64encode(jpeg).decode()})
        self._put("/camera/meta", t_s, bytes(meta_json))
        self.busy_s += time.perf_counter() - t0

    def json(self, topic: str, t_s: float, obj):
        """Truth, companion state, clock ticks, commands: JSON objects (or their bytes)."""
        if not self.closed:
            t0 = time.perf_counter()
            self._put(topic, t_s, obj)
            self.busy_s += time.perf_counter() - t0

    def close(self):
        if self.closed:
            return
        self.closed = True
        try:
            self.w.finish()
        finally:
            self._mcap_f.close()
            self._tlog.close()
