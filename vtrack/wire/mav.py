"""MAVLink 2 encoding and decoding with pymavlink (the ``common`` dialect).

pymavlink speaks MAVLink 1 unless ``MAVLINK20=1`` is set before it is imported; this
module sets it, so import MAVLink through here.

``Codec(sysid, compid)`` packs messages as one component (its own sequence numbers) and
``Parser`` turns arbitrary bytes into messages, counting what it had to drop: bad CRCs,
unknown message ids, garbage between frames.  Neither raises on bad input.

Both take pymavlink's own pieces on their hot paths (issue 12: ~700 packets a simulated
second each way in a lockstep flight).  ``Codec.pack`` runs the message's generated
``pack`` (pymavlink's field order and ``struct`` packing of the payload), but frames the
payload with one precompiled header ``struct`` and pymavlink's CRC function (``fastcrc``'s
MCRF4XX, the one pymavlink's ``x25crc`` calls) instead of ``MAVLink_message._pack``'s
header object, bytearrays and CRC object: the same bytes (tests/test_fast_paths.py), ~3x
less CPU a packet.  Signed or MAVLink 1 packing, or no ``fastcrc``, goes through
pymavlink's ``_pack`` unchanged.  ``Parser.feed`` of a datagram that is a run of whole
MAVLink 2 frames hands each frame to pymavlink's ``MAVLink.decode`` (CRC, signature,
payload) without the byte-by-byte ``parse_char`` state machine; anything else (garbage,
a cut frame, MAVLink 1) still goes through ``parse_buffer``, counted as before.
:func:`fields_unsigned` reads one whole unsigned frame of a known message straight into
its struct's values (CRC checked, no message object): the companion's ODOMETRY and
gimbal status, one each a control period (issue 12, turn 12).
"""

from __future__ import annotations

import os
import re
import struct

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["mavlink", "Codec", "Parser", "PX4", "split_packets", "packet_header", "decode_unsigned",
           "fields_unsigned",
           "SigningError", "load_signing_key", "set_signing", "signing_key",
           "UNSIGNED_ALLOWED"]

# MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html), as PX4 does it:
# with a key set, unsigned messages are refused on every link except these.
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS,
                              mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink.MAVLINK_MSG_ID_COLLISION})
_SIGNING: dict = {"key": None}


class SigningError(ValueError):
    pass


def load_signing_key(path) -> bytes:
    """A 32-byte signing key from a file holding the raw 32 bytes or 64 hex characters."""
    from pathlib import Path

    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise SigningError(f"--signing-key {path}: cannot read it ({e.strerror})") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    raise SigningError(f"--signing-key {path}: not a key (32 raw bytes or 64 hex characters)")


def set_signing(key: bytes | None) -> None:
    """Sign everything this process packs from now on and refuse unsigned input (but
    :data:`UNSIGNED_ALLOWED`) in every :class:`Parser` created after this call."""
    if key is not None and len(key) != 32:
        raise SigningError("a MAVLink signing key has 32 bytes")
    _SIGNING["key"] = key


def signing_key() -> bytes | None:
    return _SIGNING["key"]


def _now_10us() -> int:
    import time

    return int((time.time() - 1420070400) * 100000)  # 10 µs since 2015-01-01, as the spec


class Codec:
    """Packs messages as (sysid, compid)."""

    def __init__(self, sysid: int, compid: int):
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        key = _SIGNING["key"]
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = _now_10us()

    def pack(self, msg) -> bytes:
        mav = self.mav
        if _MCRF4XX is None or mav.signing.sign_outgoing:
            return msg.pack(mav)  # pymavlink's framing (signing, or no fastcrc)
        # the message's generated pack() builds the payload and hands it to self._pack: an
        # instance attribute shadows the class's method for this one call and returns it
        msg._pack = _payload_of
        try:
            crc_extra, payload = msg.pack(mav)
        finally:
            del msg._pack
        return _frame_v2(msg, mav, crc_extra, payload)


_HEADER_V2 = struct.Struct("<BBBBBBBHB")  # MAVLink_header.pack's layout for MAVLink 2
_CRC = struct.Struct("<H")
_MCRF4XX = getattr(mavlink, "mcrf4xx", None)  # fastcrc's, as pymavlink's x25crc uses


