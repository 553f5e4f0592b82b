"""Flight logs: ``flight.mcap`` and ``flight.tlog`` in a run folder (docs/LOGS.md).

The recorder runs in the companion (as PX4's logger runs on board) and writes what the
companion consumed, *in the order it consumed it*: that is what makes ``sitl replay``
exact for a lockstep log.  Log times are simulation time (ns).

MCAP channels: frames and MAVLink in protobuf (raw bytes; :mod:`vtrack.logs.pb`), the
rest in JSON (message encoding ``json``, schema encoding ``jsonschema``):

    /camera/image        foxglove.CompressedImage   protobuf: the JPEG bytes, as Foxglove opens it
    /camera/meta         vtrack.FrameMeta           exposure time, intrinsics, pan/tilt
    /mavlink/out         vtrack.MavlinkPacket       protobuf: raw MAVLink 2 from the vehicle
    /mavlink/in          vtrack.MavlinkPacket       protobuf: raw MAVLink 2 to the vehicle (the
                                                    companion's and the ground station's)
    /truth               vtrack.Truth               ground truth of follower, gimbal, leader
    /companion/state     vtrack.CompanionState      mode, vision quality, x̄_h, e_θ, ...
    /clock               vtrack.ClockTick           lockstep ticks as the companion took them
    /companion/command   vtrack.Command             ground-station commands and the replies

**A killed recorder loses at most the last** :data:`CHUNK_PERIOD_S` **(0.15 s) of sim
time** (threaded, as in the companion: plus :data:`QUEUE_S`, 0.1 s, still queued).  Messages go to disk a zstd chunk at a time; a chunk is closed, written and
flushed to the OS when it reaches :data:`CHUNK_BYTES` (uncompressed) and, before any
message whose time is more than :data:`CHUNK_PERIOD_S` past the newest message already
on disk, so the open chunk (all a SIGKILL can take) never spans more than that.  Without
the footer that :meth:`FlightRecorder.close` writes, :mod:`vtrack.logs.reader` still
reads every closed chunk (with a warning).  The tlog is flushed with each chunk.  Files
are flushed, not fsynced: a killed process loses nothing the OS has, a machine that
loses power may.

``flight.tlog`` is the MAVLink stream both ways in the standard tlog layout (each packet
prefixed by its time as a big-endian uint64 of microseconds since the Unix epoch: the
run's wall-clock start plus simulation time), which pymavlink's ``mavlogdump.py`` and
QGroundControl's log replay read.

``log_format=1`` writes the layout of before (every channel JSON, frames and packets
base64 in it), which the reader still reads; for benches and tests only.
"""

from __future__ import annotations

import base64
import collections
import json
import math
import struct
import threading
import time
from pathlib import Path

from vtrack.logs import pb
from vtrack.wire.mav import packet_header

__all__ = ["FlightRecorder", "SCHEMAS", "TOPICS", "PROTOBUF_TOPICS", "CHUNK_PERIOD_S",
           "CHUNK_BYTES", "LOG_FORMAT"]

LOG_FORMAT = 2  # 1: all JSON, base64 bytes (before); 2: frames and MAVLink in protobuf

# the most sim time a killed recorder may lose (the bound is ≤ 0.5 s).  Threaded, a kill
# loses up to QUEUE_S + CHUNK_PERIOD_S = 0.25 s, under 1 % of a leader-follow flight's
# messages from 25 s on, for +1 % of file size.  0.25 + 0.2 s before: a kill at 30-36 s
# under load lost 0.39-0.43 s, 98.6-98.9 %, 2 of 20 (bench/recorder_kill.py)
CHUNK_PERIOD_S = 0.15
CHUNK_BYTES = 1 << 20     # a chunk is also closed at this size (uncompressed)
QUEUE_S = 0.1             # threaded: sim time queued at most before the caller writes
# threaded: the writer is woken once the queue spans this much sim time (a batch of ≈ 35
# messages of a 250 Hz lockstep flight), or after WAKE_WALL_S of wall time, not for every
# message: one wake-up a message (≈ 1,500 a simulated second) was a thread switch and a
# GIL hand-off each
WAKE_S = 0.02
WAKE_WALL_S = 0.05
_MESSAGE_RECORD = 31      # bytes of an MCAP Message record besides its data
_TLOG_STAMP = struct.Struct(">Q")  # a tlog record's time: µs since the Unix epoch
_MAX_T_S = 9.2e9           # log times below 2**63 ns (292 years)

_PACKET = {"type": "object", "properties": {
    "msgid": {"type": "integer"}, "name": {"type": "string"},
    "sysid": {"type": "integer"}, "compid": {"type": "integer"},
    "data": {"type": "string", "contentEncoding": "base64",
             "description": "the MAVLink 2 packet, bytes as sent"}}}

