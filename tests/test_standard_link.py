"""The companion's standard link, the pure parts (vtrack/companion/standard.py) and the
pieces that run in one process: calibration files written by OpenCV, the RTP stream of
the vehicle's VideoStreamer decoded by FFmpeg (PyAV) through an SDP file, a decoded frame
through the vision, the sitl companion flags' one-line refusals."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from vtrack.companion.standard import (CalibrationError, StreamClock, TimeSync,
                                       hover_from_airframe, load_calibration, px4_thrust,
                                       scale_intrinsics, timesync_sample)
from vtrack.geometry.camera import Intrinsics


# ------------------------------------------------------------------ TIMESYNC
def test_timesync_sample_brackets_the_true_offset():
    rng = np.random.default_rng(3)
    true_off = 1_234_567_890
    for _ in range(200):
        ts1 = int(rng.integers(0, 10**12))
        up, down = (int(x) for x in rng.integers(0, 30_000_000, 2))  # asymmetric legs
        tc1 = ts1 + up + true_off  # stamped by the remote on arrival
        now = ts1 + up + down
        off, half = timesync_sample(ts1, tc1, now)
        assert abs(off - true_off) <= half + 1
        assert half == (up + down) // 2
    with pytest.raises(ValueError):
        timesync_sample(100, 5, 50)


def test_timesync_keeps_the_least_round_trip_and_relocks_on_a_jump():
    ts = TimeSync(window_s=3.0, jump_s=0.05)
    true_off = -5_000_000_000
    t = 10**12
    rtts = [20e6, 3e6, 40e6, 8e6, 60e6]
    for rtt in rtts:  # each answer stamped 1/4 of the way: a biased midpoint
        ts.add(t, t + int(rtt / 4) + true_off, t + int(rtt))
        t += 100_000_000
    assert abs(ts.offset_ns - true_off) <= ts.bound_ns < 10e6  # the worst half is 30 ms
    assert ts.to_ap(1.0) == pytest.approx(1.0 + ts.offset_ns * 1e-9)
    # one answer stamped 300 ms late (an autopilot starved of CPU): set aside
    best = ts.offset_ns
    ts.add(t, t + 300_000_000 + true_off, t + 2_000)
    assert ts.offset_ns == best and ts.outliers == 1 and ts.resets == 0
    # the autopilot restarted its clock: three answers that agree far off start over
    for k in range(3):
        t += 100_000_000
        ts.add(t, t + 1_000 + 7_000_000_000, t + 2_000)
    assert ts.resets == 1 and ts.offset_ns == 7_000_000_000
    s = ts.stats()
    assert s["samples"] == 9 and s["rtt_ms"]["p50"] > 0


def test_timesync_follows_an_autopilot_clock_at_another_rate():
    """A SITL autopilot at 0.8× real time (its clock loses 200 ms per second against the
    companion's): the fitted rate follows it, and the map stays within its bound where a
    constant offset would be 200 ms off after a second."""
    rng = np.random.default_rng(5)
    ts = TimeSync()
    t, errs = 10**12, []
    for k in range(60):  # 6 s at 10 Hz
        up, down = (int(x) for x in rng.integers(200_000, 4_000_000, 2))
        remote = lambda local: int(0.8 * (local - 10**12)) + 5 * 10**9  # noqa: E731
        ts.add(t, remote(t + up), t + up + down)
        if k > 10:
            q = t + up + down + 50_000_000  # 50 ms after the last answer
            errs.append(abs(ts.to_ap(q * 1e-9) * 1e9 - remote(q)))
        t += 100_000_000
    assert ts.rate == pytest.approx(-0.2, abs=0.01)
    assert max(errs) < 3e6 and ts.resets == 0 and ts.outliers == 0


def test_timesync_waits_out_a_stopped_clock_then_locks_on_its_first_running_answer():
    """A paused autopilot (``sitl vehicle --paused``; PX4 in lockstep with the sim
    paused) answers with one time, ≥ 1 ns (PX4: tc1 = its boot time; 0 would be a
    request): no map while it stands (a rate −1 line through those answers would place
    every frame seconds off after play), then the first running answer locks it, with
    no outlier or reset from the seconds of pause."""
    ts = TimeSync()
    t = 10**12
    for k in range(40):  # 2 s paused at 50 Hz, 2 ms round trips
        ts.add(t, 1, t + 2_000_000)
        t += 20_000_000
    assert ts.answered and ts.stopped and not ts.locked and ts.to_ap(t * 1e-9) is None
    assert ts.stopped_answers == 39 and ts.stats()["stopped"] is True
    run0 = t + 1_000_000  # play: the autopilot's clock runs from 1 ns at local run0
    remote = lambda local: 1 + (local - run0)  # noqa: E731
    for k in range(30):
        t += 100_000_000
        ts.add(t, remote(t + 1_000_000), t + 2_000_000)
        assert ts.locked and not ts.stopped
        assert abs(ts.to_ap((t + 2_000_000) * 1e-9) * 1e9 - remote(t + 2_000_000)) < 2e6
    # two answers stamped in one step of a stalled autopilot arrive together: no stop
    ts.add(t + 10, remote(t + 1_000_000), t + 2_000_100)
    assert ts.locked and ts.starts == 1 and ts.outliers == 0 and ts.resets == 0
    assert ts.last_remote_s == pytest.approx(remote(t + 1_000_000) * 1e-9)


# ------------------------------------------------------------------ stream clock
def test_stream_clock_maps_pts_to_exposure_within_the_measured_jitter():
    rng = np.random.default_rng(7)
    base = 3000.0  # local time of pts 0
    delay_min = 0.012  # the pipeline's least delay
    clk = StreamClock(window_s=2.0, fixed_delay_s=delay_min)
    errs = []
    for k in range(300):
        pts = k / 30.0
        arrival = base + pts + delay_min + float(rng.exponential(0.008))
        est = clk.add(pts, arrival)
        if k > 60:
            errs.append(est - (base + pts))
    errs = np.abs(errs)
    assert clk.jitter_s > 0.005  # the exponential jitter is measured ...
    assert errs.max() <= clk.jitter_s  # ... and bounds the error of the map
    assert np.median(errs) < 0.003
    # without the stated fixed delay, exposures are late by exactly it (a bias)
    clk0 = StreamClock(window_s=2.0)
    for k in range(100):
        clk0.add(k / 30.0, base + k / 30.0 + delay_min)
    assert clk0.exposure(1.0) - (base + 1.0) == pytest.approx(delay_min, abs=1e-9)
    # a new stream (pts restarts) re-learns instead of mapping into the past
    clk0.add(0.0, base + 50.0)
    assert clk0.resets == 1 and clk0.exposure(0.0) == pytest.approx(base + 50.0)
    with pytest.raises(ValueError):
        StreamClock(fixed_delay_s=-0.1)


# ------------------------------------------------------------------ thrust
def test_px4_thrust_linear_through_hover():
    m, g = 0.6, 9.81
    assert px4_thrust(-m * g, m, g, 0.5) == pytest.approx(0.5)
    assert px4_thrust(-m * g, m, g, 0.294) == pytest.approx(0.294)
    assert px4_thrust(-0.5 * m * g, m, g, 0.6) == pytest.approx(0.3)
    assert px4_thrust(0.0, m, g, 0.5) == 0.0
    assert px4_thrust(3.0, m, g, 0.5) == 0.0  # downward force: none
    assert px4_thrust(-100.0, m, g, 0.5) == 1.0  # saturated
    # with the airframe's hover value PX4's map is the linear 0..thrust_max one
    h = hover_from_airframe(m, g, 20.0)
    for u1 in (-2.0, -5.886, -12.0):
        assert px4_thrust(u1, m, g, h) == pytest.approx(-u1 / 20.0)
    with pytest.raises(ValueError):
        px4_thrust(-1.0, m, g, 1.2)


# ------------------------------------------------------------------ calibration
def _write_calib(path, K, dist, size):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    if dist is not None:
        fs.write("distortion_coefficients", dist)
    fs.release()


def test_calibration_as_opencv_writes_it(tmp_path):
    K = np.array([[612.5, 0, 330.1], [0, 611.0, 241.7], [0, 0, 1.0]])
    dist = np.array([[-0.28, 0.09, 0.001, -0.0005, 0.0]])
    _write_calib(tmp_path / "cam.yaml", K, dist, (640, 480))
    c = load_calibration(tmp_path / "cam.yaml")
    assert (c.K.width, c.K.height, c.K.fx, c.K.cy) == (640, 480, 612.5, 241.7)
    assert c.distorted and c.dist.shape == (5,)
    _write_calib(tmp_path / "nodist.yaml", K, np.zeros((1, 5)), (640, 480))
    assert not load_calibration(tmp_path / "nodist.yaml").distorted
    (tmp_path / "junk.yaml").write_text("%YAML:1.0\nfoo: [1, 2\n")
    for bad in ("junk.yaml", "missing.yaml"):
        with pytest.raises(CalibrationError) as e:
            load_calibration(tmp_path / bad)
        assert "--calibration" in str(e.value) and "\n" not in str(e.value)
    _write_calib(tmp_path / "d3.yaml", K, np.zeros((1, 3)), (640, 480))
    with pytest.raises(CalibrationError, match="distortion"):
        load_calibration(tmp_path / "d3.yaml")


def test_scale_intrinsics_keeps_the_field_of_view():
    K = Intrinsics(1280, 960, 1000.0, 1000.0, 639.5, 479.5)
    h = scale_intrinsics(K, 640, 480)
    assert (h.fx, h.cx, h.cy) == (500.0, 319.5, 239.5)
    assert 2 * math.atan(K.width / 2 / K.fx) == pytest.approx(2 * math.atan(h.width / 2 / h.fx))
    assert scale_intrinsics(K, 1280, 960) is K
    with pytest.raises(CalibrationError, match="aspect"):
        scale_intrinsics(K, 640, 360)


def test_undistorted_points_land_where_the_pinhole_puts_them():
    """The remap the link applies (same camera matrix) undoes OpenCV's distortion model."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1.0]])
    dist = np.array([-0.25, 0.07, 0.0, 0.0, 0.0])
    pts = np.array([[100.0, 80.0], [520.0, 400.0], [320.0, 240.0]])
    rays = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, None).reshape(-1, 2)
    obj = np.column_stack((rays, np.ones(len(rays))))
    dpts, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, dist)
    img = np.zeros((480, 640), np.uint8)
    for u, v in dpts.reshape(-1, 2):
        cv2.circle(img, (int(round(u)), int(round(v))), 3, 255, -1)
    m1, m2 = cv2.initUndistortRectifyMap(K, dist, None, K, (640, 480), cv2.CV_16SC2)
    und = cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
    n, _lab, _st, cents = cv2.connectedComponentsWithStats((und > 100).astype(np.uint8))
    found = cents[1:]
    for p in pts:
        assert np.min(np.linalg.norm(found - p, axis=1)) < 1.5


