"""The MAVLink camera protocol (v2) for the simulated camera: component 100 of the vehicle.

What a ground station finds, as with PX4 SITL's simulated camera: a HEARTBEAT from
component MAV_COMP_ID_CAMERA (100, type MAV_TYPE_CAMERA) at 1 Hz, and on request
(MAV_CMD_REQUEST_MESSAGE, or the legacy MAV_CMD_REQUEST_CAMERA_INFORMATION,
_CAMERA_SETTINGS, _CAMERA_CAPTURE_STATUS, _VIDEO_STREAM_INFORMATION, _VIDEO_STREAM_STATUS),
each answered COMMAND_ACK first, then the message:

- CAMERA_INFORMATION: vendor "vtrack", model "sim pan-tilt", the sensor's resolution,
  focal length and sensor size in mm from the scenario's intrinsics at an assumed pixel
  pitch (``PIXEL_PITCH_MM``, 3 µm: only the ratios focal/size matter, they give the true
  field of view), flags CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM, gimbal_device_id 154 (the
  vehicle's pan-tilt gimbal).
- CAMERA_SETTINGS: mode CAMERA_MODE_VIDEO, zoom and focus NaN (not modelled).
- CAMERA_CAPTURE_STATUS: idle (no still capture or recording; QGroundControl asks).
- VIDEO_STREAM_INFORMATION: stream 1 of 1, VIDEO_STREAM_TYPE_RTPUDP,
  VIDEO_STREAM_ENCODING_H264, resolution, frame rate, bit rate, horizontal FOV, the uri
  (``udp://0.0.0.0:5600``: QGroundControl ≥ 4.3 takes it as is; older ones expect only
  the port, as the MAVLink spec's "URI gives the port number": pass ``uri="5600"``),
  flags VIDEO_STREAM_STATUS_FLAGS_RUNNING while the stream runs.
- VIDEO_STREAM_STATUS: the same numbers.

Any other command addressed to component 100 is answered MAV_RESULT_UNSUPPORTED; commands
for other components get no answer here (``answer`` returns ``[]``).

The message builders are pure functions (``build_*``) returning pymavlink message
objects; :class:`CameraComponent` packs them as (sysid, 100) with its own sequence numbers.

Wiring into the vehicle (done by the lead; this module touches neither file; tried in a
scratch copy, end to end with a MAVLink request over UDP and FFmpeg receiving the video):

``vtrack/vehicle/vehicle_sim.py``::

    from .camera.camera_protocol import CameraComponent, for_camera
    # __init__:
    self.camera_mav = CameraComponent.from_scenario(sc, sysid, fps=camera_rate) \
        if camera else None
    # receive(), for each parsed message m, before fc.handle(m, ...):
    if self.camera_mav is not None and for_camera(m, self.sysid):
        self.forward += self.camera_mav.answer(m, self.t)  # ack + message, from 100
        continue
    # step(), after the scheduled telemetry:
    if self.camera_mav is not None:
        out += self.camera_mav.due(t)  # its 1 Hz HEARTBEAT

``vtrack/vehicle/vehicle_process.py``: ``--video udp://HOST:PORT`` (default off) and
``--video-sdp FILE``; when given, a :class:`~vtrack.vehicle.camera.stream.VideoStreamer`
for the camera's size and rate, ``sim.camera_mav.streaming = True`` and
``sim.camera_mav.bitrate_source = video.bitrate``; after each ``pub_cam.put(fr.jpeg,
...)`` a ``video.push_jpeg(fr.jpeg, fr.meta.t_exposure_s)`` (a queue put); its
``stats()`` in the exit summary; ``video.stop()`` in the ``finally``.

``vtrack/vehicle/flight_control/px4.py``: nothing.  Commands for component 100 never
reach it (``for_camera`` routes them here first, and its ``_command`` already ignores a
``target_component`` that is neither 0 nor the autopilot's); a broadcast request
(target_component 0) for a camera message or a legacy camera request is answered by the
camera alone, from component 100, which is what QGroundControl and MAVSDK expect.
"""

from __future__ import annotations

import math

from vtrack.geometry.camera import Intrinsics
from vtrack.wire.mav import Codec, mavlink as A

__all__ = ["COMP_CAMERA", "PIXEL_PITCH_MM", "STREAM_ID", "CameraComponent", "for_camera",
           "hfov_deg", "build_heartbeat", "build_camera_information", "build_camera_settings",
           "build_capture_status", "build_video_stream_information",
           "build_video_stream_status", "firmware_version"]

COMP_CAMERA = A.MAV_COMP_ID_CAMERA  # 100
COMP_GIMBAL = A.MAV_COMP_ID_GIMBAL  # 154: the gimbal device this camera sits on
PIXEL_PITCH_MM = 0.003  # an assumed 3 µm pixel: focal and sensor size in mm scale with it
STREAM_ID = 1
DEFAULT_URI = "udp://0.0.0.0:5600"