def _payload_of(mav, crc_extra: int, payload: bytes, force_mavlink1: bool = False):
    return crc_extra, payload


def _frame_v2(msg, mav, crc_extra: int, payload: bytes) -> bytes:
    """``MAVLink_message._pack`` for an unsigned MAVLink 2 packet, the same bytes: the
    payload's trailing zeros cut (at least one byte kept), header, CRC-16/MCRF4XX over
    header[1:] + payload + CRC_EXTRA.  Sets what ``_pack`` sets but ``_header`` (the
    message keeps the header it was built with)."""
    body = payload.rstrip(b"\0") or payload[:1]
    mid = msg._header.msgId
    head = _HEADER_V2.pack(253, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                           mid & 0xFFFF, mid >> 16)
    frame = head + body
    crc = _MCRF4XX(frame[1:] + bytes((crc_extra,)), 0xFFFF)
    frame += _CRC.pack(crc)
    msg._payload, msg._crc, msg._msgbuf = body, crc, frame
    return frame


class Parser:
    """Robust MAVLink 2 parser: ``feed(bytes) -> [messages]``; never raises."""

    def __init__(self):
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.fast = True  # False: every datagram through parse_buffer (the reference)
        self.received = 0
        self.bad = 0  # frames dropped: bad CRC, bad length, garbage, truncation
        self.unknown = 0  # frames with a message id this dialect does not know (dropped:
        #                   without its CRC_EXTRA the CRC cannot be checked)
        key = _SIGNING["key"]
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.timestamp = _now_10us()
            self.mav.signing.allow_unsigned_callback = \
                lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED

    @property
    def rejected_unsigned(self) -> int:
        """Frames refused for a missing or bad signature (counted in ``bad`` too)."""
        return self.mav.signing.reject_count

    def feed(self, data: bytes) -> list:
        """Parse one datagram (a zenoh sample or a UDP packet): whole frames only, so the
        parse state starts fresh and garbage in one sample cannot eat the next."""
        data = bytes(data)
        if self.fast:
            frames = _whole_v2_frames(data)
            if frames is None:  # garbage, truncation, MAVLink 1: bounded resync
                frames, bad = _resync_frames(data)
                self.bad += bad
            return self._decode_frames(frames)
        out = []
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        try:
            msgs = self.mav.parse_buffer(bytes(data)) or []
        except Exception:  # pymavlink raises on some malformed input despite robust mode
            self.bad += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return out
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.bad += 1
            elif t.startswith("UNKNOWN_"):
                self.unknown += 1
            else:
                self.received += 1
                out.append(m)
        if len(self.mav.buf) - self.mav.buf_index > 0:
            self.bad += 1  # a truncated frame at the end of the datagram
        return out


    def _decode_frames(self, frames) -> list:
        """Whole MAVLink 2 frames (:func:`_whole_v2_frames`), each decoded as pymavlink's
        ``decode`` does (:func:`decode_unsigned` when it can, else ``decode`` itself); the
        counts as ``parse_buffer``'s robust mode gives them."""
        out = []
        mav = self.mav
        fast = mav.signing.secret_key is None
        for f in frames:
            try:
                m = decode_unsigned(f) if fast and f[0] == 0xFD and not f[2] else None
                if m is None:
                    m = mav.decode(bytearray(f))
            except Exception:  # MAVError: bad CRC, refused signature, bad payload
                self.bad += 1
                continue
            if m.get_type().startswith("UNKNOWN_"):
                self.unknown += 1
            else:
                self.received += 1
                out.append(m)
        return out


