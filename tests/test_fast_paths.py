"""The MAVLink fast paths of vtrack/wire/mav.py (issue 12) give what pymavlink's own
slow paths give: the same bytes packed, the same messages decoded, the same counts.

Every message type of the dialect is packed and decoded both ways, from random field
bytes (seeded), so a field-order or array mistake in the plan shows on some message."""

from __future__ import annotations

import math
import random
import struct

import pytest

from vtrack.wire.mav import (Codec, Parser, decode_unsigned, fields_unsigned, mavlink as A,
                             set_signing)


def _same(a, b) -> bool:
    """Field values equal, NaN equal to NaN (random float bytes make NaNs)."""
    if isinstance(a, list) or isinstance(b, list):
        return isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and \
            all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return struct.pack("<d", a) == struct.pack("<d", b)
    return type(a) is type(b) and a == b


def _frame(cls, payload: bytes, seq=7, sysid=42, compid=190) -> bytes:
    """A MAVLink 2 frame of ``payload`` (pymavlink's own header and CRC objects)."""
    body = payload.rstrip(b"\0") or payload[:1]
    hdr = A.MAVLink_header(cls.id, 0, 0, len(body), seq, sysid, compid).pack()
    crc = A.x25crc(hdr[1:] + body)
    crc.accumulate(struct.pack("B", cls.crc_extra))
    return hdr + body + struct.pack("<H", crc.crc)


def _classes():
    return [A.mavlink_map[k] for k in sorted(A.mavlink_map)]


def test_decode_unsigned_matches_pymavlink_decode_on_every_message_type():
    rng = random.Random(12)
    mav = A.MAVLink(None)
    n = 0
    for cls in _classes():
        for _ in range(3):
            payload = bytes(rng.randrange(256) for _ in range(cls.unpacker.size))
            frame = _frame(cls, payload)
            ref = mav.decode(bytearray(frame))
            got = decode_unsigned(frame)
            assert type(got) is type(ref), cls.msgname
            for name in ref.get_fieldnames():
                assert _same(getattr(got, name), getattr(ref, name)), (cls.msgname, name)
            assert got.get_msgbuf() == ref.get_msgbuf()
            assert got.get_payload() == ref.get_payload()
            assert got.get_crc() == ref.get_crc()
            assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == \
                (ref.get_srcSystem(), ref.get_srcComponent(), ref.get_seq()) == (42, 190, 7)
            assert got.get_signed() is ref.get_signed() is False
            n += 1
    assert n > 600  # the whole common dialect, three payloads each


def test_decode_unsigned_rejects_a_bad_crc_as_decode_does():
    m = A.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    frame = bytearray(Codec(1, 1).pack(m))
    frame[-1] ^= 0xFF
    with pytest.raises(A.MAVError):
        A.MAVLink(None).decode(bytearray(frame))
    with pytest.raises(A.MAVError):
        decode_unsigned(bytes(frame))


def test_fields_unsigned_are_the_decoded_messages_fields():
    # the companion's ODOMETRY and gimbal status read from their fields: the values the
    # parser's message holds (in the struct's order), the trimmed payload padded back
    rng = random.Random(13)
    for cls in (A.MAVLink_odometry_message, A.MAVLink_gimbal_device_attitude_status_message,
                A.MAVLink_heartbeat_message):
        for i in range(200):
            payload = bytes(rng.randrange(256) if rng.random() < 0.7 else 0
                            for _ in range(cls.unpacker.size))
            if i % 10 == 0:  # trailing zeros: MAVLink 2 cuts them off the wire
                payload = payload[:rng.randrange(1, len(payload))].ljust(len(payload), b"\0")
            frame = _frame(cls, payload)
            ref = decode_unsigned(frame)
            f = fields_unsigned(frame, cls)
            assert _same(list(f), list(cls.unpacker.unpack(payload)))
            flat = []
            for name, n in zip(cls.ordered_fieldnames, cls.lengths):  # (both in wire order)
                v = getattr(ref, name)
                flat += list(v) if n > 1 and isinstance(v, list) else [v]
            assert _same(list(f), flat), cls.msgname
    frame = _frame(A.MAVLink_odometry_message, bytes(range(230)))
    assert fields_unsigned(frame, A.MAVLink_heartbeat_message) is None  # another message
    assert fields_unsigned(frame[:-1], A.MAVLink_odometry_message) is None  # not whole
    bad = bytearray(frame)
    bad[-1] ^= 0xFF
    with pytest.raises(A.MAVError):
        fields_unsigned(bytes(bad), A.MAVLink_odometry_message)
    signed = bytearray(frame)
    signed[2] = 1
    assert fields_unsigned(bytes(signed), A.MAVLink_odometry_message) is None


