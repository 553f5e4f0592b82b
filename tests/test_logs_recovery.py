"""Logs that survive a crash (issue 13): the reader recovers a footerless or truncated
flight.mcap with one warning saying what was lost, refuses garbage with a LogReadError
naming the file, and the recorder keeps what a kill can take to ≤ CHUNK_PERIOD_S
(0.15 s; the issue asks ≤ 0.5 s) of sim time.  No test here looks at a wall clock."""

import mmap
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest

from vtrack.logs import reader
from vtrack.logs.reader import LogReadError, RecoveredLogWarning
from vtrack.logs.recorder import CHUNK_PERIOD_S, FlightRecorder

ROOT = Path(__file__).resolve().parent.parent
DT = 0.004  # a 250 Hz physics step


def _fake_packet(k: int) -> bytes:
    """A MAVLink-2-shaped packet (header readable; the recorder never checks the CRC)."""
    body = k.to_bytes(4, "little") * 6
    return bytes([0xFD, len(body), 0, 0, k & 0xFF, 1, 1, 0x4B, 0x01, 0]) + body + b"\0\0"


def write_stream(rec, seconds: float, frames: bool = True, on_message=None):
    """A light synthetic flight: 4 packets, a clock tick per step, truth at 50 Hz, a
    ~20 KB frame at 30 Hz; ``on_message(rec, t)`` after each event."""
    rnd = bytes(range(256)) * 80
    k, nf = 0, 0
    while k * DT < seconds:
        t = k * DT
        for j in range(4):
            rec.mavlink("out", t, _fake_packet(4 * k + j))
        rec.json("/clock", t, {"step": k, "t_ns": int(round(t * 1e9)), "frames": 0})
        if k % 5 == 0:
            rec.json("/truth", t, {"t": t, "x_IF_I": [0.001 * k, -10.0, -5.5]})
        while frames and nf / 30 <= t + 1e-9:
            rec.frame(nf / 30, rnd[nf % 200:] + nf.to_bytes(4, "little"),
                      b'{"seq":%d,"t_exposure_s":%.6f}' % (nf, nf / 30))
            nf += 1
        if on_message is not None:
            on_message(rec, t)
        k += 1


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    folder = tmp_path_factory.mktemp("good")
    rec = FlightRecorder(folder, metadata={"scenario": "leader-follow", "seed": 7})
    write_stream(rec, 6.0)
    rec.close()
    return folder / "flight.mcap"


