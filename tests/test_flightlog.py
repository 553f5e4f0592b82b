"""Flight logs (docs/LOGS.md): a real short log written by FlightRecorder from a
VehicleSim, read back as MCAP and tlog; the tracking figures, summary.json's fields and
check, and ``sitl report``."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported (transport/mav.py)

from vtrack import config as scenario  # noqa: E402
from vtrack.logs.recorder import PROTOBUF_TOPICS, SCHEMAS, TOPICS, FlightRecorder  # noqa: E402
from vtrack.ladder.summary import FIELDS, REQUIRED, error_series, tracking, validate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DURATION = 4.0
TRUTH_HZ = 50.0


@pytest.fixture(scope="module")
def sc():
    return scenario.load("leader-follow")


@pytest.fixture(scope="module")
def run(tmp_path_factory, sc):
    """A 4 s flight from the seed's start, held in the air by the vehicle: truth at
    50 Hz, MAVLink out, camera frames, all through FlightRecorder."""
    from vtrack.vehicle.vehicle_sim import VehicleSim

    folder = tmp_path_factory.mktemp("run")
    sim = VehicleSim(sc, 1, "air", camera=True)
    rec = FlightRecorder(folder, metadata={"scenario": "leader-follow", "seed": sc.seed})
    every = int(round(sc.vehicle.physics_rate_hz / TRUTH_HZ))
    while sim.t < DURATION - 1e-9:
        t = sim.t
        if sim.k % every == 0:
            rec.json("/truth", t, sim.truth())
        packets, frames = sim.step()
        for p in packets:
            rec.mavlink("out", t, p)
        for fr in frames:
            rec.frame(fr.meta.t_exposure_s, fr.jpeg, fr.meta.to_json())
    rec.json("/truth", sim.t, sim.truth())
    rec.close()
    assert rec.counts["/truth"] > 0 and rec.counts["/camera/image"] > 0
    return folder


@pytest.fixture(scope="module")
def truth(run):
    from vtrack.logs.reader import load

    return [obj for _, obj in load(run / "flight.mcap", topics=["/truth"])["/truth"]]


def _complete_summary():
    return {"scenario": "leader-follow", "seed": 1, "sim_time_s": 60.0, "wall_time_s": 12.5,
            "real_time_factor": 4.8, "diverged": False,
            "frames": {"published": 1800, "processed": 1790, "dropped": 10},
            "vision": {"ok": 1780, "lost": 10, "latency_ms": {"p50": 4.1, "p90": 6.0, "p99": 9.5}},
            "tracking": {"window_s": [20.0, 60.0], "position_error_rms_m": 0.1,
                         "position_error_max_m": 0.3, "orientation_error_rms_rad": 0.004,
                         "orientation_error_max_rad": 0.01, "samples": 2001,
                         "nonfinite_samples": 0, "diverged": False},
            "failsafe_events": [[9.2, "offboard lost: holding"]], "interrupted": False,
            "files": ["flight.mcap", "flight.tlog", "summary.json", "report.png"]}


# --------------------------------------------------------------------------- MCAP, tlog

def test_mcap_has_the_documented_channels_and_schemas(run):
    """Read with the mcap library alone (and mcap_protobuf's decoder, from the schemas in
    the file), as a tool that knows nothing of vtrack would: frames and MAVLink are raw
    bytes in protobuf, the rest JSON."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    class JsonFactory:  # mcap has no JSON decoder of its own
        def decoder_for(self, encoding, schema):
            return json.loads if encoding == "json" else None

    with open(run / "flight.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonFactory()])
        summ = reader.get_summary()
        schemas = {s.id: s for s in summ.schemas.values()}
        assert {s.name for s in schemas.values()} == set(SCHEMAS)
        chans = {c.topic: c for c in summ.channels.values()}
        assert set(chans) == set(TOPICS)
        for topic, c in chans.items():
            pb = topic in PROTOBUF_TOPICS
            assert c.message_encoding == ("protobuf" if pb else "json")
            assert schemas[c.schema_id].encoding == ("protobuf" if pb else "jsonschema")
            assert schemas[c.schema_id].name == TOPICS[topic]
        assert schemas[chans["/camera/image"].schema_id].name == "foxglove.CompressedImage"
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        assert meta["vtrack"]["scenario"] == "leader-follow"
        seen = {}
        for _s, ch, msg, dec in reader.iter_decoded_messages(
                topics=["/truth", "/camera/image", "/camera/meta", "/mavlink/out"]):
            seen.setdefault(ch.topic, (msg, dec))
            if ch.topic == "/truth":  # log time = simulation time
                assert msg.log_time == round(dec["t"] * 1e9)
    img_msg, img = seen["/camera/image"]
    assert img.format == "jpeg" and img.frame_id == "camera" and img.data[:2] == b"\xff\xd8"
    t_exp = seen["/camera/meta"][1]["t_exposure_s"]
    assert img.timestamp.seconds + img.timestamp.nanos * 1e-9 == pytest.approx(t_exp, abs=1e-9)
    assert img_msg.log_time == round(t_exp * 1e9)
    # the raw frame is the JPEG the camera encoded: no base64, and OpenCV decodes it
    import cv2
    view = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
    meta0 = seen["/camera/meta"][1]
    assert view.shape[:2] == (meta0["height"], meta0["width"])
    pkt = seen["/mavlink/out"][1]
    assert pkt.data[0] == 0xFD and pkt.msgid == int.from_bytes(pkt.data[7:10], "little")
    assert pkt.sysid == pkt.data[5] and pkt.compid == pkt.data[6]
    assert {"t", "x_IF_I", "R_I_F", "pan", "tilt", "u1", "tau", "x_IL_I", "R_I_L",
            "v_IL_I", "mode", "armed"} <= set(seen["/truth"][1])


def test_a_log_format_1_file_reads_the_same(run, tmp_path):
    """The layout of before (every channel JSON, bytes base64) is still read, message for
    message the same as format 2: the run's log rewritten in format 1 and read back."""
    from vtrack.logs.reader import messages, metadata

    src = run / "flight.mcap"
    rec = FlightRecorder(tmp_path, metadata=metadata(src), log_format=1)
    pending = None
    for topic, t, obj in messages(src):
        if topic.startswith("/mavlink/"):
            rec.mavlink(topic.rsplit("/", 1)[1], t, obj["raw"])
        elif topic == "/camera/image":
            pending = obj["raw"]
        elif topic == "/camera/meta":
            rec.frame(t, pending, json.dumps(obj, separators=(",", ":")).encode())
        else:
            rec.json(topic, t, obj)
    rec.close()
    old = tmp_path / "flight.mcap"
    from mcap.reader import make_reader
    with open(old, "rb") as f:
        assert {c.message_encoding for c in make_reader(f).get_summary().channels.values()} \
            == {"json"}
    a, b = list(messages(src)), list(messages(old))
    assert len(a) == len(b) > 0
    for (ta, sa, oa), (tb, sb, ob) in zip(a, b):
        assert (ta, sa) == (tb, sb)
        assert oa.get("raw") == ob.get("raw")
        if ta.startswith("/mavlink/"):
            assert (oa["msgid"], oa["sysid"], oa["compid"]) == \
                (ob["msgid"], ob["sysid"], ob["compid"])
        elif ta == "/camera/image":
            assert oa["timestamp"] == ob["timestamp"] and oa["format"] == ob["format"]
        else:
            assert oa == ob
    # and it is larger: base64 and JSON around every frame and packet
    assert old.stat().st_size > src.stat().st_size


def test_tlog_is_read_by_pymavlink(run):
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(run / "flight.tlog"))
    types, stamps = set(), []
    while (msg := m.recv_match(blocking=False)) is not None:
        types.add(msg.get_type())
        stamps.append(msg._timestamp)
    m.close()
    assert {"HEARTBEAT", "ODOMETRY"} <= types
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] == pytest.approx(DURATION, abs=0.1)