def _sample_messages():
    """The vehicle's and the companion's hot-path messages, with NumPy scalars and NaNs
    as the telemetry builds them, and a few with strings and arrays."""
    import numpy as np
    x = np.array([1.5, -2.25, -3.0])
    return [
        A.MAVLink_odometry_message(123456, 1, 12, *x, [1.0, 0.0, 0.0, 0.0], *x, *x,
                                   [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20, 0, 1,
                                   100),
        A.MAVLink_gimbal_device_attitude_status_message(0, 0, 17, 12, [1, 0, 0, 0], 0.1,
                                                        -0.2, 0.3, 0, math.nan, math.nan, 0),
        A.MAVLink_set_attitude_target_message(10, 1, 1, 128, [1.0, 0, 0, 0], 0.1, 0.2, 0.3,
                                              0.29),
        A.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),  # ends in zeros: trimmed
        A.MAVLink_statustext_message(6, b"Takeoff detected", 0, 0),
        A.MAVLink_command_long_message(1, 1, 511, 0, 331, 4000, 0, 0, 0, 0, 0),
        A.MAVLink_system_time_message(0, 0),  # all zeros: one payload byte kept
        A.MAVLink_autopilot_version_message(0xFFFF, 1, 0, 0, 0, b"vtrack\0\0", b"\0" * 8,
                                            b"\0" * 8, 0x26AC, 0x11, 1001, [0] * 18),
    ]


def test_codec_pack_gives_pymavlink_bytes():
    c = Codec(3, 1)
    ref = A.MAVLink(None, srcSystem=3, srcComponent=1)
    for make in (_sample_messages, _sample_messages):  # twice: a message packed again
        for a, b in zip(make(), make()):
            got = c.pack(a)
            assert got == b.pack(ref), a.get_type()
            assert c.pack(a) == got  # packing again: the same bytes
            assert a.get_msgbuf() == got
            assert "_pack" not in vars(a)  # nothing left on the message (no cycle to collect)
    # and pymavlink decodes them
    p = Parser()
    msgs = p.feed(b"".join(c.pack(m) for m in _sample_messages()))
    assert [m.get_type() for m in msgs] == [m.get_type() for m in _sample_messages()]
    assert (p.received, p.bad, p.unknown) == (len(msgs), 0, 0)


