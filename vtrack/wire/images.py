"""Image headers checked before any decode: bounded work on untrusted images.

:func:`header` reads a PNG's IHDR chunk or a JPEG's SOFn marker — nothing else is parsed
and nothing is decompressed — and returns width, height and channels.  :func:`check`
adds the bounds: at most ``max_bytes`` of encoded data and ``max_pixels`` pixels (default
4096 × 4096).  An 875 KB PNG that decodes to 30000 × 30000 is refused in microseconds,
before OpenCV would allocate gigabytes for it.

Anything that is not a PNG or a baseline/progressive JPEG with a frame header, or that is
truncated before its header ends, is refused: :class:`ImageRejected` (a ``ValueError``)
whose message is the reason to show.  Pure: bytes in, no I/O.
(:func:`one_opencv_thread`, the image work's thread setting shared by the vehicle and
the companion, is the one process setting here.)
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

__all__ = ["ImageHeader", "ImageRejected", "header", "check", "MAX_PIXELS", "MAX_BYTES",
           "one_opencv_thread"]

MAX_PIXELS = 4096 * 4096
MAX_BYTES = 64 * 2 ** 20
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG colour type -> channels (greyscale, RGB, palette, grey + alpha, RGBA)
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
# SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RSTn: markers without a length


class ImageRejected(ValueError):
    """An image refused before decoding; the message says why."""


@dataclass(frozen=True)
class ImageHeader:
    format: str  # "png" or "jpeg"
    width: int
    height: int
    channels: int

    @property
    def pixels(self) -> int:
        return self.width * self.height


def header(data: bytes) -> ImageHeader:
    """Width, height and channels from a PNG's IHDR or a JPEG's SOFn; raises ImageRejected."""
    data = memoryview(data) if not isinstance(data, memoryview) else data
    if bytes(data[:8]) == PNG_SIGNATURE:
        return _png(data)
    if bytes(data[:2]) == b"\xff\xd8":
        return _jpeg(data)
    raise ImageRejected("not a PNG or JPEG image")


def _png(d) -> ImageHeader:
    if len(d) < 33:
        raise ImageRejected("PNG truncated before its IHDR chunk ends")
    length, kind = struct.unpack(">I4s", d[8:16])
    if kind != b"IHDR" or length != 13:
        raise ImageRejected("PNG without an IHDR chunk first")
    w, h, depth, colour, comp, filt, inter = struct.unpack(">IIBBBBB", d[16:29])
    if not (0 < w < 2 ** 31 and 0 < h < 2 ** 31):
        raise ImageRejected(f"PNG of {w}×{h} pixels: invalid dimensions")
    if colour not in _PNG_CHANNELS or depth not in _PNG_DEPTHS[colour] or comp or filt \
            or inter > 1:
        raise ImageRejected(f"PNG with an invalid IHDR (colour type {colour}, depth {depth})")
    return ImageHeader("png", w, h, _PNG_CHANNELS[colour])


def _jpeg(d) -> ImageHeader:
    i, n = 2, len(d)
    while True:
        # markers may be preceded by fill bytes 0xFF
        if i >= n:
            raise ImageRejected("JPEG truncated before its frame header (SOFn)")
        if d[i] != 0xFF:
            raise ImageRejected(f"JPEG corrupt at byte {i}: expected a marker")
        while i < n and d[i] == 0xFF:
            i += 1
        if i >= n:
            raise ImageRejected("JPEG truncated before its frame header (SOFn)")
        m = d[i]
        i += 1
        if m in _STANDALONE:
            continue
        if m in (0xD8, 0xD9, 0xDA, 0x00):
            raise ImageRejected("JPEG without a frame header (SOFn) before its scan")
        if i + 2 > n:
            raise ImageRejected("JPEG truncated before its frame header (SOFn)")
        seg = (d[i] << 8) | d[i + 1]
        if seg < 2:
            raise ImageRejected(f"JPEG corrupt at byte {i}: segment length {seg}")
        if m in _SOF:
            if seg < 8 or i + 8 > n:
                raise ImageRejected("JPEG truncated in its frame header (SOFn)")
            h = (d[i + 3] << 8) | d[i + 4]
            w = (d[i + 5] << 8) | d[i + 6]
            comps = d[i + 7]
            if w == 0 or h == 0:
                # h = 0 (DNL-defined height) is legal but rare; refused: size unknown
                raise ImageRejected(f"JPEG of {w}×{h} pixels: invalid dimensions")
            if comps not in (1, 3, 4):
                raise ImageRejected(f"JPEG with {comps} components")
            return ImageHeader("jpeg", w, h, comps)
        i += seg


def check(data: bytes, max_pixels: int = MAX_PIXELS, max_bytes: int = MAX_BYTES,
          what: str = "image") -> ImageHeader:
    """The header of ``data`` if it is within bounds; else ImageRejected with the reason."""
    if len(data) > max_bytes:
        raise ImageRejected(f"{what} of {len(data)} bytes: over the {max_bytes}-byte bound")
    try:
        h = header(data)
    except ImageRejected as e:
        raise ImageRejected(f"{what}: {e}") from None
    if h.pixels > max_pixels:
        raise ImageRejected(f"{what} of {h.width}×{h.height} pixels: over the "
                            f"{max_pixels}-pixel bound")
    return h


def one_opencv_thread() -> None:
    """One OpenCV thread in this process unless ``OPENCV_FOR_THREADS_NUM`` says otherwise
    (the vehicle, and the companion in lockstep and real time).  The vehicle renders on a
    thread of its own beside the physics and the companion needs the other core: OpenCV's
    pool (a worker per core) only added CPU, ≈ 30 % on every warp, encode and decode
    (bench/render_encode.py's process CPU, 1 vs 2 threads).  The pixels are the same
    either way: OpenCV splits rows, not arithmetic (tests/test_opencv_threads.py).
    Here, not in wire/session.py: the standard-link companion runs without zenoh."""
    if "OPENCV_FOR_THREADS_NUM" not in os.environ:
        import cv2

        cv2.setNumThreads(1)
