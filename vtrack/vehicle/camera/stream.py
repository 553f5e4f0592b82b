"""Live video: the simulated camera as an H.264 RTP stream over UDP (RFC 6184).

``VideoStreamer`` takes frames as NumPy arrays (grey ``(H, W)`` / ``(H, W, 1)`` or BGR
``(H, W, 3)``, uint8) or as the camera's JPEG bytes, each with its sim time of exposure,
encodes them with FFmpeg's libx264 (PyAV's bundled FFmpeg: ``preset=ultrafast``,
``tune=zerolatency``, baseline profile, no B-frames, an IDR every ``gop`` frames with
SPS/PPS repeated in-band, so a viewer can join at any time) and sends them as RTP to one
destination, by default ``127.0.0.1:5600`` (where QGroundControl listens).

- **Never blocks its caller.**  ``push()`` / ``push_jpeg()`` put the frame in a bounded
  queue (``queue_size``, default 2) and return at once; when the queue is full the *oldest*
  frame is dropped and counted.  Encoding, packetizing and sending run in the streamer's
  own thread (FFmpeg releases the GIL while it encodes, and ``cv2.imdecode`` while it
  decodes a JPEG), so the vehicle's lockstep loop never waits for it.
- **About ``max_wall_fps`` frames per wall-clock second at most** (default: ``fps``;
  a token bucket, 10 % headroom, bursts of 4) are queued, the others skipped and counted
  (``rate_limited``): a simulation running faster
  than real time (``--clock free`` or a fast lockstep) does not make the encoder take more
  than a live view's share of a core.
- **RTP clock from sim time**: the RTP timestamp is ``ts_base + round(t · 90000)`` (mod
  2³²), ``t`` the frame's sim time of exposure; a frame whose time does not advance is sent
  one tick later than the previous one.  Payload type 96, one random SSRC per streamer.
- **Packetization (RFC 6184, packetization-mode=1)**: a NAL unit that fits in ``mtu``
  bytes goes as a single-NAL-unit packet, a bigger one as FU-A fragments; the marker bit
  is set on the last packet of each access unit (frame).  Access unit delimiters are not
  sent.  :meth:`VideoStreamer.sdp` is the matching SDP description (``write_sdp`` writes
  it) for ffplay / VLC / GStreamer.
- **Closed by default**: nothing is sent unless a streamer is started; the socket only
  sends (it is bound to 127.0.0.1 when the destination is a loopback address, and never
  read); the route to the destination is checked at ``start()``: an address that cannot
  be used raises :class:`VideoStreamError` with one line naming it.
- **Counters** (``stats()``): frames in, encoded, dropped (queue full), undecodable
  (a JPEG that does not decode, e.g. SIM_CAM_FAIL=2), packets and bytes sent, send
  errors (a route gone, no buffer space; nobody listening is no error: UDP, as a
  network camera's stream, goes on regardless).

PyAV is an optional dependency (``pip install 'vtrack[video]'``): it is imported when a
streamer is created, never when this module is.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import struct
import threading
import time
from collections import deque
from fractions import Fraction

import numpy as np

__all__ = ["VideoStreamer", "VideoStreamError", "parse_video_url", "split_annexb",
           "rtp_packets", "wait_idle", "DEFAULT_DEST", "RTP_CLOCK_HZ"]

DEFAULT_DEST = ("127.0.0.1", 5600)
RTP_CLOCK_HZ = 90000
PAYLOAD_TYPE = 96
NAL_AUD, NAL_FU_A = 9, 28

# Full-range grey (0..255, what the renderer makes) to limited-range luma (16..235, what
# H.264 decoders assume without a VUI range flag), as swscale does for BGR input.
_Y_LUT = np.round(16.0 + np.arange(256) * (219.0 / 255.0)).astype(np.uint8)


class VideoStreamError(RuntimeError):
    """The stream cannot be set up (bad address, unusable port, no encoder)."""


def parse_video_url(s: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` (or ``HOST:PORT``) → (host, port); ValueError with the reason."""
    rest = s[len("udp://"):] if s.startswith("udp://") else s
    if "://" in rest:
        raise ValueError(f"expected udp://HOST:PORT, got {s!r} (only RTP over UDP is sent)")
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected udp://HOST:PORT with a port 1-65535, got {s!r}")
    return host, int(port)