# The legacy request commands, and the message each one asks for.
LEGACY = {
    A.MAV_CMD_REQUEST_CAMERA_INFORMATION: A.MAVLINK_MSG_ID_CAMERA_INFORMATION,
    A.MAV_CMD_REQUEST_CAMERA_SETTINGS: A.MAVLINK_MSG_ID_CAMERA_SETTINGS,
    A.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS: A.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS,
    A.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION: A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
    A.MAV_CMD_REQUEST_VIDEO_STREAM_STATUS: A.MAVLINK_MSG_ID_VIDEO_STREAM_STATUS,
}
CAMERA_MESSAGES = frozenset(LEGACY.values())


def _chars(s: str | bytes, n: int) -> bytes:
    b = s.encode() if isinstance(s, str) else bytes(s)
    return b[:n]


def _u8(s: str, n: int) -> list[int]:
    return list(_chars(s, n).ljust(n, b"\x00"))


def firmware_version(version: str) -> int:
    """"0.2.0" → MAVLink's (dev & 0xff) << 24 | (patch & 0xff) << 16 | (minor & 0xff) << 8 |
    (major & 0xff)."""
    parts = [int(p) if p.isdigit() else 0 for p in (version.split(".") + ["0"] * 3)[:3]]
    return (parts[2] & 0xFF) << 16 | (parts[1] & 0xFF) << 8 | (parts[0] & 0xFF)


def hfov_deg(K: Intrinsics) -> float:
    return math.degrees(2.0 * math.atan(K.width / (2.0 * K.fx)))


def build_heartbeat():
    return A.MAVLink_heartbeat_message(A.MAV_TYPE_CAMERA, A.MAV_AUTOPILOT_INVALID, 0, 0,
                                       A.MAV_STATE_ACTIVE, 3)


def build_camera_information(K: Intrinsics, t: float = 0.0, *, version: str = "0.0.0",
                             pixel_pitch_mm: float = PIXEL_PITCH_MM,
                             gimbal_device_id: int = COMP_GIMBAL):
    flags = A.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
    return A.MAVLink_camera_information_message(
        int(t * 1000), _u8("vtrack", 32), _u8("sim pan-tilt", 32), firmware_version(version),
        float(K.fx * pixel_pitch_mm), float(K.width * pixel_pitch_mm),
        float(K.height * pixel_pitch_mm), int(K.width), int(K.height), 0, flags, 0, b"",
        gimbal_device_id, 0)


def build_camera_settings(t: float = 0.0):
    return A.MAVLink_camera_settings_message(int(t * 1000), A.CAMERA_MODE_VIDEO, math.nan,
                                             math.nan, 0)


def build_capture_status(t: float = 0.0):
    # image idle, video not recording, no interval, no time, capacity unknown (NaN), 0 images
    return A.MAVLink_camera_capture_status_message(int(t * 1000), 0, 0, 0.0, 0, math.nan, 0, 0)


def build_video_stream_information(K: Intrinsics, fps: float, *, uri: str = DEFAULT_URI,
                                   running: bool = True, bitrate: int = 0,
                                   name: str = "vtrack camera"):
    flags = A.VIDEO_STREAM_STATUS_FLAGS_RUNNING if running else 0
    return A.MAVLink_video_stream_information_message(
        STREAM_ID, 1, A.VIDEO_STREAM_TYPE_RTPUDP, flags, float(fps), int(K.width),
        int(K.height), int(bitrate), 0, int(round(hfov_deg(K))), _chars(name, 32),
        _chars(uri, 160), A.VIDEO_STREAM_ENCODING_H264, 0)


def build_video_stream_status(K: Intrinsics, fps: float, *, running: bool = True,
                              bitrate: int = 0):
    flags = A.VIDEO_STREAM_STATUS_FLAGS_RUNNING if running else 0
    return A.MAVLink_video_stream_status_message(
        STREAM_ID, flags, float(fps), int(K.width), int(K.height), int(bitrate), 0,
        int(round(hfov_deg(K))), 0)


def for_camera(msg, sysid: int) -> bool:
    """Whether ``msg`` is a command the camera component answers: COMMAND_LONG/INT for
    (sysid or broadcast, component 100), or a broadcast request for a camera message."""
    if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
        return False
    if getattr(msg, "target_system", 0) not in (0, sysid):
        return False
    tc = getattr(msg, "target_component", 0)
    if tc == COMP_CAMERA:
        return True
    if tc != 0:
        return False
    if msg.command in LEGACY:
        return True
    return msg.command == A.MAV_CMD_REQUEST_MESSAGE and _finite_int(msg.param1) in \
        CAMERA_MESSAGES