# --------------------------------------------------------------------------- tracking

def test_tracking_of_the_flight(truth, sc):
    tr = tracking(truth, sc)
    t_end = truth[-1]["t"]
    assert tr["window_s"] == pytest.approx([t_end / 2, t_end])  # flight < 40 s: last half
    for k in ("position_error_rms_m", "position_error_max_m", "orientation_error_rms_rad",
              "orientation_error_max_rad"):
        assert math.isfinite(tr[k]), k
    assert tr["samples"] == sum(1 for d in truth if d["t"] >= t_end / 2)
    # held at the seed's start, 5 m above a leader wanted 10 m below, 90° off its heading
    assert 4.9 < tr["position_error_rms_m"] <= tr["position_error_max_m"] < 5.5
    assert tr["orientation_error_max_rad"] == pytest.approx(1.57, abs=0.05)
    assert tr["diverged"] == (tr["position_error_max_m"] > 5.0)
    t, pe, oe = error_series(truth, sc)
    assert len(t) == len(pe) == len(oe) == len(truth)
    assert pe[0] == pytest.approx(5.0, abs=0.01)


def _perfect(sc, n=3001, rate=50.0):
    """Truth samples at the desired pose: the leader d* straight below the camera, aligned."""
    from vtrack.geometry.so3 import rot_z

    d = sc.follow.desired_height_m
    out = []
    for i in range(n):
        t = i / rate
        R = rot_z(0.1 * t)
        x_L = np.array([t, 0.5 * t, -0.3])
        out.append({"t": t, "x_IF_I": (x_L + R @ [0, 0, -d]).tolist(), "R_I_F": R.ravel().tolist(),
                    "pan": 0.0, "tilt": 0.0, "x_IL_I": x_L.tolist(), "R_I_L": R.ravel().tolist(),
                    "u1": -5.9, "tau": [0, 0, 0], "mode": "OFFBOARD", "armed": True})
    return out