class _Plan:
    """How pymavlink's ``decode`` turns one message type's unpacked payload into its
    constructor's arguments, worked out once: the struct tuple's index and length of
    each field in declaration order, and which fields are strings."""

    __slots__ = ("cls", "crc_extra", "size", "unpack", "fields", "strings")

    def __init__(self, cls):
        self.cls, self.crc_extra = cls, cls.crc_extra
        self.size, self.unpack = cls.unpacker.size, cls.unpacker.unpack
        lens = cls.lengths
        zero = self.unpack(bytes(self.size))
        self.fields = []
        for order in cls.orders:
            tip, n = sum(lens[:order]), lens[order]
            # as decode: an array field is a list unless struct gave one bytes object
            self.fields.append((tip, 0 if n == 1 or isinstance(zero[tip], bytes) else n))
        self.strings = [i for i, (tip, n) in enumerate(self.fields)
                        if n == 0 and isinstance(zero[tip], bytes)]


_PLANS: dict = {}
_HEADER_UNPACK = struct.Struct("<cBBBBBBHB").unpack  # pymavlink's mav20_unpacker


def decode_unsigned(frame: bytes):
    """pymavlink's ``MAVLink.decode`` of one whole, unsigned MAVLink 2 frame of a known
    message, on a plan made once per message type (:class:`_Plan`): the same message
    object, fields and attributes (tests/test_fast_paths.py compares every message of
    the dialect).  None when it is not that case (the caller uses ``decode``);
    ``MAVError`` on a bad CRC, as ``decode``."""
    if _MCRF4XX is None:
        return None
    magic, mlen, incompat, compat, seq, sysid, compid, lo, hi = _HEADER_UNPACK(frame[:10])
    msgid = lo | hi << 16
    plan = _PLANS.get(msgid)
    if plan is None:
        cls = mavlink.mavlink_map.get(msgid)
        if cls is None:
            return None
        plan = _PLANS[msgid] = _Plan(cls)
    crc = frame[-2] | frame[-1] << 8
    if _MCRF4XX(frame[1:-2] + bytes((plan.crc_extra,)), 0xFFFF) != crc and \
            not mavlink.MAVLINK_IGNORE_CRC:
        raise mavlink.MAVError("invalid MAVLink CRC in msgID %u 0x%04x" % (msgid, crc))
    body = frame[10:-2]
    if len(body) < plan.size:
        body += bytes(plan.size - len(body))
    t = plan.unpack(body[:plan.size])
    args = [t[tip] if n == 0 else list(t[tip:tip + n]) for tip, n in plan.fields]
    for i in plan.strings:
        args[i] = args[i].rstrip(b"\x00")
    try:
        m = plan.cls(*args)
    except Exception as e:
        raise mavlink.MAVError(f"Unable to instantiate MAVLink message of type {plan.cls}: "
                               f"{e}") from None
    m._signed = False
    msgbuf = bytearray(frame)
    m._msgbuf = msgbuf
    m._payload = msgbuf[6:-2]  # sic: decode's slice
    m._crc = crc
    m._header = mavlink.MAVLink_header(msgid, incompat, compat, mlen, seq, sysid, compid)
    return m


def fields_unsigned(frame: bytes, cls):
    """The payload of one whole, unsigned MAVLink 2 frame of message class ``cls`` as
    ``cls.unpacker`` unpacks it (the wire order, arrays flat: what :func:`decode_unsigned`
    hands the constructor, the same floats), without making the message object: the
    companion's two 250 Hz messages (issue 12, turn 12).  None when it is not that case
    (signed, MAVLink 1, not one whole frame, another message, no ``fastcrc``: the
    caller parses as before);
    ``MAVError`` on a bad CRC, as :func:`decode_unsigned`."""
    if _MCRF4XX is None or len(frame) < 12 or frame[0] != 0xFD or frame[2] or \
            len(frame) != 12 + frame[1]:  # (a whole frame, unsigned: nothing else)
        return None
    if (frame[7] | frame[8] << 8 | frame[9] << 16) != cls.id:
        return None
    crc = frame[-2] | frame[-1] << 8
    if _MCRF4XX(frame[1:-2] + bytes((cls.crc_extra,)), 0xFFFF) != crc and \
            not mavlink.MAVLINK_IGNORE_CRC:
        raise mavlink.MAVError("invalid MAVLink CRC in msgID %u 0x%04x" % (cls.id, crc))
    size = cls.unpacker.size
    body = frame[10:-2]
    if len(body) < size:
        body += bytes(size - len(body))
    return cls.unpacker.unpack(body[:size])