def _chunk_ends(path, starts=False):
    """[(end offset of the chunk record, messages in chunks up to it)], from mcap directly
    (``starts``: also the offset where each chunk record begins)."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    out, n = [], 0
    with open(path, "rb") as f:
        begin = f.tell()
        for r in StreamReader(f, emit_chunks=True).records:
            if isinstance(r, Chunk):
                n += sum(isinstance(x, Message) for x in breakup_chunk(r))
                out.append((f.tell(), n, begin) if starts else (f.tell(), n))
            begin = f.tell()
    return out


def _read_all(path):
    with warnings.catch_warnings(record=True) as ws:
        warnings.simplefilter("always")
        msgs = [(topic, t) for topic, t, _ in reader.messages(path)]
    return msgs, [w for w in ws if issubclass(w.category, RecoveredLogWarning)]


def test_a_good_file_loads_without_a_warning(good):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = reader.load(good)
        meta = reader.metadata(good)
    assert meta == {"scenario": "leader-follow", "seed": "7"}
    assert len(data["/truth"]) == 300 and len(data["/camera/image"]) == len(data["/camera/meta"])
    st = reader.scan(good)
    assert st.complete and st.summary() == "" and st.dropped_bytes == 0
    assert st.messages == sum(len(v) for v in data.values())


@pytest.mark.parametrize("where", ["mid-chunk", "chunk end", "in the last chunk",
                                   "before the first chunk", "in the summary"])
def test_a_truncated_copy_loads_with_one_warning(good, tmp_path, where):
    ends = _chunk_ends(good)
    assert len(ends) >= 8  # the time bound makes ≥ 24 chunks of 6 s
    first_start = _chunk_ends(good, starts=True)[0][2]
    full, _ = _read_all(good)
    size = good.stat().st_size
    cut, expect = {
        "mid-chunk": (ends[4][0] - 300, ends[3][1]),
        "chunk end": (ends[5][0], ends[5][1]),
        "in the last chunk": (ends[-1][0] - 100, ends[-2][1]),
        "before the first chunk": ((first_start + ends[0][0]) // 2, 0),  # inside it
        "in the summary": (size - 40, ends[-1][1]),
    }[where]
    p = tmp_path / "flight.mcap"
    p.write_bytes(good.read_bytes()[:cut])
    msgs, ws = _read_all(p)
    assert len(ws) == 1
    text = str(ws[0].message)
    assert text.startswith(f"{p}: no footer (recorder killed?); recovered {expect} messages")
    assert msgs == full[:expect]  # every complete chunk, in write order, nothing else
    st = ws[0].message.status
    assert not st.complete and st.messages == expect
    if where in ("mid-chunk", "in the last chunk", "before the first chunk"):
        assert st.partial == "chunk" and "the last partial chunk" in text
    if expect:
        t_last = max(t for _, t in full[:expect])
        assert st.t_last_s == t_last and f"up to t = {t_last:.3f} s" in text
    assert reader.metadata(p)["scenario"] == "leader-follow"  # written before any chunk
    with pytest.warns(RecoveredLogWarning, match="no footer"):
        data = reader.load(p)
    assert sum(len(v) for v in data.values()) == expect


def test_an_image_and_its_metadata_share_a_chunk(good, tmp_path):
    """A recovered log never ends with an image whose metadata was lost (sequence load
    pairs them)."""
    for end, _n in _chunk_ends(good):
        p = tmp_path / "cut.mcap"
        p.write_bytes(good.read_bytes()[:end])
        with pytest.warns(RecoveredLogWarning):
            data = reader.load(p, topics=["/camera/image", "/camera/meta"])
        assert len(data.get("/camera/image", [])) == len(data.get("/camera/meta", []))


@pytest.mark.parametrize("content, match", [
    (b"", "empty"),
    (os.urandom(4096), "not an MCAP file"),
    (b"\x89MCAP0\r\n" + os.urandom(4096), "not a readable MCAP file"),
])
def test_garbage_gives_a_clear_error_naming_the_file(tmp_path, content, match):
    p = tmp_path / "flight.mcap"
    p.write_bytes(content)
    for fn in (reader.load, reader.metadata, reader.scan):
        with pytest.raises(LogReadError, match=match) as ei:
            fn(p)
        assert str(p) in str(ei.value)
        assert ei.value.__context__ is None or ei.value.__suppress_context__


def test_a_damaged_chunk_is_an_error_not_a_recovery(good, tmp_path):
    data = bytearray(good.read_bytes())
    end3 = _chunk_ends(good)[3][0]
    data[end3 - 2000] ^= 0xFF  # one byte inside chunk 3's compressed data
    p = tmp_path / "flight.mcap"
    p.write_bytes(bytes(data))
    with pytest.raises(LogReadError, match=r"damaged chunk at byte \d+") as ei:
        reader.load(p)
    assert str(p) in str(ei.value)


def test_a_missing_file_or_a_folder(tmp_path):
    with pytest.raises(LogReadError, match="cannot open"):
        reader.load(tmp_path / "nope.mcap")
    with pytest.raises(LogReadError, match="a folder"):
        reader.load(tmp_path)


@pytest.mark.parametrize("frames", [True, False])
def test_what_a_kill_can_take_is_at_most_the_chunk_period(tmp_path, frames):
    """Whatever the moment, what is on disk (flushed: what survives a SIGKILL; the
    Python buffer and the open chunk do not) reads back to within CHUNK_PERIOD_S of sim time of
    the newest message handed to the recorder, and holds every closed chunk."""
    snaps = []

    def snapshot(rec, t):
        if len(snaps) < 200 and (rec.seq * 7919) % 31 == 0:
            snaps.append(((tmp_path / "rec" / "flight.mcap").read_bytes(), t,
                          rec.messages_on_disk, rec.seq))

    rec = FlightRecorder(tmp_path / "rec")
    write_stream(rec, 6.0, frames=frames, on_message=snapshot)
    rec.close()
    assert len(snaps) > 20
    for i, (blob, t_handed, on_disk, handed) in enumerate(snaps):
        p = tmp_path / f"snap{i}.mcap"
        p.write_bytes(blob)
        st = reader.scan(p)
        assert st.messages >= on_disk and st.messages <= handed
        lost = t_handed - (st.t_last_s if st.t_last_s is not None else 0.0)
        assert lost <= CHUNK_PERIOD_S + 1e-9, (i, lost, st.summary())


def test_the_chunk_period_is_what_bounds_a_light_stream(tmp_path):
    """Without frames 1 MiB of messages takes seconds: the time bound closes the chunks."""
    from mcap.reader import make_reader

    spans = {}
    for name, period in (("bounded", CHUNK_PERIOD_S), ("size only", None)):
        rec = FlightRecorder(tmp_path / name, chunk_period_s=period)
        write_stream(rec, 20.0, frames=False)
        rec.close()
        with open(tmp_path / name / "flight.mcap", "rb") as f:
            idx = make_reader(f).get_summary().chunk_indexes
        ends = [c.message_end_time * 1e-9 for c in idx]
        spans[name] = max(b - a for a, b in zip([0.0] + ends, ends))
    assert spans["bounded"] <= CHUNK_PERIOD_S + 1e-9
    assert spans["size only"] > 2 * CHUNK_PERIOD_S


CHILD = textwrap.dedent("""
    import mmap, os, struct, sys, time
    sys.path.insert(0, sys.argv[2])
    from tests.test_logs_recovery import write_stream
    from vtrack.logs.recorder import FlightRecorder
    folder = sys.argv[1]
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "counter.bin"), "wb") as f:
        f.write(bytes(24))
    fd = os.open(os.path.join(folder, "counter.bin"), os.O_RDWR)
    mm = mmap.mmap(fd, 24)
    rec = FlightRecorder(folder, metadata={"scenario": "leader-follow"})
    w0 = time.perf_counter()
    def after(rec, t):
        struct.pack_into("<qqd", mm, 0, rec.seq, rec.messages_on_disk, t)
        ahead = t / 4.0 - (time.perf_counter() - w0)  # paced at 4x real time
        if ahead > 0.002:
            time.sleep(ahead)
    write_stream(rec, 1e9, on_message=after)