def test_signed_codec_and_parser_still_sign_and_check():
    key = bytes(range(32))
    set_signing(key)
    try:
        c, p = Codec(1, 1), Parser()
        pkt = c.pack(A.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        assert pkt[2] & 0x01 and len(pkt) == 12 + pkt[1] + 13  # signed
        pkt2 = c.pack(A.MAVLink_set_attitude_target_message(10, 1, 1, 128, [1.0, 0, 0, 0],
                                                            0.1, 0.2, 0.3, 0.29))
        assert [m.get_type() for m in p.feed(pkt + pkt2)] == ["HEARTBEAT",
                                                              "SET_ATTITUDE_TARGET"]
        assert p.feed(pkt2) == [] and p.bad == 1  # a replay: refused
        unsigned = Codec.__new__(Codec)
        unsigned.mav = A.MAVLink(None, srcSystem=9, srcComponent=1)
        bare = unsigned.pack(A.MAVLink_set_attitude_target_message(
            11, 1, 1, 128, [1.0, 0, 0, 0], 0.1, 0.2, 0.3, 0.29))
        assert p.feed(bare) == [] and p.rejected_unsigned >= 1
    finally:
        set_signing(None)


def test_parser_counts_garbage_truncation_and_unknown_ids_as_before():
    c = Codec(1, 1)
    hb = c.pack(A.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    odo = c.pack(_sample_messages()[0])
    cases = [
        (hb + odo, 2, 0, 0),
        (hb + odo[:-5], 1, 1, 0),  # cut short: the byte-by-byte parser
        (b"\x01\x02garbage" + hb, 1, 1, 0),
        (hb[:-1] + bytes([hb[-1] ^ 1]) + odo, 1, 1, 0),  # bad CRC on a whole frame
        (hb + bytes([0xFD, 0, 0, 0, 0, 1, 1, 0x39, 0x30, 0x00, 0, 0]), 1, 0, 1),  # id 12345
        (bytes([0xFD, 9, 0x04]) + hb[3:], 0, 1, 0),  # an undefined incompat flag
    ]
    for data, ok, bad, unknown in cases:
        for p in (Parser(), _SlowParser()):
            msgs = p.feed(data)
            assert (len(msgs), p.received, p.bad, p.unknown) == (ok, ok, bad, unknown), \
                (type(p).__name__, data[:12])


class _SlowParser(Parser):
    """The parser without its fast path (every datagram byte by byte): the reference."""

    def __init__(self):
        super().__init__()
        self.fast = False


def test_tick_json_is_json_dumps_of_its_dict_and_parses_back():
    import json

    from vtrack.wire.lockstep import Tick, parse_tick
    for t in (Tick(0, 0), Tick(7, 28_000_000, 3, True), Tick(2 ** 40, 10 ** 15, 99, True, True),
              Tick(5, 1, 0, False, True)):
        assert t.to_json() == json.dumps(t.as_dict())
        assert parse_tick(t.to_json().encode()) == t


def test_parse_tick_fast_form_equals_the_json_path():
    """The regex read of Tick.to_json's own form gives what the validated JSON read gives,
    and every other form still goes through (and is refused by) the JSON path."""
    from vtrack.wire.lockstep import MAX_STEP, BadSample, Tick, parse_tick
    for t in (Tick(0, 0), Tick(7, 28_000_000, 3, True), Tick(MAX_STEP, 2 ** 63 - 1, 9, False,
                                                             True)):
        b = t.to_json().encode()
        assert parse_tick(b) == parse_tick(b.decode()) == t  # str: the JSON path
    for bad in (b'{"step": 01, "t_ns": 0, "frames": 0}', b'{"step": -1, "t_ns": 0}',
                b'{"step": %d, "t_ns": 0, "frames": 0}' % (MAX_STEP + 1),
                b'{"step": 1, "t_ns": 0, "frames": 0, "pipelined": 1}', b'[1]', b'{"step":'):
        with pytest.raises(BadSample):
            parse_tick(bad)
    # other spacing is still a tick
    assert parse_tick(b'{"step":3,"t_ns":12,"frames":1,"telemetry":true}') == \
        Tick(3, 12, 1, False, True)


def test_a_datagram_that_is_not_whole_frames_is_resynced_by_start_bytes():
    """Garbage, truncation and MAVLink 1 go through a bounded resync (start bytes found
    by a regex, each candidate frame decoded whole): the same messages as pymavlink's
    byte-by-byte robust parser on a seeded fuzz pool of mutated and random datagrams."""
    import random

    c = Codec(1, 1)
    rng = random.Random(5)
    valid = [c.pack(m) for m in _sample_messages()]
    pool = [b"\xfd" * 5000, rng.randbytes(65000), bytes(60000)]
    for _ in range(400):
        f = bytearray(b"".join(rng.choice(valid) for _ in range(rng.randint(1, 6))))
        r = rng.random()
        if r < 0.3:
            f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
        elif r < 0.5:
            f = f[:rng.randrange(len(f))]
        elif r < 0.7:
            f = bytearray(rng.randbytes(rng.randint(1, 40))) + f
        else:
            f = f + rng.randbytes(rng.randint(1, 300))
        pool.append(bytes(f))
    for data in pool:
        a, b = Parser(), _SlowParser()
        got, ref = a.feed(data), b.feed(data)
        assert [(m.get_type(), m.get_msgbuf()) for m in got] == \
            [(m.get_type(), m.get_msgbuf()) for m in ref], data[:16]
        assert a.received == b.received
        assert (a.bad + a.unknown > 0) == (b.bad + b.unknown > 0)  # something was refused