#: the JSON schemas (jsonschema); for the PROTOBUF_TOPICS' two, those of log format 1
SCHEMAS = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "type": "object", "properties": {
            "timestamp": {"type": "object", "properties": {
                "sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"}}},
    "vtrack.FrameMeta": {"type": "object", "description": "vtrack/wire/frame_meta.py"},
    "vtrack.MavlinkPacket": _PACKET,
    "vtrack.Truth": {"type": "object", "description": "vtrack/vehicle/vehicle_sim.py truth()"},
    "vtrack.CompanionState": {"type": "object", "description": "vtrack/companion/core.py state()"},
    "vtrack.ClockTick": {"type": "object", "properties": {
        "step": {"type": "integer"}, "t_ns": {"type": "integer"},
        "frames": {"type": "integer"}}},
    "vtrack.Command": {"type": "object", "properties": {
        "cmd": {"type": "string"}, "args": {"type": "object"},
        "attachment": {"type": ["string", "null"], "contentEncoding": "base64"},
        "reply": {"type": "object"}}},
}

#: the channels written in protobuf (log format 2); their schemas are :mod:`vtrack.logs.pb`'s
PROTOBUF_TOPICS = frozenset({"/camera/image", "/mavlink/out", "/mavlink/in"})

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


class _PackedChunkIndexes:
    """The mcap Writer's list of chunk indexes (kept for the summary written at close),
    held as their own record bytes: ≈ 150 B a chunk instead of ≈ 1-1.8 kB of Python
    objects, so a long flight's log costs the companion ≈ 3.6 MB an hour, not ≈ 40 MB (a
    chunk every 0.15 s; ≈ 2 and 25 MB measured at 0.25 s with bench/soak.py).  The Writer only appends and iterates; each
    index comes back as the ChunkIndex it was (tested: the same file bytes)."""

    def __init__(self):
        self._data = bytearray()
        self._n = 0

    def append(self, index):
        from mcap.data_stream import RecordBuilder

        rb = RecordBuilder()
        index.write(rb)
        self._data += rb.end()
        self._n += 1

    def __len__(self):
        return self._n

    def __iter__(self):
        import io

        from mcap.data_stream import ReadDataStream
        from mcap.records import ChunkIndex

        stream = ReadDataStream(io.BytesIO(bytes(self._data)))
        for _ in range(self._n):
            stream.read1()  # opcode
            length = stream.read8()
            start = stream.count
            yield ChunkIndex.read(stream)
            if stream.count != start + length:
                raise ValueError("chunk index record: length mismatch")


def _pack_chunk_indexes(writer) -> bool:
    """Swap the Writer's chunk-index list for :class:`_PackedChunkIndexes` (mcap 1.x keeps
    it as ``Writer.__chunk_indices``); False, and nothing changed, if this mcap has none."""
    name = "_Writer__chunk_indices"
    if not isinstance(getattr(writer, name, None), list) or getattr(writer, name):
        return False
    setattr(writer, name, _PackedChunkIndexes())
    return True