def test_tracking_window_perfect_flight_and_divergence(sc):
    truth = _perfect(sc)
    tr = tracking(truth, sc)
    assert tr["window_s"] == [20.0, 60.0]
    assert tr["samples"] == 2001 and not tr["diverged"]
    assert tr["position_error_max_m"] < 1e-9 and tr["orientation_error_max_rad"] < 1e-9
    assert tracking(truth, sc, window_start_s=10.0)["window_s"] == [10.0, 60.0]
    bad = [dict(d) for d in truth]
    bad[2500]["u1"] = float("nan")
    assert tracking(bad, sc)["diverged"] and tracking(bad, sc)["nonfinite_samples"] == 1
    bad = [dict(d) for d in truth]
    bad[2500]["x_IF_I"] = [0.0, 0.0, -100.0]
    assert tracking(bad, sc)["diverged"]
    bad[300]["x_IF_I"] = [0.0, 0.0, -100.0]  # t = 6 s: before the window of an 18 s flight
    short = tracking(bad[:900], sc)
    assert short["window_s"] == pytest.approx([8.99, 17.98]) and not short["diverged"]
    tc = tracking(truth, scenario.load("track-circle"))  # trajectory tracking: not yet
    assert "not implemented" in tc["note"] and tc["position_error_rms_m"] is None
    assert tc["window_s"] == [20.0, 60.0] and tc["diverged"] is False
    assert tracking([], sc)["samples"] == 0


# --------------------------------------------------------------------------- summary.json

def test_validate_flags_missing_keys_and_wrong_types():
    good = _complete_summary()
    assert validate(good) == []
    assert set(REQUIRED) <= set(FIELDS)
    s = _complete_summary()
    del s["frames"]["dropped"]
    assert validate(s) == ["frames.dropped: missing"]
    s = _complete_summary()
    del s["tracking"]
    probs = validate(s)
    assert "tracking.window_s: missing" in probs and len(probs) == 4
    s = _complete_summary()
    s["sim_time_s"], s["diverged"], s["frames"]["published"] = "60", 0, True
    probs = validate(s)
    assert len(probs) == 3 and all(" must be " in p for p in probs)
    s = _complete_summary()
    s["failsafe_events"] = [["9.2", "x"]]
    s["tracking"]["window_s"] = [20.0]
    assert len(validate(s)) == 2
    assert validate([]) != []


def test_every_summary_field_is_in_docs_logs_md():
    text = (ROOT / "docs" / "LOGS.md").read_text()
    missing = [k for k in FIELDS if f"`{k}`" not in text]
    assert not missing, missing
    from vtrack.ladder.summary import fields_table
    # the table as generated (python -m vtrack.ladder.summary), not hand-edited
    assert fields_table() in text


