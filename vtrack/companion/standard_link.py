"""The companion on standard interfaces only: ``sitl companion --mavlink URL --video URL
--calibration FILE`` — as it would fly a real PX4 drone, no zenoh.

- **MAVLink** (:class:`MavlinkLink`): any pymavlink connection string — ``udpin:HOST:PORT``
  (listen, answer whoever sent: PX4 SITL's 14540, a flight controller's UDP bridge),
  ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, a serial device ``/dev/ttyX[,BAUD]`` (default
  57600, PX4's TELEM2).  The companion is component 191 (MAV_COMP_ID_ONBOARD_COMPUTER) of
  the vehicle's system ``--sysid``, and sends only what PX4 accepts: SET_ATTITUDE_TARGET
  (body rates, PX4's normalised thrust from MPC_THR_HOVER, read with PARAM_REQUEST_READ,
  then estimated in flight from HIGHRES_IMU as PX4's hover-thrust estimator does and used
  once its σ ≤ 0.005, unless ``--hover-thrust`` fixed it),
  GIMBAL_MANAGER_SET_ATTITUDE after taking primary control with
  DO_GIMBAL_MANAGER_CONFIGURE (released when streaming stops), COMMAND_LONG DO_SET_MODE
  for OFFBOARD, SET_MESSAGE_INTERVAL, TIMESYNC, PARAM_REQUEST_READ, STATUSTEXT, a 1 Hz
  HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER).
- **Video** (:class:`VideoSource`): decoded by FFmpeg through PyAV on a thread of its own:
  an SDP file (RTP/H.264, e.g. ``sitl vehicle --video-sdp``), ``rtsp://``, ``udp://``
  (MPEG-TS, as FFmpeg opens it), a V4L2 device ``/dev/videoN`` or a file (played at its
  own rate).  An SDP of RTP/H.264 is by default depacketized here on the RTP marker bit
  (:class:`RtpH264Source`; FFmpeg's RTP demuxer holds each frame until the next one
  starts: 33 ms more at 30 fps) and decoded by FFmpeg; ``--video-demux ffmpeg`` uses
  FFmpeg's demuxer for it too.  Only the newest frame is kept (a slow vision drops
  frames, never lags).
  Intrinsics and distortion from ``--calibration`` (OpenCV's YAML); a distorted lens is
  undistorted (``cv2.remap``, the same camera matrix) before the vision.
- **Timestamps**: the stream clock mapped to the autopilot's with TIMESYNC at 10 Hz
  (:mod:`vtrack.companion.standard`); the mapping's uncertainty (TIMESYNC bound + arrival
  jitter) is in the exit summary (``standard_link.clock``) and the logged state.
- **Gimbal angles** from GIMBAL_DEVICE_ATTITUDE_STATUS (the core reads it; the frame's
  pan/tilt at exposure are the nearest status before it).
- **--dry-run**: everything is computed and logged (the law runs as if OFFBOARD had been
  granted), but no setpoint, mode change or gimbal command leaves: only HEARTBEAT,
  TIMESYNC, PARAM_REQUEST_READ, SET_MESSAGE_INTERVAL and STATUSTEXT do (counted in the
  summary, ``standard_link.sent`` / ``withheld``).

No command API (zenoh ``companion/command``) on this path: ``--follow`` with
``--reference`` and ``--intrinsics`` starts following at once.  The loop is
:func:`run_standard` (real time only; lockstep needs vtrack's clock).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import Counter, deque

import numpy as np

from vtrack.companion.core import COMP_COMPANION, Engagement
from vtrack.companion.standard import (HoverThrustEstimator, StreamClock, TimeSync,
                                       hover_from_airframe, percentile, px4_thrust,
                                       scale_intrinsics)
from vtrack.wire.frame_meta import FrameMeta
from vtrack.wire.mav import Codec, Parser, mavlink, packet_header, split_packets

__all__ = ["MavlinkLink", "VideoSource", "RtpH264Source", "open_video", "StandardLink", "DryRunEngagement", "run_standard",
           "LinkError", "check_mavlink_url", "SENT_IN_DRY_RUN"]

A = mavlink
#: what a dry run still sends (no setpoint, no mode change, no gimbal command)
SENT_IN_DRY_RUN = frozenset({A.MAVLINK_MSG_ID_HEARTBEAT, A.MAVLINK_MSG_ID_TIMESYNC,
                             A.MAVLINK_MSG_ID_PARAM_REQUEST_READ, A.MAVLINK_MSG_ID_STATUSTEXT})
_DRY_RUN_COMMANDS = frozenset({A.MAV_CMD_SET_MESSAGE_INTERVAL})
#: parsed by the link itself (the core parses its own: ODOMETRY, HEARTBEAT, ...)
_LINK_IDS = frozenset({A.MAVLINK_MSG_ID_TIMESYNC, A.MAVLINK_MSG_ID_PARAM_VALUE,
                       A.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
                       A.MAVLINK_MSG_ID_HIGHRES_IMU})
#: HIGHRES_IMU rate asked for (PX4's onboard link streams it at 50 Hz already)
IMU_RATE_HZ = 50.0


class LinkError(RuntimeError):
    """A link cannot be opened: one line naming it."""


def check_mavlink_url(url: str) -> str:
    """A pymavlink connection string we accept, or ValueError with the reason."""
    ok = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:", "/dev/", "COM")
    if not url.startswith(ok):
        raise ValueError(f"--mavlink {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                         "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device /dev/ttyX[,BAUD]")
    if url.startswith("/dev/") or url.startswith("COM"):
        dev, _, baud = url.partition(",")
        if baud and not (baud.isdigit() and int(baud) > 0):
            raise ValueError(f"--mavlink {url!r}: the baud rate after ',' must be a number")
        return url
    _, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--mavlink {url!r}: expected HOST:PORT with a port 1-65535")
    return url


class MavlinkLink:
    """A pymavlink connection: raw packets out (already packed by the core's codec),
    parsed messages in.  Counts what it sent by message name."""

    def __init__(self, url: str, sysid: int):
        from pymavlink import mavutil

        check_mavlink_url(url)
        dev, _, baud = url.partition(",") if url.startswith(("/dev/", "COM")) else (url, "", "")
        try:
            self.conn = mavutil.mavlink_connection(
                dev, baud=int(baud or 57600), source_system=sysid,
                source_component=COMP_COMPANION, dialect="common", autoreconnect=True)
        except Exception as e:  # OSError (port in use, no device), serial.SerialException
            raise LinkError(f"--mavlink {url}: {getattr(e, 'strerror', None) or e}") from None
        self.conn.mav.robust_parsing = True
        self.url = url
        self.sent: Counter = Counter()
        self.received = 0
        self.bad = 0

    def recv_raw(self, limit: int = 5000) -> list[bytes]:
        """What arrived, as raw MAVLink bytes: UDP datagrams as they are (parsed later,
        only the messages the companion uses: most of a PX4 stream is not), other links'
        messages re-framed by pymavlink's parser (a serial stream has no datagrams)."""
        from pymavlink import mavutil

        out = []
        udp = isinstance(self.conn, mavutil.mavudp)
        for _ in range(limit):
            try:
                if udp:
                    data = self.conn.recv()
                    if not data:
                        break
                    out.append(bytes(data))
                    continue
                m = self.conn.recv_msg()
            except Exception:  # a serial hiccup, garbage pymavlink could not skip
                self.bad += 1
                break
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            out.append(bytes(m.get_msgbuf()))
        self.received += len(out)
        return out

    def write(self, pkt: bytes, name: str):
        try:
            self.conn.write(pkt)
            self.sent[name] += 1
        except OSError:
            self.sent["(send error)"] += 1  # udpin before the autopilot was heard, etc.

    def close(self):
        try:
            self.conn.close()
        except Exception:
            pass


class VideoSource:
    """Frames from a video source that is not ours, decoded by FFmpeg (PyAV) on a thread.
    ``latest(after_seq)`` → (seq, grey image, pts_s, arrival_s) of the newest frame, or
    None.  ``error`` says why the thread stopped, if it did."""

    LOW_DELAY = {"fflags": "nobuffer", "flags": "low_delay", "reorder_queue_size": "0",
                 "max_delay": "0", "probesize": "32", "analyzeduration": "0"}

    def __init__(self, url: str, open_timeout: float = 10.0):
        self.url = url
        self.open_timeout = open_timeout
        self.frames = self.errors = 0
        self.error: str | None = None
        self.opened = threading.Event()
        self.eof = False
        self._slot = None
        self._cv = threading.Condition()
        self._stop = False
        self._container = None
        self.decode_ms: deque = deque(maxlen=5000)
        self._thread = threading.Thread(target=self._run, name="video-in", daemon=True)

    def _open(self):
        try:
            import av
        except ImportError:
            raise LinkError("--video needs PyAV (pip install 'vtrack[video]')") from None
        url, fmt, opts = self.url, None, dict(self.LOW_DELAY)
        self.live = True
        if url.endswith(".sdp"):
            fmt = "sdp"
            opts["protocol_whitelist"] = "file,udp,rtp"
        elif url.startswith("rtsp://"):
            opts["rtsp_transport"] = "udp"
        elif url.startswith("/dev/video"):
            fmt = "v4l2"
        elif not url.startswith(("udp://", "rtp://", "tcp://", "srt://", "http://")):
            self.live = False  # a file: played at its own rate
            opts = {}
        try:
            return av.open(url, format=fmt, options=opts, timeout=self.open_timeout)
        except (av.FFmpegError, OSError) as e:
            raise LinkError(f"--video {url}: {str(e).strip()[:200]}") from None

    def start(self) -> "VideoSource":
        self._thread.start()
        return self

    def _run(self):
        # FFmpeg binds its sockets at once but then probes the stream, which needs
        # packets: "opened" is said before (a failure comes as ``error``), so that a
        # sender started after it is not waited for
        threading.Timer(0.3, self.opened.set).start()
        try:
            self._container = c = self._open()
            st = c.streams.video[0]
            st.thread_type = "NONE"  # frame threading adds a frame of delay per thread
        except (LinkError, IndexError) as e:
            self.error = str(e) if isinstance(e, LinkError) else f"--video {self.url}: no video"
            self.opened.set()
            return
        self.opened.set()
        t0_wall = t0_pts = None
        try:
            for pkt in c.demux(st):
                if self._stop:
                    break
                t = time.monotonic()
                try:
                    frames = pkt.decode()
                except Exception:  # a corrupt packet (lost RTP fragment): the next IDR heals
                    self.errors += 1
                    continue
                for fr in frames:
                    if fr.pts is None:
                        continue
                    pts = float(fr.pts * fr.time_base)
                    img = fr.to_ndarray(format="gray")
                    if not self.live:  # a file plays at its own rate, as a camera would
                        if t0_wall is None:
                            t0_wall, t0_pts = time.perf_counter(), pts
                        ahead = t0_wall + (pts - t0_pts) - time.perf_counter()
                        if ahead > 0:
                            time.sleep(ahead)
                    arrival = time.monotonic()
                    self.decode_ms.append(1e3 * (arrival - t))
                    with self._cv:
                        self.frames += 1
                        self._slot = (self.frames, img, pts, arrival)
                        self._cv.notify_all()
            self.eof = True
        except Exception as e:  # the source went away: the companion's vision loss handles it
            self.error = f"--video {self.url}: {type(e).__name__}: {str(e)[:160]}"
        finally:
            try:
                c.close()
            except Exception:
                pass

    def latest(self, after_seq: int = 0, timeout: float = 0.0):
        with self._cv:
            if (self._slot is None or self._slot[0] <= after_seq) and timeout > 0:
                self._cv.wait(timeout)
            if self._slot is None or self._slot[0] <= after_seq:
                return None
            return self._slot

    def close(self):
        self._stop = True
        with self._cv:
            self._cv.notify_all()
        self._thread.join(timeout=1.0)  # a blocked read ends with the process (daemon)


class RtpH264Source(VideoSource):
    """An SDP-described RTP/H.264 stream, depacketized on the marker bit
    (:class:`vtrack.companion.standard.H264Depacketizer`) and decoded by FFmpeg's H.264
    decoder through PyAV: a frame period less latency than FFmpeg's RTP demuxer (whose
    parser holds each frame until the next begins).  Timestamps: the RTP clock itself
    (unwrapped, relative to the first packet), as the demuxer gives them."""

    def __init__(self, url: str, sdp: dict):
        super().__init__(url)
        self.sdp = sdp
        self.depack = None

    def _run(self):
        import socket

        from vtrack.companion.standard import H264Depacketizer

        try:
            import av
        except ImportError:
            self.error = "--video needs PyAV (pip install 'vtrack[video]')"
            self.opened.set()
            return
        host, port = self.sdp["host"], self.sdp["port"]
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET,
                             socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            sock.bind((host, port))
            sock.settimeout(0.2)
            cc = av.CodecContext.create("h264", "r")
            cc.thread_count = 1
            cc.options = {"flags": "low_delay"}
        except (OSError, av.FFmpegError) as e:
            sock.close()
            self.error = f"--video {self.url}: udp {host}:{port}: {getattr(e, 'strerror', None) or e}"
            self.opened.set()
            return
        self.depack = dp = H264Depacketizer(self.sdp["pt"])
        clock = float(self.sdp["clock_hz"] or 90000)
        self.opened.set()
        ts0 = last = None
        wraps = 0
        try:
            while not self._stop:
                try:
                    pkt = sock.recv(65536)
                except socket.timeout:
                    continue
                t = time.monotonic()
                for ts, au in dp.push(pkt):
                    if last is not None and ts - last < -(1 << 31):
                        wraps += 1
                    last = ts
                    if ts0 is None:
                        ts0 = ts
                    try:
                        frames = cc.decode(av.Packet(au))
                    except av.FFmpegError:
                        self.errors += 1
                        continue
                    for fr in frames:
                        img = fr.to_ndarray(format="gray")
                        arrival = time.monotonic()
                        self.decode_ms.append(1e3 * (arrival - t))
                        pts = (ts + (wraps << 32) - ts0) / clock
                        with self._cv:
                            self.frames += 1
                            self._slot = (self.frames, img, pts, arrival)
                            self._cv.notify_all()
        except Exception as e:
            self.error = f"--video {self.url}: {type(e).__name__}: {str(e)[:160]}"
        finally:
            sock.close()


def open_video(url: str, demux: str = "auto") -> VideoSource:
    """The source for ``--video URL``: an SDP file describing RTP/H.264 is read on its
    marker bits (:class:`RtpH264Source`) unless ``demux == "ffmpeg"``; anything else (and
    other SDPs) through FFmpeg's demuxers (:class:`VideoSource`)."""
    if demux == "auto" and url.endswith(".sdp"):
        from vtrack.companion.standard import parse_sdp
        try:
            with open(url) as f:
                sdp = parse_sdp(f.read())
        except OSError as e:
            raise LinkError(f"--video {url}: {e.strerror or e}") from None
        except ValueError as e:
            raise LinkError(f"--video {url}: {e}") from None
        if sdp["encoding"] == "H264" and sdp["proto"] == "RTP/AVP":
            return RtpH264Source(url, sdp)
    return VideoSource(url)


class DryRunEngagement(Engagement):
    """--dry-run: OFFBOARD is "granted" at the first request (which is never sent), the
    vehicle's real mode never preempts, so the law runs and its commands are logged."""

    def on_heartbeat(self, t, custom_mode):
        pass

    def on_ack(self, t):
        pass

    def should_request(self, t, stream_since):
        if self.granted_at is None and t - stream_since >= self.cfg.offboard_after_s:
            self.first_request = self.granted_at = t
            return True
        return False


class StandardLink:
    """The companion's side of a standard link: MAVLink + video + the clocks, the param
    read of MPC_THR_HOVER, the gimbal manager's control, the dry-run filter."""

    def __init__(self, comp, mav: MavlinkLink, video: VideoSource | None, calib, *,
                 dry_run: bool = False, video_delay_s: float = 0.0, hover: float | None = None,
                 param_timeout_s: float = 3.0, vehicle_timeout: float = 3.0):
        from vtrack.companion.links import Liveness

        self.comp, self.mav, self.video, self.calib = comp, mav, video, calib
        self.dry_run = dry_run
        # the core's own codec: one MAVLink 2 signing stream per (sysid, compid, link), so
        # the timestamps stay monotonic (a second codec's would lag or lead the core's,
        # and a signed receiver refuses the lagging ones as replays)
        self.codec = getattr(comp, "codec", None) or Codec(comp.sysid, COMP_COMPANION)
        self.parser = Parser()
        self.tsync = TimeSync()
        self.sclock = StreamClock(fixed_delay_s=video_delay_s)
        self.alive = Liveness(vehicle_timeout)
        self.lost: str | None = None
        self.bad = self.rejected_frames = 0
        self.vision_errors = 0
        self.worker = None
        self.withheld: Counter = Counter()
        self.hover = hover
        self.hover_source = "--hover-thrust" if hover is not None else None
        # in-flight estimate (HoverThrustEstimator): used once valid unless --hover-thrust
        # fixed the value (then only logged), as PX4's MPC_USE_HTE
        self.hover_est: HoverThrustEstimator | None = None
        self.hover_initial: tuple | None = None  # (value, source) before the estimate
        self.use_hover_estimate = hover is None
        self._last_thrust: float | None = None
        self._imu_t: float | None = None
        self._imu_requested = False
        self._param_timeout = param_timeout_s
        self._param_t0 = None
        self._next_param = self._next_ts = self._next_hb = 0.0
        self._ts_pending: dict = {}
        self.gimbal_hist: deque = deque(maxlen=200)  # (t_ap, pan, tilt)
        self._gimbal_primary = False
        self.frame_seq = 0
        self._undistort = None
        self._K = None
        self.uncertainty_ms: deque = deque(maxlen=20000)
        self.timing_weights: deque = deque(maxlen=20000)  # (w_R, w_x) per frame used
        self.latest_clock: dict = {}
        self.pace = "clock"  # run_standard's --pace
        self.stale_periods = 0  # telemetry pace: periods run without a new state
        self._said_ready = False
        if dry_run:
            comp.engagement_factory = DryRunEngagement
            if comp.eng is not None:  # --follow: the session started with the core
                comp.eng = DryRunEngagement(comp.cfg)
        if hover is not None:
            self._set_hover(hover, "--hover-thrust")

    # ------------------------------------------------------------ thrust
    def _set_hover(self, h: float, source: str):
        sc = self.comp.sc.vehicle
        self.hover, self.hover_source = float(h), source
        if self.hover_est is None:
            self.hover_initial = (float(h), source)
            self.hover_est = HoverThrustEstimator(hover0=float(h), gravity=sc.gravity_m_s2)

        def thrust_of(u1):
            self._last_thrust = px4_thrust(u1, sc.mass_kg, sc.gravity_m_s2, self.hover)
            return self._last_thrust

        self.comp.thrust_of = thrust_of
        self.comp.events.append((self.comp.t, f"hover thrust {h:.3f} ({source})"))

    def _on_imu(self, m):
        """HIGHRES_IMU: the specific force the autopilot measures, with the thrust we
        command, to the hover-thrust estimator — only while the vehicle flies our
        setpoints (OFFBOARD, streaming, not a dry run: else the thrust is not ours)."""
        t = m.time_usec * 1e-6
        dt = 0.0 if self._imu_t is None else t - self._imu_t
        if self._imu_t is not None and dt <= 0:
            return  # a repeat or a reordered datagram
        self._imu_t = t
        comp, est = self.comp, self.hover_est
        if est is None or self.dry_run or self._last_thrust is None or not comp.streaming                 or comp.eng is None or not comp.eng.in_offboard:
            return
        est.update(self._last_thrust, -float(m.zacc), min(dt, 0.1))
        if self.use_hover_estimate and est.valid and abs(est.x - self.hover) > 0.002:
            first = self.hover_source != "estimated"
            self.hover, self.hover_source = est.x, "estimated"
            if first:
                comp.event(f"hover thrust estimated {est.x:.3f} ± {est.std:.3f} (was "
                           f"{self.hover_initial[0]:.3f}, {self.hover_initial[1]})")

    @property
    def ready(self) -> bool:
        """Setpoints may flow: the hover thrust is known (read, given or defaulted)."""
        return self.hover is not None

    def say_ready(self):
        """Once: the link is up (the hover thrust known, TIMESYNC answered, the clock
        running or stopped), on stderr — ``sitl run`` plays a paused vehicle after it."""
        if self._said_ready or not (self.ready and self.tsync.answered):
            return
        self._said_ready = True
        print(f"sitl companion: link ready: hover thrust {self.hover:.4f} "
              f"({self.hover_source}), TIMESYNC answered at the autopilot's "
              f"{self.tsync.last_remote_s:.3f} s",
              file=sys.stderr, flush=True)

    # ------------------------------------------------------------ MAVLink in
    def pump(self, stages=None):
        """Drain MAVLink: the core's messages (it parses only those it uses), TIMESYNC
        answers, MPC_THR_HOVER, the gimbal's attitude history."""
        t0 = time.perf_counter()
        comp = self.comp
        for chunk in self.mav.recv_raw():
            mine = False
            for pkt in split_packets(chunk):
                mid, sid, _ = packet_header(pkt)
                if sid != comp.sysid:
                    continue
                mine = True
                if mid in _LINK_IDS:
                    for m in self.parser.feed(pkt):
                        self._on_link_message(m)
            if mine:
                self.alive.heard()
            comp.feed_mavlink(chunk)
        if stages is not None:
            stages.add("telemetry in", time.perf_counter() - t0)

    def _on_link_message(self, m):
        typ = m.get_type()
        if typ == "TIMESYNC":
            self._on_timesync(m)
        elif typ == "PARAM_VALUE":
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else ""
            if name == "MPC_THR_HOVER" and self.hover_source is None and \
                    0.0 < m.param_value < 1.0:
                self._set_hover(m.param_value, "MPC_THR_HOVER")
        elif typ == "HIGHRES_IMU":
            self._on_imu(m)
        elif typ == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            from vtrack.companion.commands import pan_tilt_from_status
            p, tl, _, _ = pan_tilt_from_status(m)
            self.gimbal_hist.append((m.time_boot_ms * 1e-3, p, tl))

    def _on_timesync(self, m):
        now = time.monotonic_ns()
        if m.tc1 == 0:  # the autopilot asks us (PX4 does, to companions): answer
            self._out(self.codec.pack(A.MAVLink_timesync_message(now, m.ts1)))
            return
        if self._ts_pending.pop(m.ts1, None) is not None:
            self.tsync.add(m.ts1, m.tc1, now)

    def housekeeping(self):
        """Periodic requests (wall clock): HEARTBEAT 1 Hz, TIMESYNC 10 Hz, the hover
        thrust parameter until answered (then the airframe's, said so)."""
        now = time.monotonic()
        out = []
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            out.append(self.codec.pack(A.MAVLink_heartbeat_message(
                A.MAV_TYPE_ONBOARD_CONTROLLER, A.MAV_AUTOPILOT_INVALID, 0, 0,
                A.MAV_STATE_ACTIVE, 3)))
        if now >= self._next_ts:
            # 10 Hz; 50 Hz while the map is not locked (a paused autopilot: the first
            # answer after play locks it, before the first frame needs placing)
            self._next_ts = now + (0.1 if self.tsync.locked else 0.02)
            ts1 = time.monotonic_ns()
            self._ts_pending[ts1] = now
            for k in [k for k, v in self._ts_pending.items() if now - v > 2.0]:
                del self._ts_pending[k]
            out.append(self.codec.pack(A.MAVLink_timesync_message(0, ts1)))
        if not self._imu_requested and self.alive.last is not None:
            self._imu_requested = True  # the hover-thrust estimator's specific force
            out.append(self.codec.pack(A.MAVLink_command_long_message(
                self.comp.sysid, 1, A.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                A.MAVLINK_MSG_ID_HIGHRES_IMU, 1e6 / IMU_RATE_HZ, 0, 0, 0, 0, 0)))
        if self.hover_source is None and self.alive.last is not None and \
                now >= self._next_param:  # (udpin: nowhere to send before it is heard)
            if self._param_t0 is None:
                self._param_t0 = now
            if now - self._param_t0 > self._param_timeout:
                sc = self.comp.sc.vehicle
                self._set_hover(hover_from_airframe(sc.mass_kg, sc.gravity_m_s2,
                                                    sc.thrust_max_n), "airframe")
                self.comp.event("MPC_THR_HOVER unread: airframe hover")
            else:
                self._next_param = now + 0.5
                out.append(self.codec.pack(A.MAVLink_param_request_read_message(
                    self.comp.sysid, 1, b"MPC_THR_HOVER", -1)))
        for pkt in out:
            self._out(pkt)

    # ------------------------------------------------------------ MAVLink out
    def send(self, packets):
        """The core's packets, with the gimbal manager's control around streaming; in a
        dry run only the harmless ones leave."""
        comp = self.comp
        # the core's packets first: they were packed (and signed) before the configure
        # below, and a signed receiver refuses a stream's timestamps out of order as
        # replays (the gimbal manager takes the setpoints from the next period on)
        for pkt in packets:
            self._out(pkt)
        if comp.streaming and not self._gimbal_primary:
            self._gimbal_primary = True
            self._out(self._configure(comp.sysid, COMP_COMPANION))
        elif not comp.streaming and self._gimbal_primary:
            self._gimbal_primary = False
            self._out(self._configure(-3, -3))  # release control if we have it

    def _configure(self, sysid, compid) -> bytes:
        """DO_GIMBAL_MANAGER_CONFIGURE: primary control to (sysid, compid); −1 leaves the
        secondary unchanged; −3 releases (gimbal protocol v2)."""
        return self.codec.pack(A.MAVLink_command_long_message(
            self.comp.sysid, 1, A.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 0, sysid, compid,
            -1, -1, 0, 0, 0))

    def _out(self, pkt: bytes):
        mid = packet_header(pkt)[0]
        name = A.mavlink_map[mid].msgname if mid in A.mavlink_map else str(mid)
        if mid == A.MAVLINK_MSG_ID_COMMAND_LONG:
            cmd = int.from_bytes(pkt[10 + 28:10 + 30], "little")  # after param1..7 (MAVLink 2)
            e = A.enums["MAV_CMD"]
            name = f"COMMAND_LONG/{e[cmd].name if cmd in e else cmd}"
            allowed = cmd in _DRY_RUN_COMMANDS
        else:
            allowed = mid in SENT_IN_DRY_RUN
        if self.dry_run and not allowed:
            self.withheld[name] += 1
            return
        self.mav.write(pkt, name)

    # ------------------------------------------------------------ frames
    def take_frame(self, after_seq: int, timeout: float = 0.05):
        """The newest decoded frame after ``after_seq`` as (seq, image, FrameMeta), its
        exposure in autopilot time; None if none (or the clocks are not locked yet)."""
        got = self.video.latest(after_seq, timeout) if self.video is not None else None
        if got is None:
            return None
        seq, img, pts, arrival = got
        if not self.tsync.locked:
            return seq, None, None  # no autopilot time yet: the frame cannot be placed
        t_exp = self.sclock.add(pts, self.tsync.to_ap(arrival))  # arrival in the ap's time
        if self._K is None or (self._K.width, self._K.height) != (img.shape[1], img.shape[0]):
            self._K = scale_intrinsics(self.calib.K, img.shape[1], img.shape[0])
            self._undistort = None
            if self.calib.distorted:
                import cv2
                self._undistort = cv2.initUndistortRectifyMap(
                    self._K.A, self.calib.dist, None, self._K.A, (self._K.width,
                                                                  self._K.height),
                    cv2.CV_16SC2)
        if self._undistort is not None:
            import cv2
            img = cv2.remap(img, *self._undistort, cv2.INTER_LINEAR)
        pan, tilt = self._gimbal_at(t_exp)
        unc = 1e3 * (self.tsync.bound_ns * 1e-9 + self.sclock.jitter_s)
        self.uncertainty_ms.append(unc)
        self.latest_clock = {"uncertainty_ms": unc, "timesync_bound_ms":
                             self.tsync.bound_ns * 1e-6, "jitter_ms": 1e3 * self.sclock.jitter_s}
        K = self._K
        meta = FrameMeta(seq, t_exp, K.width, K.height, K.fx, K.fy, K.cx, K.cy, pan, tilt,
                         encoding="raw", channels=1, jpeg_quality=0)
        return seq, np.ascontiguousarray(img), meta

    def tell_estimator(self, unc_ms):
        """The estimator told how uncertain the next frame's exposure time is (s): its
        correction is weighted by it (vtrack/companion/estimator/timing.py)."""
        est = self.comp.est
        if est is not None:
            est.t_sigma_s = 0.0 if unc_ms is None else float(unc_ms) * 1e-3

    def note_weights(self, r):
        est = self.comp.est
        if est is not None and r.ok and est.t_sigma_s > 0:
            self.timing_weights.append(est.timing_weights)

    def _gimbal_at(self, t: float):
        best = None
        for tg, p, tl in reversed(list(self.gimbal_hist)):  # (appended by the control thread)
            best = (p, tl)
            if tg <= t:
                break
        return best if best is not None else (self.comp.gim[0], self.comp.gim[1])

    def wait_state(self, timeout: float, stages=None, grace: float = 1e-3) -> float | None:
        """``--pace telemetry``: block on the MAVLink link until the autopilot's next state
        is in — a new ODOMETRY and the gimbal status of the same step (its
        ``time_boot_ms``, whole ms, within 1.5 ms of the ODOMETRY's time), or ``grace`` s after the
        ODOMETRY if no such status comes (a gimbal streaming at its own rate) — pumping
        what arrives.  The wall time (``perf_counter``) the new ODOMETRY was seen, or None
        if none came within ``timeout`` s.

        Why: on a wall-clock grid of the same rate as the telemetry, a period often took
        the same ODOMETRY as the one before it (12-17 % of periods at 250 + 250 Hz) and
        the next one skipped a sample, and a vision result ran an extra period at once;
        the setpoints then changed in uneven steps, which the vehicle's rate loop (58)
        turns into torque (k_η = 100 N·m·s/rad): τ RMS 0.18-0.25 N·m against lockstep's
        0.14-0.16, where every tick computes once on its own state (docs/REAL_DRONE.md)."""
        import select

        comp = self.comp
        fd = getattr(self.mav.conn, "fd", None)
        t_old = comp.odo[0] if comp.odo is not None else None
        now = time.perf_counter()
        end = now + timeout
        got = None  # wall time the new ODOMETRY was seen
        while True:
            if got is None and comp.odo is not None and comp.odo[0] != t_old:
                got = now
            if got is not None:
                g = self.gimbal_hist[-1][0] if self.gimbal_hist else None
                if (g is not None and g >= comp.odo[0] - 1.5e-3) or now - got >= grace:
                    return got
                wait = min(got + grace, end) - now
            else:
                wait = end - now
            if wait <= 0:
                return got
            if fd is None:  # (a connection without a file descriptor: poll)
                time.sleep(min(wait, 2e-4))
            else:
                try:
                    select.select([fd], [], [], wait)
                except (OSError, ValueError):
                    time.sleep(min(wait, 2e-4))
            self.pump(stages)
            now = time.perf_counter()

    def stats(self) -> dict:
        u = list(self.uncertainty_ms)
        return {"mavlink": self.mav.url, "video": None if self.video is None else self.video.url,
                "dry_run": self.dry_run, "pace": self.pace,
                "stale_periods": self.stale_periods, "sent": dict(self.mav.sent),
                "withheld": dict(self.withheld), "received": self.mav.received,
                "bad": self.mav.bad,
                "hover_thrust": self.hover, "hover_source": self.hover_source,
                "hover_initial": None if self.hover_initial is None else {
                    "value": self.hover_initial[0], "source": self.hover_initial[1]},
                "hover_estimate": None if self.hover_est is None else dict(
                    self.hover_est.stats(), used=self.use_hover_estimate),
                "vision_errors": self.vision_errors,
                "clock": {"timesync": self.tsync.stats(),
                          "stream": {"frames": self.sclock.n, "resets": self.sclock.resets,
                                     "jitter_ms": 1e3 * self.sclock.jitter_s,
                                     "fixed_delay_s": self.sclock.fixed_delay_s,
                                     # autopilot time of pts 0 (a bench compares it with
                                     # the vehicle's own record of the stream's start)
                                     "pts0_ap_s": None if not self.sclock.d
                                     else self.sclock.exposure(0.0)},
                          "uncertainty_ms": None if not u else {
                              "p50": percentile(u, 50), "p99": percentile(u, 99)},
                          # the share of each frame's correction the estimator kept for it
                          "timing_weight": None if not self.timing_weights else {
                              ch: {"p50": percentile([x[i] for x in self.timing_weights], 50),
                                   "p1": percentile([x[i] for x in self.timing_weights], 1),
                                   "min": float(min(x[i] for x in self.timing_weights))}
                              for i, ch in enumerate(("rotation", "xbar_h"))}},
                "video_in": None if self.video is None else {
                    "frames": self.video.frames, "decode_errors": self.video.errors,
                    "source": type(self.video).__name__,
                    "rtp_lost_frames": getattr(getattr(self.video, "depack", None), "lost",
                                               None),
                    "error": self.video.error, "eof": self.video.eof,
                    "decode_ms": None if not self.video.decode_ms else {
                        "p50": percentile(self.video.decode_ms, 50),
                        "p99": percentile(self.video.decode_ms, 99)}}}

    def close(self):
        if self._gimbal_primary:
            self._gimbal_primary = False
            self._out(self._configure(-3, -3))
        if self.video is not None:
            self.video.close()
        self.mav.close()


def run_standard(comp, link: StandardLink, args, stop, stages):
    """Control periods at ``control_rate_hz`` of wall time; vision on a worker thread
    taking the newest decoded frame (as :func:`vtrack.companion.process.run_realtime`)."""
    results: queue.Queue = queue.Queue()
    to_log: queue.Queue = queue.Queue()

    def vision_loop():
        while not stop.is_set():
            try:
                vision_step()
            except Exception as e:  # never a silent death: say it, count it, go on
                link.vision_errors += 1
                if link.vision_errors <= 3:
                    print(f"sitl companion: vision thread: {type(e).__name__}: {e}",
                          file=sys.stderr, flush=True)
                time.sleep(0.01)

    seq_box = [0]

    def vision_step():
        seq = seq_box[0]
        got = link.take_frame(seq, timeout=0.1)
        if got is None:
            return
        seq_box[0], img, meta = got
        comp.counts["frames_in"] += 1
        if img is None:
            return
        comp.last_frame = (img, meta)
        vis = comp.vision
        if vis is not None:
            t0 = time.perf_counter()
            r = vis.process(img, meta)
            comp.vision_ms.append(1e3 * (time.perf_counter() - t0))
            results.put((r, link.latest_clock.get("uncertainty_ms")))  # this frame's
        if comp.recorder is not None:  # encoded here after the vision (not in its way),
            import cv2                  # written by the control thread (the MCAP writer
            ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])  # is not
            if ok:                                                                # thread-safe)
                to_log.put((meta.t_exposure_s, jpg.tobytes(), meta.to_json()))

    from vtrack.companion.realtime import RealtimeStats, compact_series, tune_runtime

    comp.vision_ms = compact_series(comp.vision_ms)  # (a run may last hours)
    comp.exposure_to_command_ms = compact_series(comp.exposure_to_command_ms)

    # (no --video, no vision thread: take_frame would return at once and the thread
    # spin, a core's worth of CPU and every GIL hand-off of the control thread up to the
    # switch interval late: at 115200 baud 8 setpoints/s instead of 50, or none)
    worker = threading.Thread(target=vision_loop, name="vision", daemon=True)
    if link.video is not None:
        worker.start()
    rts = comp.realtime = RealtimeStats()
    rts.tuning = tune_runtime()
    period = 1.0 / comp.cfg.control_rate_hz
    next_t, last_state = time.perf_counter(), -1.0
    fresh: list = []
    pace = getattr(args, "pace", "clock")
    link.pace = pace
    # telemetry pace: a period per new state; none within this, one anyway (the stream
    # must not stop: PX4 leaves OFFBOARD after COM_OF_LOSS_T without setpoints)
    stale_after = 2.5 / min(comp.cfg.control_rate_hz, comp.cfg.telemetry_rate_hz)
    t_prev = None
    try:
        while not stop.is_set():
            if pace == "telemetry":
                seen = link.wait_state(stale_after, stages)
                if seen is None:
                    if comp.odo is not None:
                        link.stale_periods += 1
                else:  # lateness: from the state's arrival to the period's start
                    rts.period(seen, time.perf_counter())
                if comp.odo is not None and t_prev is not None and \
                        comp.odo[0] - t_prev > 1.5 / comp.cfg.telemetry_rate_hz:
                    rts.skipped += 1  # a state missed (arrived together with the next)
                t_prev = None if comp.odo is None else comp.odo[0]
            else:
                next_t, run = rts.wait(next_t, period, results, fresh)
                if not run:
                    continue
            link.pump(stages)
            link.housekeeping()
            link.say_ready()
            if link.video is not None and link.video.error and link.video.frames == 0:
                raise LinkError(link.video.error)
            if link.alive.lost(time.perf_counter()):
                why = f"no MAVLink from the autopilot for {link.alive.bound:g} s (wall)"
                link.send(comp.vehicle_lost(why))
                link.lost = why
                if args.on_vehicle_loss != "idle":
                    return
                link.alive.last = None
                print(f"sitl companion: vehicle lost: {why}; idle", file=sys.stderr, flush=True)
            while not to_log.empty():
                if comp.recorder is not None:
                    comp.recorder.frame(*to_log.get())
                else:
                    to_log.get()
            while not results.empty():
                fresh.append(results.get())
            for r, unc_ms in fresh:
                link.tell_estimator(unc_ms)  # the frame's timestamp uncertainty
                comp.on_vision(r)
                link.note_weights(r)
            fresh.clear()
            if not link.ready or comp.odo is None:
                continue
            with stages("control"):
                pkts = comp.tick({"step": comp.counts["ticks"], "t_ns": int(round(comp.t * 1e9))})
            link.send(pkts)
            if len(comp.exposure_to_command_ms) > rts._n_e2c and link.tsync.locked:
                # wall: from the mapped exposure to the send, both in the autopilot's time
                t_exp = comp.t - comp.exposure_to_command_ms[-1] * 1e-3
                rts.e2c_wall_ms.append(1e3 * (link.tsync.to_ap(time.monotonic()) - t_exp))
            rts._n_e2c = len(comp.exposure_to_command_ms)
            if comp.t - last_state >= 0.1:
                last_state = comp.t
                if comp.recorder is not None:
                    st = comp.state().to_dict()
                    st["clock"] = link.latest_clock
                    comp.recorder.json("/companion/state", comp.t, st)
            if args.duration and comp.t >= args.duration:
                break
    finally:
        stop.set()
        if worker.is_alive():
            worker.join(timeout=2)
