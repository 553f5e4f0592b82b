"""Live video and the camera protocol: the RTP stream decoded by FFmpeg shows the simulated
view; the camera-protocol messages parse with pymavlink; the streamer drops, never blocks."""

import math
import socket
import threading
import time

import cv2
import numpy as np
import pytest

av = pytest.importorskip("av")

from vtrack import config as scenario  # noqa: E402
from vtrack.geometry.so3 import rot_z  # noqa: E402
from vtrack.vehicle.camera import camera_protocol as cp  # noqa: E402
from vtrack.vehicle.camera.render import Scene  # noqa: E402
from vtrack.vehicle.camera.sensor import CameraSensor  # noqa: E402
from vtrack.vehicle.camera.stream import (  # noqa: E402
    VideoStreamer, VideoStreamError, parse_video_url, rtp_packets, split_annexb, wait_idle)
from vtrack.vehicle.physics.gimbal import GimbalState  # noqa: E402
from vtrack.vehicle.world.leader import Leader  # noqa: E402
from vtrack.wire.mav import mavlink as A  # noqa: E402 (MAVLink 2 before mavutil)
from pymavlink import mavutil  # noqa: E402
from vehicle_helpers import free_port  # noqa: E402

FPS = 30.0
TICKS = int(90000 / FPS)  # RTP ticks per frame


def free_rtp_port() -> int:
    """An even loopback port p with p + 1 free too (FFmpeg's receiver binds RTCP there),
    both taken from this worker's ports (vehicle_helpers.free_port hands them out in turn):
    p + 1 is consumed here, so the test's next free_port() is never FFmpeg's RTCP port."""
    for _ in range(200):
        p = free_port(socket.SOCK_DGRAM)  # this worker's own ports, in turn
        if p % 2 or free_port(socket.SOCK_DGRAM) != p + 1:
            continue  # (odd, or p + 1 not free: the next pair)
        try:
            a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                a.bind(("0.0.0.0", p))
                b.bind(("0.0.0.0", p + 1))
                return p
            finally:
                a.close()
                b.close()
        except OSError:
            continue
    pytest.skip("no free UDP port pair")


def rendered_views(color: bool, n: int = 24):
    """n frames of the leader-follow scene, the camera 8 m above the moving leader and
    turning, each view distinct (the leader pattern in view)."""
    sc = scenario.load("leader-follow")
    base = Scene.from_scenario(sc)
    scene = base if not color else Scene(
        channels=3, ground_texel=sc.ground.texture_m_per_px, seed=sc.seed, markers=base.markers,
        aruco_dictionary=sc.ground.aruco_dictionary, pattern=base.pattern)
    cam = CameraSensor.from_scenario(sc, scene)
    leader = Leader.from_scenario(sc)
    out = []
    for k in range(n):
        ls = leader.state(2.0 * k)
        x = ls.x_IL_I + np.array([0.25 * k - 3.0, 0.5, -8.0])
        x[2] = -8.0
        out.append(cam.image(x, rot_z(0.13 * k), GimbalState(), ls).copy())
    return cam, out


def psnr(a, b) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10.0 * math.log10(255.0 ** 2 / mse)


def receive(sdp_path, want: int, out: list, errors: list):
    """FFmpeg's RTP/H.264 receiver (through PyAV) on the SDP: (pts, frame) pairs."""
    try:
        c = av.open(str(sdp_path), format="sdp", timeout=(30.0, 30.0),
                    options={"protocol_whitelist": "file,udp,rtp", "reorder_queue_size": "0"})
        try:
            for pkt in c.demux(video=0):
                for f in pkt.decode():
                    out.append((pkt.pts, f))
                if len(out) >= want:
                    return
        finally:
            c.close()
    except Exception as e:  # reported by the test
        errors.append(e)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mono", "colour-jpeg"])