def _finite_int(x):
    try:
        return int(x) if math.isfinite(x) else None
    except (TypeError, ValueError, OverflowError):
        return None


def _params(msg):
    if msg.get_type() == "COMMAND_INT":
        return [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
    return [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
            msg.param7]


class CameraComponent:
    """Component 100 of one vehicle: ``answer(msg, t) -> [packets]``, ``due(t)``."""

    def __init__(self, sysid: int, K: Intrinsics, fps: float, *, uri: str = DEFAULT_URI,
                 streaming: bool = False, bitrate=None, version: str | None = None):
        """``streaming``: whether the RTP stream runs (VIDEO_STREAM_STATUS_FLAGS_RUNNING);
        ``bitrate``: bits/s, an int or a callable giving the current one (the streamer's
        ``bitrate``), None for 0 (unknown)."""
        if version is None:
            from vtrack import __version__ as version
        self.sysid = sysid
        self.K, self.fps, self.uri = K, float(fps), uri
        self.streaming = streaming
        self.bitrate_source = bitrate
        self.version = version
        self.codec = Codec(sysid, COMP_CAMERA)
        self.next_heartbeat = 0.0
        self.answered = self.unsupported = 0

    @classmethod
    def from_scenario(cls, sc, sysid: int, fps: float | None = None, **kw) -> "CameraComponent":
        from .sensor import intrinsics_from_scenario
        return cls(sysid, intrinsics_from_scenario(sc.camera), fps or sc.camera.rate_hz, **kw)

    def bitrate(self) -> int:
        b = self.bitrate_source() if callable(self.bitrate_source) else self.bitrate_source
        return int(b or 0)

    def message(self, msg_id: int, t: float = 0.0):
        """The camera's message ``msg_id`` at sim time ``t``, or None if it has none."""
        if msg_id == A.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            return build_camera_information(self.K, t, version=self.version)
        if msg_id == A.MAVLINK_MSG_ID_CAMERA_SETTINGS:
            return build_camera_settings(t)
        if msg_id == A.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS:
            return build_capture_status(t)
        if msg_id == A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION:
            return build_video_stream_information(self.K, self.fps, uri=self.uri,
                                                  running=self.streaming,
                                                  bitrate=self.bitrate())
        if msg_id == A.MAVLINK_MSG_ID_VIDEO_STREAM_STATUS:
            return build_video_stream_status(self.K, self.fps, running=self.streaming,
                                             bitrate=self.bitrate())
        if msg_id == A.MAVLINK_MSG_ID_HEARTBEAT:
            return build_heartbeat()
        return None

    def _ack(self, msg, result: int) -> bytes:
        return self.codec.pack(A.MAVLink_command_ack_message(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def answer(self, msg, t: float = 0.0) -> list[bytes]:
        """Packets answering ``msg`` (COMMAND_ACK, then the requested message), or [] if
        ``msg`` is not a command for this camera."""
        if not for_camera(msg, self.sysid):
            return []
        cmd, p = msg.command, _params(msg)
        if cmd == A.MAV_CMD_REQUEST_MESSAGE:
            msg_id, stream = _finite_int(p[0]), _finite_int(p[1])
        elif cmd in LEGACY:
            msg_id, stream = LEGACY[cmd], _finite_int(p[0])
            if msg_id in (A.MAVLINK_MSG_ID_CAMERA_INFORMATION, A.MAVLINK_MSG_ID_CAMERA_SETTINGS,
                          A.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS):
                if _finite_int(p[0]) == 0:  # param1 0: "no action"
                    self.answered += 1
                    return [self._ack(msg, A.MAV_RESULT_ACCEPTED)]
                stream = 0
        else:
            self.unsupported += 1
            return [self._ack(msg, A.MAV_RESULT_UNSUPPORTED)]
        if msg_id in (A.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
                      A.MAVLINK_MSG_ID_VIDEO_STREAM_STATUS) and stream not in (0, STREAM_ID):
            return [self._ack(msg, A.MAV_RESULT_DENIED)]  # no such stream (0 = all)
        m = None if msg_id is None else self.message(msg_id, t)
        if m is None:
            self.unsupported += 1
            return [self._ack(msg, A.MAV_RESULT_UNSUPPORTED)]
        self.answered += 1
        return [self._ack(msg, A.MAV_RESULT_ACCEPTED), self.codec.pack(m)]

    def due(self, t: float) -> list[bytes]:
        """Scheduled packets at sim time ``t``: the 1 Hz HEARTBEAT."""
        if t + 1e-9 < self.next_heartbeat:
            return []
        self.next_heartbeat = max(self.next_heartbeat + 1.0, t)
        return [self.codec.pack(build_heartbeat())]