def _whole_v2_frames(data: bytes):
    """``data`` cut into MAVLink 2 frames by their length fields, if it is exactly a run
    of them with valid incompat flags (only 'signed' defined); else None (then the
    byte-by-byte parser deals with it)."""
    out, i, n = [], 0, len(data)
    while i < n:
        if data[i] != 0xFD or i + 3 > n:
            return None
        flags = data[i + 2]
        if flags & ~0x01:
            return None
        size = 12 + data[i + 1] + (13 if flags else 0)
        if i + size > n:
            return None
        out.append(data[i:i + size] if i or size != n else data)
        i += size
    return out if out else None


_MAGIC = re.compile(rb"[\xfd\xfe]")


def _resync_frames(data: bytes) -> tuple[list, int]:
    """``data`` that is not a clean run of MAVLink 2 frames, cut into candidate frames
    (MAVLink 2 or 1, by their length fields) and a count of what is not one, as
    pymavlink's robust ``parse_buffer`` counts it: a run of bytes before a start byte is
    one bad, a frame cut short at the end is one bad (a candidate that fails its CRC is
    the decoder's bad).  The start bytes are found by a regex, not byte by byte in
    Python: 64 kB of random bytes cost pymavlink ≈ 0.1 s, a fuzz flood of them stalled a
    companion for 21 s (bench/zenoh_fuzz.py); here ≈ 1 ms."""
    frames, bad, i, n = [], 0, 0, len(data)
    while i < n:
        b = data[i]
        if b == 0xFD:
            if i + 3 > n:
                return frames, bad + 1
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif b == 0xFE:
            if i + 2 > n:
                return frames, bad + 1
            size = 8 + data[i + 1]
        else:
            m = _MAGIC.search(data, i)
            bad += 1
            if m is None:
                return frames, bad
            i = m.start()
            continue
        if i + size > n:
            return frames, bad + 1
        frames.append(data[i:i + size])
        i += size
    return frames, bad


class PX4:
    """PX4's custom_mode layout: main mode in bits 16-23, sub mode in bits 24-31."""

    MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, \
        MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
    AUTO_READY, AUTO_TAKEOFF, AUTO_LOITER, AUTO_MISSION, AUTO_RTL, AUTO_LAND = 1, 2, 3, 4, 5, 6

    @staticmethod
    def custom_mode(main: int, sub: int = 0) -> int:
        return (main << 16) | (sub << 24)

    @staticmethod
    def decode(custom_mode: int):
        return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def packet_header(data: bytes):
    """(msgid, sysid, compid) of a MAVLink 2 (or 1) packet from its header alone, without a
    parse or a CRC check; (-1, 0, 0) if ``data`` does not start like one."""
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | data[8] << 8 | data[9] << 16, data[5], data[6]
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5], data[3], data[4]
    return -1, 0, 0


def split_packets(data: bytes) -> list[bytes]:
    """Cut a datagram holding whole MAVLink frames into one bytes object per frame, by the
    length fields alone (no CRC check: that is the parser's).  Whatever does not start a
    frame, or is cut short, comes back as one last chunk, for the parser to reject."""
    out, i, n = [], 0, len(data)
    while i < n:
        b = data[i]
        if b == 0xFD and i + 3 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif b == 0xFE and i + 2 <= n:
            size = 8 + data[i + 1]
        else:
            size = 0
        if size == 0 or i + size > n:
            out.append(bytes(data[i:]))
            break
        out.append(bytes(data[i:i + size]))
        i += size
    return out


def add_signing_argument(ap) -> None:
    """``--signing-key FILE`` on a command line (every vtrack process takes it)."""
    ap.add_argument("--signing-key", metavar="FILE",
                    help="MAVLink 2 signing: sign what this process sends and refuse unsigned "
                         "input but HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION (a file "
                         "of 32 raw bytes or 64 hex characters)")


def apply_signing_argument(path) -> str | None:
    """Turn signing on from ``--signing-key``; the error line, or None."""
    if not path:
        return None
    try:
        set_signing(load_signing_key(path))
    except SigningError as e:
        return str(e)
    return None