class FlightRecorder:
    """Writes one run's ``flight.mcap`` and ``flight.tlog``; :meth:`close` finishes both
    (the MCAP summary and index are written then; a closed log is complete).

    ``chunk_period_s`` bounds the sim time in the open chunk (None: chunks closed by size
    only, as before the time bound; for the bench)."""

    def __init__(self, folder, epoch_unix: float | None = None, metadata: dict | None = None,
                 chunk_period_s: float | None = CHUNK_PERIOD_S, chunk_bytes: int = CHUNK_BYTES,
                 log_format: int = LOG_FORMAT, threaded: bool = False):
        from mcap.writer import CompressionType, Writer

        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.epoch = time.time() if epoch_unix is None else float(epoch_unix)
        self._mcap_f = open(self.folder / "flight.mcap", "wb")
        self._tlog = open(self.folder / "flight.tlog", "wb")
        # the tlog's records since the last chunk, written with it (one write a chunk, not
        # one a packet: the same file, flushed at the same moments)
        self._tlog_buf = bytearray()
        # zstd chunks: 40 % smaller than uncompressed for +0.1 s per minute of flight
        # chunks are closed here (_close_chunk), never by the Writer's own size test
        self.w = Writer(self._mcap_f, compression=CompressionType.ZSTD, chunk_size=1 << 62)
        self.packed_index = _pack_chunk_indexes(self.w)
        self._period_ns = None if chunk_period_s is None else int(round(chunk_period_s * 1e9))
        self._chunk_max = int(chunk_bytes)
        self._open_bytes = 0         # uncompressed bytes of messages in the open chunk
        self._open_n = 0             # messages in the open chunk
        self._disk_t_ns = None       # newest log time on disk (or of the first message)
        self._open_t_ns = None       # newest log time in the open chunk
        self.chunks = 0              # chunks closed
        self.w.start(profile="", library="vtrack")
        if log_format not in (1, 2):
            raise ValueError(f"log_format {log_format!r}: 1 or 2")
        self.log_format = int(log_format)
        self._pb = PROTOBUF_TOPICS if log_format == 2 else frozenset()
        pb_names = {TOPICS[t] for t in self._pb}
        schema_ids = {name: (self.w.register_schema(name, "protobuf", pb.schema_data(name))
                             if name in pb_names else
                             self.w.register_schema(name, "jsonschema", json.dumps(s).encode()))
                      for name, s in SCHEMAS.items()}
        self.ch = {topic: self.w.register_channel(
                       topic, "protobuf" if topic in self._pb else "json", schema_ids[schema])
                   for topic, schema in TOPICS.items()}
        self.w.add_metadata("vtrack", {k: str(v) for k, v in (metadata or {}).items()})
        self._mcap_f.flush()  # magic, header and metadata on disk before any message
        self.counts = {t: 0 for t in TOPICS}
        self.seq = 0
        self.closed = False
        self.busy_s = 0.0  # wall time spent in the recorder
        self.error: str | None = None  # why the writer thread stopped writing, if it did
        # threaded: the calls below only queue their message (in call order) and a writer
        # thread does the work; the caller writes the queue itself (in order) once it spans
        # more than QUEUE_S of sim time, so a SIGKILL still loses ≤ QUEUE_S + the open
        # chunk's CHUNK_PERIOD_S (≤ 0.5 s); drain() and close() write all of it
        self.threaded = bool(threaded)
        self._q: collections.deque = collections.deque()  # (t_s, fn, args)
        self._wlock = threading.Lock()  # held while writing: the order is the queue's
        self._cv = threading.Condition()
        self._stopping = False
        self._woken = False  # the writer has been notified of a batch and not yet woken
        self._thread = None
        if self.threaded:
            self._thread = threading.Thread(target=self._writer, name="recorder", daemon=True)
            self._thread.start()

    # ----------------------------------------------------------------- threading
    def _submit(self, t_s: float, fn, *args):
        if not self.threaded:
            t0 = time.perf_counter()
            fn(*args)
            self.busy_s += time.perf_counter() - t0
            return
        q = self._q
        q.append((t_s, fn, args))
        try:
            oldest = q[0][0]
        except IndexError:  # the writer has taken everything meanwhile
            return
        if t_s - oldest >= WAKE_S and not self._woken:
            self._woken = True
            with self._cv:
                self._cv.notify()
        if t_s - oldest > QUEUE_S:  # the writer fell behind: help, in order
            self._write_queued(until_s=t_s - QUEUE_S / 2)

    def _write_queued(self, until_s: float | None = None):
        """Write queued messages in order (all, or while the oldest is before ``until_s``)."""
        with self._wlock:
            t0 = time.perf_counter()
            q = self._q
            while q and (until_s is None or q[0][0] < until_s):
                _, fn, args = q.popleft()
                if self.error is None:
                    try:
                        fn(*args)
                    except Exception as e:  # a full disk: say so once, keep flying
                        self.error = f"{type(e).__name__}: {e}"
            self.busy_s += time.perf_counter() - t0

    def _writer(self):
        while True:
            with self._cv:
                if not self._woken and not self._stopping:
                    self._cv.wait(WAKE_WALL_S)  # woken by a batch, or writes what is there
                self._woken = False
                if not self._q and self._stopping:
                    return
            if self._q:
                self._write_queued()

    def drain(self):
        """Everything queued written (to the open chunk); counts are exact after this."""
        if self.threaded:
            self._write_queued()

    @staticmethod
    def _time(t_s) -> float:
        t = float(t_s)  # numpy scalars too
        if not (math.isfinite(t) and t < _MAX_T_S):
            # before the writer: a time mcap cannot store (a stranger's truth sample's
            # "t": 1e308) would leave its chunk half-written and the log unclosable
            raise ValueError(f"log time {t_s!r} s out of range")
        return t

    def _put(self, topic: str, t_s: float, obj, may_close: bool = True):
        data = obj if isinstance(obj, bytes) else json.dumps(obj, separators=(",", ":")).encode()
        ns = max(0, int(round(t_s * 1e9)))
        if self._disk_t_ns is None:
            self._disk_t_ns = ns
        elif (self._open_n and self._period_ns is not None
              and ns - self._disk_t_ns > self._period_ns):
            self._close_chunk()  # this message would take the open chunk past the bound
        self.w.add_message(self.ch[topic], log_time=ns, data=data, publish_time=ns,
                           sequence=self.seq)
        self.seq += 1
        self.counts[topic] += 1
        self._open_n += 1
        self._open_bytes += len(data) + _MESSAGE_RECORD
        self._open_t_ns = ns if self._open_t_ns is None else max(self._open_t_ns, ns)
        if may_close and self._open_bytes >= self._chunk_max:
            self._close_chunk()

    @property
    def messages_on_disk(self) -> int:
        """Messages in closed chunks: what a reader recovers if the process dies now."""
        return self.seq - self._open_n

    def _close_chunk(self):
        """Compress, write and flush the open chunk (and the tlog) to the OS."""
        self.w.flush()  # mcap: finish the chunk, write it and its indexes, flush the file
        self._write_tlog()
        self._tlog.flush()
        self._disk_t_ns = max(self._disk_t_ns, self._open_t_ns)
        self._open_n = self._open_bytes = 0
        self._open_t_ns = None
        self.chunks += 1

    # ----------------------------------------------------------------- streams
    def mavlink(self, direction: str, t_s: float, data: bytes):
        """A raw MAVLink packet; ``direction`` "out" (from the vehicle) or "in"."""
        if not self.closed:
            self._submit(self._time(t_s), self._mavlink, direction, t_s, bytes(data))

    def mavlink_many(self, direction: str, t_s: float, packets):
        """:meth:`mavlink` for each of ``packets`` (one time): one queued job for all of
        them (a tick's telemetry, a control period's setpoints), the same bytes written."""
        if not self.closed and packets:
            self._submit(self._time(t_s), self._mavlink_many, direction, t_s,
                         [bytes(p) for p in packets])

    def _mavlink_many(self, direction: str, t_s: float, packets):
        """:meth:`_mavlink` of each packet, the time's tlog stamp packed once."""
        topic = "/mavlink/" + direction
        stamp = _TLOG_STAMP.pack(int(round((self.epoch + t_s) * 1e6)))
        put, buf, protobuf = self._put, self._tlog_buf, topic in self._pb
        for data in packets:
            msgid, sysid, compid = packet_header(data)
            put(topic, t_s, pb.encode_packet(msgid, sysid, compid, data) if protobuf else
                {"msgid": msgid, "sysid": sysid, "compid": compid,
                 "data": base64.b64encode(data).decode()})
            buf += stamp
            buf += data

    def _mavlink(self, direction: str, t_s: float, data: bytes):
        self._mavlink_many(direction, t_s, (data,))

    def _write_tlog(self):
        if self._tlog_buf:
            self._tlog.write(self._tlog_buf)
            self._tlog_buf.clear()  # (in place: _mavlink_many holds it across a chunk)

    def frame(self, t_s: float, jpeg: bytes, meta_json: bytes):
        if not self.closed:
            self._submit(self._time(t_s), self._frame, t_s, bytes(jpeg), bytes(meta_json))

    def _frame(self, t_s: float, jpeg: bytes, meta_json: bytes):
        if "/camera/image" in self._pb:
            img = pb.encode_image(t_s, jpeg)
        else:
            sec = int(t_s)
            img = {"timestamp": {"sec": sec, "nsec": int(round((t_s - sec) * 1e9))},
                   "frame_id": "camera", "format": "jpeg",
                   "data": base64.b64encode(jpeg).decode()}
        # an image and its metadata always land in the same chunk
        self._put("/camera/image", t_s, img, may_close=False)
        self._put("/camera/meta", t_s, meta_json)

    def json(self, topic: str, t_s: float, obj):
        """Truth, companion state, clock ticks, commands: JSON objects (or their bytes;
        an object is serialised here, so the caller may change it afterwards)."""
        if not self.closed:
            if topic not in self.ch:
                raise KeyError(f"no channel {topic!r}")
            data = bytes(obj) if isinstance(obj, (bytes, bytearray, memoryview)) else \
                json.dumps(obj, separators=(",", ":")).encode()
            self._submit(self._time(t_s), self._put, topic, t_s, data)

    def close(self):
        if self.closed:
            return
        self.closed = True
        if self._thread is not None:
            with self._cv:
                self._stopping = True
                self._cv.notify()
            self._thread.join()
        self._write_queued()
        try:
            if self._open_n:
                self.chunks += 1
            self.w.finish()
        finally:
            try:
                self._write_tlog()
            finally:
                self._mcap_f.close()
                self._tlog.close()
