"""Read a ``flight.mcap`` written by :class:`vtrack.logs.recorder.FlightRecorder`.

``messages(path)`` yields ``(topic, log_time_s, obj)`` in the order they were written
(the companion's consumption order), ``obj`` being the decoded message as a dict, with the
raw bytes of MAVLink packets and images under the key ``raw``: protobuf channels (log
format 2: ``/camera/image`` as ``foxglove.CompressedImage``, ``/mavlink/*`` as
``vtrack.MavlinkPacket``, decoded from the schema in the file with ``mcap_protobuf``) and
JSON ones (every channel of log format 1, where those bytes were base64) alike.
``load(path)`` collects the lot per topic, ``metadata(path)`` gives the ``vtrack``
metadata record and ``scan(path)`` says what a file holds and what it lost
(a :class:`LogStatus`) without decoding any message.

**Unfinished logs.**  The file is read front to back with mcap's
:class:`~mcap.stream_reader.StreamReader` (zstd chunks decompressed and CRC-checked here),
so a log whose recorder was killed before :meth:`FlightRecorder.close` wrote the summary
and footer reads as far as it goes: every complete chunk is returned, the partial record
at the end (a chunk cut mid-write) is dropped, and one :class:`RecoveredLogWarning` says
so when the stream ends, e.g. ::

    runs/x/flight.mcap: no footer (recorder killed?); recovered 41230 messages in 31 chunks
    up to t = 13.402 s; the last partial chunk (212992 of 640411 bytes) was dropped

What the recorder still held in memory (its open chunk: at most
:data:`vtrack.logs.recorder.CHUNK_PERIOD_S` of sim time) was never on disk.  A file that
is not MCAP, or whose records are damaged (not merely cut short: a bad CRC, an unknown
record inside the file, undecodable JSON), raises :class:`LogReadError`, whose message
names the file.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["messages", "load", "metadata", "scan", "LogStatus", "LogReadError",
           "RecoveredLogWarning"]

MAGIC = b"\x89MCAP0\r\n"


class LogReadError(Exception):
    """A log that cannot be read: missing, not MCAP, or damaged (the message names the
    file and, for damage, the byte offset and how many messages came before it)."""


@dataclass
class LogStatus:
    """What a read found: ``complete`` (footer read) or how the file ends."""

    path: str
    size_bytes: int = 0
    messages: int = 0                     # messages in complete records (all topics)
    chunks: int = 0                       # complete chunks
    t_first_s: float | None = None
    t_last_s: float | None = None         # the latest log time recovered
    complete: bool = False                # the footer was read
    data_end: bool = False                # the DataEnd record was read (all data present)
    read_bytes: int = 0                   # end of the last complete record
    partial: str | None = None            # the record cut short at the end ("chunk", ...)
    partial_bytes: int = 0                # of it, bytes on disk
    partial_length: int = 0               # of it, bytes it should have had
    zero_tail: bool = False               # the file ends in zero bytes (a machine crash)
    counts: dict = field(default_factory=dict)  # messages per topic

    @property
    def dropped_bytes(self) -> int:
        return 0 if self.complete else max(0, self.size_bytes - self.read_bytes)

    def summary(self) -> str:
        """One line: what was recovered and what was lost ("" for a complete file)."""
        if self.complete:
            return ""
        name = self.path
        upto = ("" if self.t_last_s is None else f" up to t = {self.t_last_s:.3f} s")
        s = (f"{name}: no footer (recorder killed?); recovered {self.messages} messages in "
             f"{self.chunks} chunks{upto}; ")
        if self.data_end:
            return s + "all data records are there (it died writing the summary)"
        if self.partial:
            s += (f"the last partial {self.partial} ({self.partial_bytes} of "
                  f"{self.partial_length} bytes) was dropped")
        elif self.zero_tail:
            s += f"a zero-filled tail of {self.dropped_bytes} bytes was dropped"
        else:
            s += "the file ends between records (nothing partial on disk)"
        return s + "; what the recorder had not yet written is lost"


class RecoveredLogWarning(UserWarning):
    """An unfinished log was read as far as it goes; ``.status`` is its :class:`LogStatus`."""

    def __init__(self, status: LogStatus):
        super().__init__(status.summary())
        self.status = status


def _open(path) -> tuple:
    p = Path(path)
    try:
        f = open(p, "rb")
    except IsADirectoryError:
        raise LogReadError(f"{p}: a folder, not an MCAP file") from None
    except OSError as e:
        raise LogReadError(f"{p}: cannot open ({e.strerror or e})") from None
    head = f.read(len(MAGIC))
    if head != MAGIC:
        f.close()
        if not head:
            raise LogReadError(f"{p}: empty (the recorder wrote nothing to it)")
        raise LogReadError(f"{p}: not an MCAP file (it does not start with the MCAP magic)")
    f.seek(0)
    return p, f


def _is_zeros(f, start: int) -> bool:
    f.seek(start)
    while block := f.read(1 << 20):
        if block.count(0) != len(block):
            return False
    return True


def _tail(p: Path, f, st: LogStatus, err: Exception):
    """The stream stopped at ``st.read_bytes`` with ``err``: a file cut short (record
    recorded in ``st``) or damage (LogReadError)."""
    from mcap.opcode import Opcode

    f.seek(st.read_bytes)
    hdr = f.read(9)
    if len(hdr) < 9:  # at EOF, or a record header cut short
        if hdr:
            st.partial, st.partial_bytes, st.partial_length = "record header", len(hdr), 9
        return
    op, length = struct.unpack("<BQ", hdr)
    known = {o.value: o.name.lower().replace("_", " ") for o in Opcode}
    if op in known and st.read_bytes + 9 + length > st.size_bytes:
        st.partial, st.partial_length = known[op], 9 + length
        st.partial_bytes = st.size_bytes - st.read_bytes
        return
    if _is_zeros(f, st.read_bytes):
        st.zero_tail = True
        return
    raise LogReadError(f"{p}: damaged MCAP record at byte {st.read_bytes} "
                       f"({type(err).__name__}: {err}); {st.messages} messages before it "
                       "are readable") from None


def _walk(path, st: LogStatus | None = None, chunks: bool = True):
    """The records of a file in write order (chunks broken up unless ``chunks`` is
    False), filling ``st``; ends quietly at a cut-short end, raises LogReadError on
    anything else."""
    from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    p, f = _open(path)
    st = st if st is not None else LogStatus(str(p))
    with f:
        st.size_bytes = os.fstat(f.fileno()).st_size
        topic_of = {}
        it = StreamReader(f, emit_chunks=True).records
        first = True
        while True:
            try:
                r = next(it)
            except StopIteration:
                break
            except Exception as e:  # mcap's EndOfFile, struct.error, ...: see what is there
                if first:
                    raise LogReadError(f"{p}: not a readable MCAP file "
                                       f"({type(e).__name__}: {e})") from None
                _tail(p, f, st, e)
                return
            start, st.read_bytes = st.read_bytes, f.tell()
            if first:
                first = False
                if not isinstance(r, Header):
                    raise LogReadError(f"{p}: not a readable MCAP file (its first record "
                                       f"is a {type(r).__name__}, not a Header)")
            if isinstance(r, Chunk):
                try:
                    inner = breakup_chunk(r, validate_crc=True)
                except Exception as e:  # a complete chunk that does not decode: damage,
                    if r.data[-16:] == bytes(16) and _is_zeros(f, st.read_bytes):
                        st.read_bytes, st.zero_tail = start, True  # or a torn last write
                        return
                    raise LogReadError(f"{p}: damaged chunk at byte {start} "
                                       f"({type(e).__name__}: {e}); {st.messages} messages "
                                       "before it are readable") from None
                st.chunks += 1
                if not chunks:
                    yield r
                    continue
            else:
                inner = (r,)
            for x in inner:
                if isinstance(x, Channel):
                    topic_of[x.id] = x.topic
                elif isinstance(x, Message):
                    st.messages += 1
                    t = x.log_time * 1e-9
                    st.t_first_s = t if st.t_first_s is None else min(st.t_first_s, t)
                    st.t_last_s = t if st.t_last_s is None else max(st.t_last_s, t)
                    topic = topic_of.get(x.channel_id, f"#{x.channel_id}")
                    st.counts[topic] = st.counts.get(topic, 0) + 1
                    yield topic, x
                    continue
                elif isinstance(x, DataEnd):
                    st.data_end = True
                elif isinstance(x, Footer):
                    st.complete = True
                yield x


def scan(path) -> LogStatus:
    """Read the whole file without decoding messages: what it holds, whether it is
    complete and, if not, what was dropped (no warning; ``.summary()`` is its text)."""
    st = LogStatus(str(path))
    for _ in _walk(path, st):
        pass
    return st


def _pb_obj(m) -> dict:
    """A decoded protobuf message as the dict the JSON layout gave: fields by name, a
    google.protobuf.Timestamp as {sec, nsec}, the bytes field ``data`` under ``raw``."""
    out = {}
    for f in m.DESCRIPTOR.fields:
        v = getattr(m, f.name)
        if f.message_type is not None:
            if f.message_type.full_name == "google.protobuf.Timestamp":
                v = {"sec": v.seconds, "nsec": v.nanos}
            else:
                v = _pb_obj(v)
        out["raw" if f.name == "data" and isinstance(v, bytes) else f.name] = v
    return out


def _json_decoder(topic: str):
    """Log format 1 (and the JSON channels of 2): bytes base64 in ``data``/``attachment``."""
    if topic.startswith("/mavlink/") or topic == "/camera/image":
        def dec(data):
            obj = json.loads(data)
            obj["raw"] = base64.b64decode(obj["data"])
            return obj
    elif topic == "/companion/command":
        def dec(data):
            obj = json.loads(data)
            if obj.get("attachment"):
                obj["raw"] = base64.b64decode(obj["attachment"])
            return obj
    else:
        dec = json.loads
    return dec


def _decoder(path, channel, schema, factory):
    if channel.message_encoding == "json":
        return _json_decoder(channel.topic)
    if channel.message_encoding == "protobuf":
        if schema is None or schema.encoding != "protobuf":
            raise LogReadError(f"{path}: channel {channel.topic} is protobuf without a "
                               "protobuf schema")
        try:
            pb = factory.decoder_for("protobuf", schema)
        except Exception as e:  # a FileDescriptorSet that does not parse
            raise LogReadError(f"{path}: the protobuf schema {schema.name} of "
                               f"{channel.topic} does not load ({type(e).__name__}: {e})") \
                from None
        return lambda data: _pb_obj(pb(data))
    raise LogReadError(f"{path}: channel {channel.topic} has message encoding "
                       f"{channel.message_encoding!r} (json or protobuf expected)")


def messages(path, topics=None):
    """``(topic, log_time_s, obj)`` in write order; an unfinished log ends with one
    :class:`RecoveredLogWarning` once its last complete chunk has been read.

    JSON channels give the decoded object; protobuf channels (log format 2's frames and
    MAVLink) a dict of their fields.  Either way the raw bytes of a frame or packet (and a
    command's attachment) are under ``raw``."""
    from mcap.records import Channel, Schema
    from mcap_protobuf.decoder import DecoderFactory

    want = None if topics is None else set(topics)
    st = LogStatus(str(path))
    schemas, channels, decoders = {}, {}, {}
    factory = DecoderFactory()
    for r in _walk(path, st):
        if not isinstance(r, tuple):
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
                decoders.pop(r.id, None)
            continue
        topic, msg = r
        if want is not None and topic not in want:
            continue
        dec = decoders.get(msg.channel_id)
        if dec is None:
            ch = channels.get(msg.channel_id)
            if ch is None:
                raise LogReadError(f"{path}: message {msg.sequence} on an unknown channel "
                                   f"{msg.channel_id}")
            dec = decoders[msg.channel_id] = _decoder(path, ch, schemas.get(ch.schema_id),
                                                      factory)
        try:
            obj = dec(msg.data)
        except Exception as e:  # bad JSON or base64, a protobuf DecodeError, ...
            raise LogReadError(f"{path}: message {msg.sequence} on {topic} does not decode "
                               f"({type(e).__name__}: {e})") from None
        yield topic, msg.log_time * 1e-9, obj
    if not st.complete:
        warnings.warn(RecoveredLogWarning(st), stacklevel=2)


def load(path, topics=None) -> dict:
    """{topic: [(t_s, obj), ...]} in write order.

    With ``topics`` and a complete file (its summary and message indexes written at
    close), only the messages of those topics are read: each chunk that holds one is
    decompressed and its wanted records parsed at the offsets its message indexes give
    (:func:`_load_indexed`), instead of every record of every chunk (``sitl run``'s
    summary reads /truth and /companion/state, ≈ 1 % of a flight's records: the frames and
    MAVLink were ≈ 12 ms per simulated second of parsing).  The same result as the linear
    read (tested); a file without a summary (cut short) is read linearly as before."""
    if topics is not None:
        fast = _load_indexed(path, topics)
        if fast is not None:
            return fast
    out = defaultdict(list)
    for topic, t, obj in messages(path, topics):
        out[topic].append((t, obj))
    return dict(out)


def _load_indexed(path, topics) -> dict | None:
    """:func:`load` of ``topics`` through the file's summary and message indexes (mcap's
    own record readers at the indexed offsets); None when the file has no usable index
    (then the caller reads it linearly, which also reports what is wrong with it)."""
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message, MessageIndex
    from mcap.stream_reader import get_chunk_data_stream
    from mcap_protobuf.decoder import DecoderFactory

    want_topics = set(topics)
    try:
        f = open(path, "rb")
    except OSError:
        return None
    with f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no footer / summary: cut short, or not MCAP
            return None
        if summary is None or not summary.chunk_indexes:
            return None
        chans = {cid: ch for cid, ch in summary.channels.items() if ch.topic in want_topics}
        factory = DecoderFactory()
        decoders = {cid: _decoder(path, ch, summary.schemas.get(ch.schema_id), factory)
                    for cid, ch in chans.items()}
        out = defaultdict(list)
        try:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                idx = [o for cid, o in ci.message_index_offsets.items() if cid in chans]
                if not idx:
                    if chans and not ci.message_index_offsets:
                        return None  # a chunk without message indexes: read linearly
                    continue
                offsets = []
                for o in idx:
                    f.seek(o)
                    rs = ReadDataStream(f)
                    if rs.read1() != Opcode.MESSAGE_INDEX:
                        return None
                    rs.read8()
                    offsets.extend(off for _t, off in MessageIndex.read(rs).records)
                f.seek(ci.chunk_start_offset)
                rs = ReadDataStream(f)
                if rs.read1() != Opcode.CHUNK:
                    return None
                chunk = Chunk.read(ReadDataStream(io.BytesIO(rs.read(rs.read8()))))
                data_stream, n = get_chunk_data_stream(chunk, validate_crc=True)
                bio = io.BytesIO(data_stream.read(n))
                for off in sorted(offsets):  # write order within the chunk
                    bio.seek(off)
                    ms = ReadDataStream(bio)
                    if ms.read1() != Opcode.MESSAGE:
                        return None
                    msg = Message.read(ms, ms.read8())
                    topic = chans[msg.channel_id].topic
                    try:
                        obj = decoders[msg.channel_id](msg.data)
                    except Exception as e:
                        raise LogReadError(f"{path}: message {msg.sequence} on {topic} does "
                                           f"not decode ({type(e).__name__}: {e})") from None
                    out[topic].append((msg.log_time * 1e-9, obj))
        except LogReadError:
            raise
        except Exception:  # an index that does not match the data: read linearly
            return None
        return dict(out)


def metadata(path) -> dict:
    """The ``vtrack`` metadata record ({} if there is none).  The recorder writes it
    before the first chunk, so an unfinished log has it too (no warning here)."""
    from mcap.records import Metadata

    for r in _walk(path, chunks=False):
        if isinstance(r, Metadata) and r.name == "vtrack":
            return dict(r.metadata)
    return {}