# ------------------------------------------------------------------ the vision on an array
def test_vision_takes_a_decoded_grey_frame(tmp_path):
    from pathlib import Path

    from vtrack import config as scn
    from vtrack.companion.missions import for_scenario
    from vtrack.gcs.run import _reference

    sc = scn.load("leader-follow")
    _reference(sc, Path(tmp_path))
    mission = for_scenario(sc)
    ref = mission.load_reference(str(tmp_path / "reference.png"),
                                 str(tmp_path / "reference.yaml"))
    img = cv2.imread(str(tmp_path / "reference.png"), cv2.IMREAD_GRAYSCALE)
    r_arr = mission.make_vision(ref).process(img, {"t_exposure_s": 1.5})
    r_png = mission.make_vision(ref).process((tmp_path / "reference.png").read_bytes())
    assert r_arr.ok and r_png.ok and r_arr.t_exposure_s == 1.5
    assert np.allclose(r_arr.xbar_h, r_png.xbar_h) and np.allclose(r_arr.R_bar, r_png.R_bar)
    bad = mission.make_vision(ref).process(img.astype(np.float32))
    assert not bad.ok


# ------------------------------------------------------------------ the video, decoded by FFmpeg
@pytest.mark.parametrize("demux", ["auto", "ffmpeg"])
def test_rtp_stream_decoded_through_an_sdp_file(tmp_path, demux):
    """The vehicle's VideoStreamer → RTP/H.264 over UDP → the companion's source for the
    SDP file (the marker-bit depacketizer + FFmpeg's decoder, or FFmpeg's RTP demuxer):
    frames arrive, show what was sent, and their pts advance at the stream's frame
    period (the stream clock the link maps to the autopilot's)."""
    pytest.importorskip("av")
    import socket

    from vtrack.companion.standard_link import RtpH264Source, VideoSource, open_video
    from vtrack.vehicle.camera.stream import VideoStreamer

    from vehicle_helpers import free_port

    port = free_port(socket.SOCK_DGRAM)
    tx = VideoStreamer(320, 240, fps=30, dest=("127.0.0.1", port), gop=5)
    tx.write_sdp(tmp_path / "s.sdp")
    rx = open_video(str(tmp_path / "s.sdp"), demux)
    assert type(rx) is (RtpH264Source if demux == "auto" else VideoSource)
    rx.start()
    assert rx.opened.wait(20) and rx.error is None
    tx.start()
    got, seq = [], 0
    try:
        for k in range(400):
            img = np.full((240, 320), 30, np.uint8)
            x = 20 + (k % 40) * 5
            img[80:160, x:x + 60] = 220
            tx.push(img, 5.0 + k / 30.0)
            time.sleep(1 / 30)
            f = rx.latest(seq)
            if f is not None:
                seq = f[0]
                got.append(f)
            if len(got) >= 20:
                break
    finally:
        tx.stop()
        rx.close()
    assert len(got) >= 20, f"{len(got)} frames decoded"
    _, img, pts, _ = got[-1]
    assert img.shape == (240, 320) and img.dtype == np.uint8
    assert img[120].max() > 180 and img[120].min() < 60  # the bright block on dark
    ptss = np.array([g[2] for g in got])
    steps = np.diff(ptss)
    assert np.all(steps > 0)
    assert np.allclose(steps / (1 / 30), np.round(steps / (1 / 30)), atol=0.01)