# --------------------------------------------------------------------------- report

def test_draw_report_writes_a_png(run, tmp_path, sc):
    from vtrack.ladder.report import draw_report

    png = tmp_path / "r.png"
    tr = draw_report(run / "flight.mcap", png, sc=sc)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert tr["samples"] > 0


@pytest.mark.slow
def test_sitl_report_command(run, tmp_path, capsys):
    from vtrack.ladder.report import main

    summary = _complete_summary()
    (run / "summary.json").write_text(json.dumps(summary))
    assert main([str(run)]) == 0
    png = run / "report.png"
    assert png.read_bytes()[:4] == b"\x89PNG"
    new = json.loads((run / "summary.json").read_text())
    assert new["tracking"]["window_s"][1] == pytest.approx(DURATION, abs=0.05)
    assert new["tracking"]["samples"] > 0 and new["frames"] == summary["frames"]
    assert validate(new) == []
    out = tmp_path / "sub" / "x.png"
    assert main([str(run / "flight.mcap"), "--out", str(out)]) == 0 and out.stat().st_size > 0
    capsys.readouterr()

    assert main([str(tmp_path / "nope")]) == 2
    assert "no such file" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log at all")
    assert main([str(junk)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    empty = tmp_path / "empty"
    rec = FlightRecorder(empty, metadata={"scenario": "leader-follow"})
    rec.json("/clock", 0.0, {"step": 0, "t_ns": 0, "frames": 0})
    rec.close()
    assert main([str(empty)]) == 2
    assert "no /truth" in capsys.readouterr().err
    assert main([str(tmp_path)]) == 2  # a folder without flight.mcap
    assert "without flight.mcap" in capsys.readouterr().err


def _write_stream(rec, n=3000):
    """A flight-like stream: MAVLink both ways, ticks, truth, frames, a bad time."""
    from vtrack.wire.mav import Codec, mavlink

    c = Codec(1, 1)
    pkt = c.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    for k in range(n):
        t = k * 0.004
        rec.mavlink("out", t, pkt)
        rec.json("/clock", t, {"step": k, "t_ns": int(k * 4e6)})
        if k % 2 == 0:
            rec.mavlink("in", t, pkt)
        if k % 8 == 0:
            rec.frame(t, b"\xff\xd8" + bytes(k % 251 for _ in range(3000)) + b"\xff\xd9",
                      b'{"t_exposure_s": %f}' % t)
            rec.json("/truth", t, b'{"t": %f}' % t)
    with pytest.raises(ValueError, match="out of range"):
        rec.json("/truth", float("inf"), b"{}")  # refused at the call, not in the thread


def test_a_threaded_recorder_writes_the_same_bytes(tmp_path):
    """The companion's recorder writes on its own thread (record.start): what it writes,
    in what order and in which chunks, is what the caller's own thread would have."""
    a, b = FlightRecorder(tmp_path / "a", 1e9), FlightRecorder(tmp_path / "b", 1e9,
                                                                 threaded=True)
    for rec in (a, b):
        _write_stream(rec)
    b.drain()
    assert b.counts == a.counts and b.counts["/mavlink/out"] == 3000
    for rec in (a, b):
        rec.close()
    for name in ("flight.mcap", "flight.tlog"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_a_threaded_recorder_never_queues_more_than_its_bound(tmp_path):
    """A writer thread that cannot keep up (here: never runs) does not widen what a kill
    loses: past QUEUE_S of sim time queued, the caller writes the oldest itself."""
    from vtrack.logs import recorder as R

    rec = FlightRecorder(tmp_path / "c", 1e9, threaded=True)
    with rec._wlock:  # the writer thread is stuck behind this lock ...
        pass
    rec._thread, thread = None, rec._thread  # ... or gone: only the caller writes
    rec._stopping = True
    with rec._cv:
        rec._cv.notify()
    thread.join()
    for k in range(2000):
        rec.mavlink("out", k * 0.004, b"\xfd\x00")
        assert rec._q[-1][0] - rec._q[0][0] <= R.QUEUE_S
    assert rec.counts["/mavlink/out"] > 1900  # written by the caller, in order
    rec.close()
    assert rec.counts["/mavlink/out"] == 2000
