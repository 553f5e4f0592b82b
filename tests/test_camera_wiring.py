"""The camera protocol (component 100) and ``--video`` wired into the vehicle: in process
through VehicleSim, and as ``sitl vehicle --video`` received by FFmpeg (PyAV)."""

import socket
import threading
import time

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.vehicle.vehicle_sim import VehicleSim
from vtrack.wire.mav import Codec, Parser, mavlink as A

from vehicle_helpers import VehicleProcess, free_port, wait_until


def test_vehicle_sim_answers_as_camera_component_100():
    v = VehicleSim(scenario.load("leader-follow"), camera=True, camera_rate=5.0)
    gcs, parser = Codec(255, 190), Parser()
    msgs = []
    for _ in range(3):
        out, _ = v.step()
        for b in out:
            msgs += parser.feed(b)
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100 and
               m.type == A.MAV_TYPE_CAMERA for m in msgs)
    v.receive(gcs.pack(A.MAVLink_command_long_message(
        1, 100, A.MAV_CMD_REQUEST_MESSAGE, 0, A.MAVLINK_MSG_ID_CAMERA_INFORMATION,
        0, 0, 0, 0, 0, 0)))
    v.receive(gcs.pack(A.MAVLink_command_long_message(  # broadcast: the camera answers
        1, 0, A.MAV_CMD_REQUEST_MESSAGE, 0, A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
        0, 0, 0, 0, 0, 0)))
    msgs = []
    out, _ = v.step()
    for b in out:
        msgs += parser.feed(b)
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert [(m.get_srcComponent(), m.result) for m in acks] == [(100, 0), (100, 0)]
    info = [m for m in msgs if m.get_type() == "CAMERA_INFORMATION"]
    assert info and info[0].get_srcComponent() == 100 and info[0].gimbal_device_id == 154
    vsi = [m for m in msgs if m.get_type() == "VIDEO_STREAM_INFORMATION"]
    assert vsi and not vsi[0].flags & A.VIDEO_STREAM_STATUS_FLAGS_RUNNING  # no --video


@pytest.mark.slow
def test_sitl_vehicle_video_is_received_by_ffmpeg_and_announced(tmp_path):
    av = pytest.importorskip("av")
    from test_video_stream import free_rtp_port
    rtp = free_rtp_port()
    mav = free_port(socket.SOCK_DGRAM)
    sdp = tmp_path / "stream.sdp"
    got, errors = [], []

    def receive():
        try:
            c = av.open(str(sdp), format="sdp", timeout=(30.0, 30.0),
                        options={"protocol_whitelist": "file,udp,rtp"})
            try:
                for pkt in c.demux(video=0):
                    for f in pkt.decode():
                        got.append(f.to_ndarray(format="gray"))
                    if len(got) >= 8:
                        return
            finally:
                c.close()
        except Exception as e:  # reported below
            errors.append(e)

    from pymavlink import mavutil
    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mav}", source_system=255)
    with VehicleProcess("--video", f"udp://127.0.0.1:{rtp}", "--video-sdp", str(sdp),
                        "--camera-rate", "10", "--mavlink-udp", f"127.0.0.1:{mav}",
                        "--start", "air") as v:  # in the air: the scene in view
        wait_until(lambda: sdp.exists() and sdp.stat().st_size > 0, 60, "the SDP file")
        rx = threading.Thread(target=receive, daemon=True)
        rx.start()
        link.wait_heartbeat(timeout=30)
        deadline, vsi = time.monotonic() + 30, None
        while vsi is None and time.monotonic() < deadline:
            link.mav.command_long_send(1, 100, A.MAV_CMD_REQUEST_MESSAGE, 0,
                                       A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, 0, 0, 0,
                                       0, 0, 0)
            vsi = link.recv_match(type="VIDEO_STREAM_INFORMATION", blocking=True, timeout=1)
        rx.join(90)
        v.stop()
    link.close()
    assert not errors, errors
    assert len(got) >= 8, v.stderr[-2000:]
    assert vsi is not None and vsi.flags & A.VIDEO_STREAM_STATUS_FLAGS_RUNNING
    assert vsi.get_srcComponent() == 100 and vsi.uri == f"udp://0.0.0.0:{rtp}"
    h, w = got[-1].shape
    assert (w, h) == (vsi.resolution_h, vsi.resolution_v)
    assert float(np.std(got[-1])) > 5.0  # a rendered view, not a blank frame
    assert "video RTP → udp://127.0.0.1:" in v.stderr and '"video":' in v.stderr