# ------------------------------------------------------------------ flags
@pytest.mark.parametrize("argv, says", [
    (["--mavlink", "serial0"], "expected udpin"),
    (["--mavlink", "udpin:127.0.0.1:99999", "--follow"], "port 1-65535"),
    (["--mavlink", "udpin:127.0.0.1:14540"], "--follow"),
    (["--video", "x.sdp"], "go with --mavlink"),
    (["--mavlink", "udpin:127.0.0.1:14540", "--video", "x.sdp", "--follow"], "--calibration"),
    (["--mavlink", "udpin:127.0.0.1:14540", "--lockstep", "--follow"], "--lockstep"),
    (["--mavlink", "/dev/ttyS0,fast", "--follow"], "baud"),
    (["--mavlink", "udpin:127.0.0.1:14540", "--follow", "--hover-thrust", "1.5"], "(0, 1)"),
])
def test_companion_standard_flags_refused_in_one_line(argv, says, capsys):
    from vtrack.companion.process import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_companion_bad_calibration_one_line(tmp_path, capsys):
    from vtrack.companion.process import main

    (tmp_path / "c.yaml").write_text("not: [a calibration")
    assert main(["--mavlink", "udpin:127.0.0.1:14540", "--follow", "--video", "x.sdp",
                 "--calibration", str(tmp_path / "c.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--calibration" in err and len(err.splitlines()) == 1


# ------------------------------------------------------------------ RTP depacketizing
def test_sdp_of_the_vehicle_stream_parsed():
    from vtrack.companion.standard import parse_sdp
    from vtrack.vehicle.camera.stream import VideoStreamer

    d = parse_sdp(VideoStreamer(640, 480, dest=("127.0.0.1", 5933)).sdp())
    assert d == {"host": "127.0.0.1", "port": 5933, "proto": "RTP/AVP", "pt": 96,
                 "encoding": "H264", "clock_hz": 90000}
    with pytest.raises(ValueError):
        parse_sdp("v=0\r\ns=audio only\r\nm=audio 5004 RTP/AVP 0\r\n")


def test_depacketizer_inverts_the_vehicle_packetizer():
    """RFC 6184 both ways: the vehicle's rtp_packets (single NAL units, FU-A fragments,
    marker on each access unit's last packet) → H264Depacketizer → the same NAL units,
    each access unit at its marker with its timestamp; a lost fragment drops only its
    access unit."""
    from vtrack.companion.standard import H264Depacketizer
    from vtrack.vehicle.camera.stream import rtp_packets

    rng = np.random.default_rng(11)
    aus = []
    for k in range(6):  # SPS, PPS, a big IDR slice; then P slices of varied size
        nals = ([b"\x67" + rng.bytes(12), b"\x68" + rng.bytes(4)] if k % 3 == 0 else []) + \
            [bytes([0x65 if k % 3 == 0 else 0x41]) + rng.bytes(int(rng.integers(50, 5000)))]
        aus.append((1000 + 3000 * k, nals))
    dp = H264Depacketizer(pt=96)
    seq, pkts = 7, []
    for ts, nals in aus:
        p, seq = rtp_packets(nals, seq, ts, 0xABCD, mtu=1200)
        pkts.append(p)
    out = []
    for k, p in enumerate(pkts):
        for j, pkt in enumerate(p):
            if k == 4 and j == 1 and len(p) > 2:
                continue  # one fragment of frame 4 lost
            out += dp.push(pkt)
    got = {ts: au for ts, au in out}
    lost_frame = 1000 + 3000 * 4
    assert len(pkts[4]) > 2 and lost_frame not in got and dp.lost == 1
    for ts, nals in aus:
        if ts != lost_frame:
            assert got[ts] == b"".join(b"\x00\x00\x00\x01" + n for n in nals)
    assert dp.push(b"\x00" * 20) == [] and dp.foreign == 1


def test_a_video_file_plays_at_its_own_rate(tmp_path):
    """A recorded file (here an H.264 MP4 written with PyAV) is a source too: decoded by
    FFmpeg, its frames handed over at their pts (as a camera would), then EOF."""
    av = pytest.importorskip("av")
    from fractions import Fraction

    from vtrack.companion.standard_link import open_video

    path = tmp_path / "clip.mp4"
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = 160, 120, "yuv420p"
        st.codec_context.time_base = Fraction(1, 30)
        for k in range(24):
            img = np.full((120, 160), 40, np.uint8)
            img[30:90, 10 + 4 * k:50 + 4 * k] = 230
            fr = av.VideoFrame.from_ndarray(np.dstack([img] * 3), format="bgr24")
            fr.pts = k
            for p in st.encode(fr):
                out.mux(p)
        for p in st.encode(None):
            out.mux(p)
    src = open_video(str(path)).start()
    got, seq = [], 0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (src.eof and src.latest(seq) is None):
        f = src.latest(seq, 0.05)
        if f is not None:
            seq = f[0]
            got.append(f)
    src.close()
    assert src.error is None and src.eof
    assert len(got) >= 12  # the newest frame only: a slow reader may skip some
    pts = np.array([g[2] for g in got])
    arr = np.array([g[3] for g in got])
    assert np.all(np.diff(pts) > 0)
    assert np.all(np.abs(np.diff(pts) * 30 - np.round(np.diff(pts) * 30)) < 1e-6)
    # paced: the arrivals span about the clip's length, not a burst
    assert arr[-1] - arr[0] >= 0.5 * (pts[-1] - pts[0])
    assert got[-1][1].shape == (120, 160) and got[-1][1][60].max() > 180


def test_sitl_run_standard_link_refuses_a_track_scenario(tmp_path, capsys):
    from vtrack.gcs.run import main

    assert main(["track-circle", "--companion-link", "standard", "--out",
                 str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "leader-follow" in err and len(err.splitlines()) == 1