def split_annexb(data: bytes) -> list[bytes]:
    """NAL units of an Annex B byte stream (start codes 00 00 01 / 00 00 00 01 removed,
    trailing zero bytes stripped)."""
    out = []
    i = data.find(b"\x00\x00\x01")
    while i >= 0:
        start = i + 3
        j = data.find(b"\x00\x00\x01", start)
        nal = data[start:j if j >= 0 else len(data)].rstrip(b"\x00")
        if nal:
            out.append(nal)
        i = j
    return out


def rtp_packets(nals: list[bytes], seq: int, ts: int, ssrc: int, mtu: int = 1400,
                pt: int = PAYLOAD_TYPE) -> tuple[list[bytes], int]:
    """RTP packets (RFC 6184, non-interleaved mode) carrying one access unit's NAL units;
    returns (packets, next sequence number).  ``mtu`` bounds the RTP payload."""
    nals = [n for n in nals if (n[0] & 0x1F) != NAL_AUD]
    pkts: list[bytes] = []
    ts &= 0xFFFFFFFF

    def header(marker: bool) -> bytes:
        nonlocal seq
        h = struct.pack("!BBHII", 0x80, (0x80 if marker else 0) | pt, seq & 0xFFFF, ts, ssrc)
        seq = (seq + 1) & 0xFFFF
        return h

    for k, nal in enumerate(nals):
        last_nal = k == len(nals) - 1
        if len(nal) <= mtu:
            pkts.append(header(last_nal) + nal)
            continue
        ind = (nal[0] & 0xE0) | NAL_FU_A
        typ = nal[0] & 0x1F
        body = memoryview(nal)[1:]
        step = mtu - 2
        for off in range(0, len(body), step):
            first, end = off == 0, off + step >= len(body)
            fu_h = (0x80 if first else 0) | (0x40 if end else 0) | typ
            pkts.append(header(last_nal and end) + bytes((ind, fu_h)) + body[off:off + step])
    return pkts, seq


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