def test_rtp_stream_decoded_by_ffmpeg_shows_the_simulated_view(tmp_path, mode):
    color = mode != "mono"
    cam, views = rendered_views(color)
    port = free_rtp_port()
    st = VideoStreamer(640, 480, fps=FPS, dest=("127.0.0.1", port), gop=10, queue_size=4)
    sdp = st.write_sdp(tmp_path / "stream.sdp")
    got, errors = [], []
    rx = threading.Thread(target=receive, args=(sdp, 40, got, errors), daemon=True)
    rx.start()
    with st:
        k, deadline = 0, time.monotonic() + 90.0  # a guard against a hang, not a timing check
        while rx.is_alive() and time.monotonic() < deadline:
            img = views[k % len(views)]
            if color:  # the camera's own JPEG, decoded in the streamer's thread
                st.push_jpeg(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
                             .tobytes(), k / FPS)
            else:
                st.push(img, k / FPS)
            k += 1
            time.sleep(0.005)
        rx.join(5.0)
        stats = st.stats()
    assert not errors, errors
    assert len(got) >= 40, (len(got), stats)
    assert stats["encoded"] > 0 and stats["keyframes"] >= 1 and stats["error"] is None

    dec = [(pts, f) for pts, f in got if pts is not None]
    assert len(dec) >= 30
    assert all((f.width, f.height) == (640, 480) for _, f in dec)

    def image(f):
        return f.to_ndarray(format="bgr24") if color else f.to_ndarray(format="gray")

    # The first decoded frame: which view is it?  Then every other one follows from its
    # RTP timestamp (90 kHz from sim time: TICKS per frame).
    first = image(dec[0][1])
    ref = [v if color else v[..., 0] for v in views]
    k0 = int(np.argmax([psnr(first, r) for r in ref]))
    p0 = dec[0][0]
    scores, wrong = [], []
    for pts, f in dec:
        assert (pts - p0) % TICKS == 0, (pts, p0)
        i = (k0 + (pts - p0) // TICKS) % len(views)
        img = image(f)
        scores.append(psnr(img, ref[i]))
        wrong.append(psnr(img, ref[(i + len(views) // 2) % len(views)]))
    assert min(scores) > 30.0, (min(scores), np.median(scores))
    # the comparison tells views apart: another view of the same scene scores far lower
    assert max(wrong) < min(scores) - 6.0, (max(wrong), min(scores))


def _parse(packets):
    p = mavutil.mavlink.MAVLink(None)
    out = []
    for b in packets:
        out += p.parse_buffer(b) or []
    return out


def _cmd(command, *params, target=cp.COMP_CAMERA, cls="long"):
    params = list(params) + [0.0] * (7 - len(params))
    if cls == "int":
        m = A.MAVLink_command_int_message(1, target, 0, command, 0, 0, *params[:4],
                                          int(params[4]), int(params[5]), params[6])
    else:
        m = A.MAVLink_command_long_message(1, target, command, 0, *params)
    buf = m.pack(A.MAVLink(None, srcSystem=255, srcComponent=190))
    return A.MAVLink(None).parse_buffer(buf)[0]  # as received: source ids filled in


@pytest.fixture(scope="module")
def camera():
    sc = scenario.load("leader-follow")
    return sc, cp.CameraComponent.from_scenario(sc, 1, streaming=True, bitrate=lambda: 1_500_000)


def test_camera_information_from_the_scenario_intrinsics(camera):
    sc, c = camera
    msgs = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_CAMERA_INFORMATION),
                           2.5))
    assert [m.get_type() for m in msgs] == ["COMMAND_ACK", "CAMERA_INFORMATION"]
    ack, ci = msgs
    assert (ack.command, ack.result) == (A.MAV_CMD_REQUEST_MESSAGE, A.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, 100) for m in msgs)
    cam = sc.camera
    assert (ci.resolution_h, ci.resolution_v) == (cam.width_px, cam.height_px)
    assert ci.flags & A.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
    assert bytes(ci.vendor_name).rstrip(b"\0") == b"vtrack"
    assert ci.time_boot_ms == 2500 and ci.gimbal_device_id == A.MAV_COMP_ID_GIMBAL
    # focal length / sensor width = focal_px / width_px: the simulated field of view
    assert ci.focal_length / ci.sensor_size_h == pytest.approx(cam.focal_px / cam.width_px,
                                                                rel=1e-6)
    assert ci.focal_length / ci.sensor_size_v == pytest.approx(cam.focal_px / cam.height_px,
                                                                rel=1e-6)


def test_video_stream_information_and_status(camera):
    sc, c = camera
    hfov = math.degrees(2 * math.atan(sc.camera.width_px / (2 * sc.camera.focal_px)))
    for cmd in (_cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, 0),
                _cmd(A.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, 1, cls="int"),
                _cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
                     target=0)):  # broadcast: the camera answers
        ack, vi = _parse(c.answer(cmd))
        assert ack.get_type() == "COMMAND_ACK" and ack.result == A.MAV_RESULT_ACCEPTED
        assert vi.get_type() == "VIDEO_STREAM_INFORMATION"
        assert (vi.stream_id, vi.count, vi.type, vi.encoding) == (
            1, 1, A.VIDEO_STREAM_TYPE_RTPUDP, A.VIDEO_STREAM_ENCODING_H264)
        assert vi.uri == "udp://0.0.0.0:5600" and vi.name == "vtrack camera"
        assert (vi.resolution_h, vi.resolution_v, vi.framerate) == (640, 480, sc.camera.rate_hz)
        assert vi.flags & A.VIDEO_STREAM_STATUS_FLAGS_RUNNING and vi.bitrate == 1_500_000
        assert vi.hfov == round(hfov)
    ack, vs = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_VIDEO_STREAM_STATUS, 1)))
    assert vs.get_type() == "VIDEO_STREAM_STATUS" and vs.stream_id == 1
    assert (vs.resolution_h, vs.resolution_v, vs.hfov) == (640, 480, round(hfov))
    # a stream the camera does not have
    (ack,) = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_VIDEO_STREAM_STATUS, 2)))
    assert ack.result == A.MAV_RESULT_DENIED
    off = cp.CameraComponent.from_scenario(sc, 1, streaming=False)
    _, vi = _parse(off.answer(_cmd(A.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, 0)))
    assert vi.flags & A.VIDEO_STREAM_STATUS_FLAGS_RUNNING == 0 and vi.bitrate == 0