""")


@pytest.mark.slow
@pytest.mark.parametrize("kill_at", [2.3, 4.1])
def test_a_recorder_killed_mid_write_leaves_a_readable_log(tmp_path, kill_at):
    folder = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(folder), str(ROOT)], env=env)
    try:
        deadline = time.monotonic() + 300  # a hang guard, not a speed requirement
        while not (folder / "counter.bin").exists() or \
                (folder / "counter.bin").stat().st_size < 24:
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.01)
        fd = os.open(folder / "counter.bin", os.O_RDONLY)
        mm = mmap.mmap(fd, 24, prot=mmap.PROT_READ)
        while struct.unpack_from("<qqd", mm, 0)[2] < kill_at:
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.001)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        handed, on_disk, t_handed = struct.unpack_from("<qqd", mm, 0)
        mm.close()
        os.close(fd)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == -signal.SIGKILL
    msgs, ws = _read_all(folder / "flight.mcap")
    assert len(ws) == 1 and "no footer (recorder killed?)" in str(ws[0].message)
    assert on_disk <= len(msgs) <= handed + 2  # every closed chunk (+ a frame in flight)
    assert t_handed - max(t for _, t in msgs) <= CHUNK_PERIOD_S + 1e-9
    assert reader.metadata(folder / "flight.mcap")["scenario"] == "leader-follow"
    # what sitl replay and gcs sequence load read: frames paired with their metadata
    with pytest.warns(RecoveredLogWarning):
        data = reader.load(folder / "flight.mcap", topics=["/camera/image", "/camera/meta"])
    assert len(data["/camera/image"]) == len(data["/camera/meta"]) > 10
    shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.parametrize("t", [1e308, float("inf"), float("nan"), 1e10])
def test_a_log_time_mcap_cannot_store_is_refused_and_the_log_still_closes(tmp_path, t):
    """bench/zenoh_fuzz.py: a stranger's truth sample {"t": 1e308} reached the recorder;
    mcap's writer failed half-way through the chunk and the log could not be closed."""
    rec = FlightRecorder(tmp_path / "rec")
    rec.json("/truth", 1.0, {"t": 1.0})
    with pytest.raises(ValueError):
        rec.json("/truth", t, {"t": t})
    rec.json("/truth", 2.0, {"t": 2.0})
    rec.close()
    assert reader.scan(tmp_path / "rec" / "flight.mcap").messages == 2


def test_a_protobuf_message_that_does_not_decode_is_an_error(tmp_path):
    """A frame channel in protobuf whose message is not a CompressedImage: LogReadError
    naming the file, the message and the channel (never a traceback from protobuf)."""
    from mcap.writer import Writer

    from vtrack.logs import pb

    p = tmp_path / "flight.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(library="test")
        sid = w.register_schema(pb.IMAGE, "protobuf", pb.schema_data(pb.IMAGE))
        ch = w.register_channel("/camera/image", "protobuf", sid)
        w.add_message(ch, log_time=0, data=pb.encode_image(0.0, b"\xff\xd8ok"), publish_time=0)
        w.add_message(ch, log_time=1, data=b"\xff\xff\xff\xff", publish_time=1, sequence=1)
        w.finish()
    with pytest.raises(LogReadError, match=r"message 1 on /camera/image does not decode") as ei:
        reader.load(p)
    assert str(p) in str(ei.value)
    first = next(reader.messages(p))
    assert first[0] == "/camera/image" and first[2]["raw"] == b"\xff\xd8ok"
    assert first[2]["format"] == "jpeg" and first[2]["timestamp"] == {"sec": 0, "nsec": 0}