class VideoStreamer:
    """H.264 over RTP/UDP to ``dest``; ``start()``, ``push(img, t)``, ``stop()``."""

    def __init__(self, width: int, height: int, *, fps: float = 30.0,
                 dest: tuple[str, int] = DEFAULT_DEST, queue_size: int = 2, gop: int = 15,
                 crf: int = 23, max_bitrate: int = 4_000_000, threads: int = 1,
                 mtu: int = 1400, ssrc: int | None = None, ts_base: int | None = None,
                 max_wall_fps: float | None = -1.0):
        if width < 16 or height < 16:
            raise ValueError(f"frame size {width}x{height} too small")
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        if not 0 < int(dest[1]) < 65536:
            raise ValueError(f"video destination port {dest[1]} out of range 1-65535")
        if not 100 <= mtu <= 65000:
            raise ValueError(f"mtu {mtu} out of range 100..65000")
        # yuv420p needs even sizes: an odd last row / column is cut off
        self.width, self.height = width - width % 2, height - height % 2
        self.fps = float(fps)
        self.dest = (str(dest[0]), int(dest[1]))
        self.gop, self.crf, self.max_bitrate, self.threads = int(gop), int(crf), \
            int(max_bitrate), int(threads)
        self.mtu = mtu
        # at most this many frames per wall-clock second are queued (default: fps), so a
        # sim running faster than real time does not make the encoder eat a core; None: all
        if max_wall_fps is not None and max_wall_fps < 0:
            max_wall_fps = self.fps
        # a token bucket: 10 % over the rate on average, bursts of 4 (a real-time loop that
        # catches up after a stall is not decimated)
        self._rate = 1.1 * max_wall_fps if max_wall_fps else 0.0
        self._burst = 4.0
        self._credit, self._t_credit = self._burst, None
        rnd = struct.unpack("!II", os.urandom(8))
        self.ssrc = rnd[0] if ssrc is None else ssrc & 0xFFFFFFFF
        self.ts_base = rnd[1] if ts_base is None else ts_base & 0xFFFFFFFF
        self._seq = rnd[0] & 0xFFFF
        self._q: deque = deque()
        self._qmax = queue_size
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._cc = None
        self._yuv = np.empty((self.height * 3 // 2, self.width), np.uint8)
        self._yuv[self.height:] = 128
        self._last_pts = None
        self._busy = False  # the thread holds a frame it has taken off the queue
        self.frames_in = self.encoded = self.dropped = self.undecodable = 0
        self.discarded = 0  # still queued at stop()
        self.rate_limited = 0  # pushed sooner than 1/max_wall_fps of wall time: not queued
        self.packets_sent = self.bytes_sent = self.send_errors = 0
        self.keyframes = 0
        self.t_first = self.t_last = None  # sim times of the first / last frame encoded
        self.error: str | None = None  # why the encoder thread stopped, if it did

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "VideoStreamer":
        if self._thread is not None:
            return self
        self._open_socket()
        try:
            self._open_encoder()
        except Exception:
            self._sock.close()
            self._sock = None
            raise
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="video-stream", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0):
        """Stop the thread (frames still queued are discarded, and counted so), flush the
        encoder, close the socket."""
        th = self._thread
        if th is None:
            return
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        th.join(timeout)
        self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._cc = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _open_socket(self):
        host, port = self.dest
        url = f"udp://{host}:{port}"
        try:
            infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError, OverflowError) as e:
            raise VideoStreamError(f"video: cannot send to {url}: {e}") from None
        family, _, _, _, addr = infos[0]
        # sendto on an unconnected socket: a viewer that is not there yet (ICMP port
        # unreachable) makes no error, and no packet is lost once it is there
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if _is_loopback(addr[0]):
                sock.bind(("::1" if family == socket.AF_INET6 else "127.0.0.1", 0))
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.connect(addr)  # checks the route now, without sending anything
        except OSError as e:
            sock.close()
            raise VideoStreamError(f"video: cannot send to {url}: {e.strerror or e}") from None
        self._sock, self._addr = sock, addr

    def _open_encoder(self):
        try:
            import av
        except ImportError:
            raise VideoStreamError("video: PyAV is not installed "
                                   "(pip install 'vtrack[video]')") from None
        try:
            cc = av.CodecContext.create("libx264", "w")
        except Exception as e:
            raise VideoStreamError(f"video: no libx264 encoder in PyAV's FFmpeg: {e}") from None
        cc.width, cc.height = self.width, self.height
        cc.pix_fmt = "yuv420p"
        cc.time_base = Fraction(1, RTP_CLOCK_HZ)
        cc.framerate = Fraction(self.fps).limit_denominator(1001)
        cc.gop_size = self.gop
        cc.max_b_frames = 0
        cc.thread_count = self.threads
        buf = max(self.max_bitrate // max(1, int(self.fps)) * 4, 200_000)
        cc.options = {"preset": "ultrafast", "tune": "zerolatency", "profile": "baseline",
                      "crf": str(self.crf), "maxrate": str(self.max_bitrate),
                      "bufsize": str(buf),
                      "x264-params": f"keyint={self.gop}:min-keyint={self.gop}:scenecut=0:"
                                     "repeat-headers=1:aud=0"}
        cc.open()
        self._cc = cc
        self._av = av

    # ------------------------------------------------------------------ input (never blocks)
    def push(self, img: np.ndarray, t: float) -> bool:
        """Queue a frame (grey or BGR uint8) exposed at sim time ``t``.  Returns False if
        the streamer is not running (the frame is ignored)."""
        return self._put(("img", img, float(t)))

    def push_jpeg(self, jpeg: bytes, t: float) -> bool:
        """Queue the camera's JPEG bytes; decoded in the streamer's thread."""
        return self._put(("jpeg", jpeg, float(t)))

    def _put(self, item) -> bool:
        if self._thread is None:
            return False
        if self._rate:
            now = time.monotonic()
            if self._t_credit is not None:
                self._credit = min(self._burst,
                                   self._credit + (now - self._t_credit) * self._rate)
            self._t_credit = now
            if self._credit < 1.0:
                with self._cv:
                    self.frames_in += 1
                    self.rate_limited += 1
                return True
            self._credit -= 1.0
        with self._cv:
            self.frames_in += 1
            if len(self._q) >= self._qmax:
                self._q.popleft()  # the oldest goes: a live view wants the newest
                self.dropped += 1
            self._q.append(item)
            self._cv.notify()
        return True

    # ------------------------------------------------------------------ the thread
    def _run(self):
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait()
                if self._stop:
                    self.discarded += len(self._q)
                    self._q.clear()
                    break
                kind, data, t = self._q.popleft()
                self._busy = True
            try:
                img = self._decode_jpeg(data) if kind == "jpeg" else data
                if img is None:
                    self.undecodable += 1
                    continue
                self.encode_send(img, t)
            except Exception as e:  # never take the vehicle down with the video
                self.error = f"{type(e).__name__}: {e}"
                break
            finally:
                self._busy = False
        try:
            self._flush()
        except Exception:
            pass

    @staticmethod
    def _decode_jpeg(data: bytes):
        import cv2
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)

    def _to_frame(self, img: np.ndarray):
        h, w = self.height, self.width
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[..., 0]
        if img.shape[0] < h or img.shape[1] < w or img.dtype != np.uint8:
            raise ValueError(f"frame {img.shape} {img.dtype} does not match {w}x{h} uint8")
        if img.ndim == 2:
            np.take(_Y_LUT, img[:h, :w], out=self._yuv[:h])
            return self._av.VideoFrame.from_ndarray(self._yuv, format="yuv420p")
        fr = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(img[:h, :w, :3]),
                                              format="bgr24")
        return fr.reformat(format="yuv420p")

    def encode_send(self, img: np.ndarray, t: float) -> int:
        """Encode one frame and send its packets now (what the thread does for each
        queued frame; public for the bench).  Returns the number of RTP packets sent."""
        fr = self._to_frame(img)
        pts = int(round(t * RTP_CLOCK_HZ))
        if self._last_pts is not None and pts <= self._last_pts:
            pts = self._last_pts + 1
        self._last_pts = pts
        fr.pts = pts
        fr.time_base = self._cc.time_base
        n = self._send(self._cc.encode(fr))
        self.encoded += 1
        if self.t_first is None:
            self.t_first = t
        self.t_last = t
        return n

    def _flush(self):
        if self._cc is not None and self._sock is not None:
            self._send(self._cc.encode(None))

    def _send(self, packets) -> int:
        n = 0
        for p in packets:
            if p.is_keyframe:
                self.keyframes += 1
            ts = self.ts_base + int(p.pts)
            rtp, self._seq = rtp_packets(split_annexb(bytes(p)), self._seq, ts, self.ssrc,
                                         self.mtu)
            for d in rtp:
                try:
                    self._sock.sendto(d, self._addr)
                    self.packets_sent += 1
                    self.bytes_sent += len(d)
                except OSError:  # e.g. ENOBUFS, a route gone: count it and keep streaming
                    self.send_errors += 1
            n += len(rtp)
        return n

    # ------------------------------------------------------------------ reporting
    def bitrate(self) -> int:
        """Bits per second of sim time sent so far (0 before two frames)."""
        if self.t_first is None or self.t_last is None or self.t_last <= self.t_first:
            return 0
        return int(self.bytes_sent * 8 / (self.t_last - self.t_first))

    def stats(self) -> dict:
        return {"frames_in": self.frames_in, "encoded": self.encoded, "dropped": self.dropped,
                "undecodable": self.undecodable, "discarded": self.discarded,
                "rate_limited": self.rate_limited,
                "keyframes": self.keyframes,
                "packets_sent": self.packets_sent, "bytes_sent": self.bytes_sent,
                "send_errors": self.send_errors, "queued": len(self._q),
                "bitrate_bps": self.bitrate(), "error": self.error,
                "t_first": self.t_first, "t_last": self.t_last}

    def url(self) -> str:
        return f"udp://{self.dest[0]}:{self.dest[1]}"

    def sdp(self, name: str = "vtrack camera") -> str:
        """SDP for a receiver on the destination host: ``ffplay -protocol_whitelist
        file,udp,rtp -i stream.sdp``, VLC, GStreamer's ``sdpdemux``."""
        host, port = self.dest
        ip6 = ":" in host
        return "\r\n".join([
            "v=0",
            f"o=- {self.ssrc} 1 IN {'IP6' if ip6 else 'IP4'} {host}",
            f"s={name}",
            f"c=IN {'IP6' if ip6 else 'IP4'} {host}",
            "t=0 0",
            f"m=video {port} RTP/AVP {PAYLOAD_TYPE}",
            f"a=rtpmap:{PAYLOAD_TYPE} H264/{RTP_CLOCK_HZ}",
            f"a=fmtp:{PAYLOAD_TYPE} packetization-mode=1",
            f"a=framerate:{self.fps:g}",
            "",
        ])

    def write_sdp(self, path, name: str = "vtrack camera") -> str:
        with open(path, "w", newline="") as f:
            f.write(self.sdp(name))
        return str(path)


def wait_idle(streamer: VideoStreamer, timeout: float = 10.0) -> bool:
    """Wait until the queue is empty (tests and benches; the vehicle never calls this)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with streamer._cv:
            if not streamer._q and not streamer._busy:
                return True
        time.sleep(0.002)
    return False