def test_settings_capture_status_legacy_and_refusals(camera):
    _, c = camera
    ack, s = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_CAMERA_SETTINGS, 1)))
    assert s.get_type() == "CAMERA_SETTINGS" and s.mode_id == A.CAMERA_MODE_VIDEO
    assert math.isnan(s.zoomLevel) and math.isnan(s.focusLevel)
    ack, ci = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_CAMERA_INFORMATION, 1)))
    assert ack.command == A.MAV_CMD_REQUEST_CAMERA_INFORMATION and ci.resolution_h == 640
    ack, cs = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_MESSAGE,
                                   A.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS)))
    assert cs.get_type() == "CAMERA_CAPTURE_STATUS" and cs.video_status == 0
    (ack,) = _parse(c.answer(_cmd(A.MAV_CMD_REQUEST_CAMERA_INFORMATION, 0)))  # "no action"
    assert ack.result == A.MAV_RESULT_ACCEPTED
    for cmd in (_cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_ATTITUDE),
                _cmd(A.MAV_CMD_REQUEST_MESSAGE, math.nan),
                _cmd(A.MAV_CMD_IMAGE_START_CAPTURE, 0, 1, 1)):
        (ack,) = _parse(c.answer(cmd))
        assert ack.result == A.MAV_RESULT_UNSUPPORTED
    # not for the camera: no answer (the autopilot's and the gimbal's own commands)
    assert c.answer(_cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_ATTITUDE, target=0)) == []
    assert c.answer(_cmd(A.MAV_CMD_REQUEST_MESSAGE, A.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                         target=1)) == []
    assert c.answer(A.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)) == []
    other = A.MAVLink_command_long_message(2, 100, A.MAV_CMD_REQUEST_CAMERA_INFORMATION, 0,
                                           1, 0, 0, 0, 0, 0, 0)
    other.pack(A.MAVLink(None, 255, 190))
    assert c.answer(other) == []  # another vehicle's camera


def test_heartbeat_at_1hz_of_sim_time(camera):
    sc, _ = camera
    c = cp.CameraComponent.from_scenario(sc, 3)
    hbs = [m for k in range(301) for m in _parse(c.due(k * 0.01))]
    assert len(hbs) == 4  # t = 0, 1, 2, 3
    assert all(m.type == A.MAV_TYPE_CAMERA and m.get_srcComponent() == 100 and
               m.get_srcSystem() == 3 for m in hbs)


def test_streamer_drops_the_oldest_and_never_blocks(monkeypatch):
    st = VideoStreamer(64, 48, dest=("127.0.0.1", free_rtp_port()), queue_size=3,
                       max_wall_fps=None)
    entered, release, seen = threading.Event(), threading.Event(), []

    def slow_encode(img, t):  # an encoder stuck on its frame until released
        entered.set()
        seen.append(t)
        assert release.wait(30.0)
        return 0

    monkeypatch.setattr(st, "encode_send", slow_encode)
    img = np.zeros((48, 64), np.uint8)
    with st:
        assert st.push(img, 0.0)
        assert entered.wait(30.0)  # the thread holds frame 0 and is stuck encoding it
        for k in range(1, 101):  # 100 more while it is stuck: none of these pushes waits
            assert st.push(img, k / 30)
        s = st.stats()
        assert (s["frames_in"], s["dropped"], s["queued"]) == (101, 97, 3)
        release.set()
        assert wait_idle(st, 30.0)
    assert seen == [0.0, 98 / 30, 99 / 30, 100 / 30]  # the newest frames were kept
    assert st.stats()["dropped"] == 97 and not st.running
    assert not st.push(img, 5.0)  # stopped: ignored, not queued


def test_streamer_caps_frames_per_wall_second(monkeypatch):
    """Pushed faster than max_wall_fps (a sim running ahead of real time): skipped before
    the queue.  A fake clock, no sleeping."""
    import vtrack.vehicle.camera.stream as stream
    now = [100.0]
    monkeypatch.setattr(stream.time, "monotonic", lambda: now[0])
    st = VideoStreamer(64, 48, fps=10, dest=("127.0.0.1", free_rtp_port()), queue_size=1000)
    monkeypatch.setattr(st, "encode_send", lambda img, t: 0)
    img = np.zeros((48, 64), np.uint8)
    with st:
        for k in range(100):  # 100 frames in 1 s of wall time: 10 fps (+10 %, a burst of 4)
            st.push(img, k * 0.01)
            now[0] += 0.01
        s = st.stats()
    queued = s["frames_in"] - s["rate_limited"]
    assert s["frames_in"] == 100 and 10 <= queued <= 15 and s["dropped"] == 0, s


def test_streamer_counts_and_survives_bad_jpeg():
    st = VideoStreamer(64, 48, dest=("127.0.0.1", free_rtp_port()), queue_size=50,
                       max_wall_fps=None)
    img = np.full((48, 64), 100, np.uint8)
    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
    with st:
        st.push_jpeg(jpeg[:40], 0.0)  # cut short (SIM_CAM_FAIL=2)
        for k in range(1, 6):
            st.push_jpeg(jpeg, k / 30)
        assert wait_idle(st, 30.0)
        s = st.stats()
    assert s["undecodable"] == 1 and s["frames_in"] == 6
    assert s["encoded"] + s["dropped"] == 5 and s["error"] is None
    assert s["keyframes"] >= 1 and s["packets_sent"] >= 1


def test_errors_are_one_clear_line():
    with pytest.raises(VideoStreamError, match=r"cannot send to udp://255\.255\.255\.255:5600"):
        VideoStreamer(64, 48, dest=("255.255.255.255", 5600)).start()
    with pytest.raises(ValueError, match="port"):
        VideoStreamer(64, 48, dest=("127.0.0.1", 0))
    assert parse_video_url("udp://127.0.0.1:5600") == ("127.0.0.1", 5600)
    assert parse_video_url("10.0.0.2:5601") == ("10.0.0.2", 5601)
    for bad in ("udp://127.0.0.1", "rtsp://x:554", "udp://:5600", "udp://h:70000"):
        with pytest.raises(ValueError):
            parse_video_url(bad)


def test_rtp_packetization_rfc6184():
    sps, pps = b"\x67" + bytes(range(20)), b"\x68\xce\x3c\x80"
    idr = b"\x65" + bytes((i * 7) % 251 + 1 for i in range(5000))
    au = b"\x00\x00\x00\x01\x09\xf0" + b"\x00\x00\x00\x01" + sps + b"\x00\x00\x01" + pps + \
        b"\x00\x00\x01" + idr + b"\x00\x00"
    nals = split_annexb(au)
    assert nals == [b"\x09\xf0", sps, pps, idr]
    pkts, seq = rtp_packets(nals, 65534, 2 ** 32 + 5, 0xDEADBEEF, mtu=1000)
    assert seq == (65534 + len(pkts)) & 0xFFFF
    hdr = [(p[0], p[1] >> 7, p[1] & 0x7F, int.from_bytes(p[2:4], "big"),
            int.from_bytes(p[4:8], "big"), int.from_bytes(p[8:12], "big")) for p in pkts]
    assert all(h[0] == 0x80 and h[2] == 96 and h[4] == 5 and h[5] == 0xDEADBEEF for h in hdr)
    assert [h[1] for h in hdr] == [0] * (len(pkts) - 1) + [1]  # marker: end of the frame
    assert [h[3] for h in hdr][:3] == [65534, 65535, 0]
    assert pkts[0][12:] == sps and pkts[1][12:] == pps  # the AUD is not sent
    fu = pkts[2:]
    assert all(len(p) - 12 <= 1000 for p in pkts)
    assert all(p[12] == (0x65 & 0xE0) | 28 for p in fu)  # FU indicator: NRI of the IDR
    assert fu[0][13] == 0x80 | 5 and fu[-1][13] == 0x40 | 5
    assert all(p[13] == 5 for p in fu[1:-1])
    assert bytes([0x65]) + b"".join(p[14:] for p in fu) == idr  # reassembles exactly
