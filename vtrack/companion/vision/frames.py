"""Frame decoding and sanity checks: JPEG bytes → a grey image, or a reason.

The companion works in grey: a colour frame is decoded straight to grey
(``IMREAD_GRAYSCALE`` skips the colour conversion's cost).
"""

from __future__ import annotations

import cv2
import numpy as np

from .result import Reason, VisionError

__all__ = ["decode_grey", "check_exposure"]

_SOI, _EOI = b"\xff\xd8", b"\xff\xd9"


def decode_grey(data: bytes, width: int | None = None, height: int | None = None,
                channels: int | None = None) -> np.ndarray:
    """Decode JPEG (or PNG) bytes to a grey uint8 image, checking size and channels
    against the frame's metadata when given.  Raises :class:`VisionError`.  An already
    decoded grey uint8 array (a video stream's frame: vtrack/companion/standard_link.py)
    is checked for its size and passed through."""
    if isinstance(data, np.ndarray):
        if data.ndim != 2 or data.dtype != np.uint8:
            raise VisionError(Reason.CHANNELS, f"array {data.shape} {data.dtype}, not grey uint8")
        img = data
    elif not data:
        raise VisionError(Reason.EMPTY)
    else:
        buf = np.frombuffer(data, np.uint8)
        if data[:2] == _SOI:
            if len(data) < 4 or data.rstrip(b"\x00")[-2:] != _EOI:
                raise VisionError(Reason.TRUNCATED, f"{len(data)} bytes, no end-of-image "
                                  "marker")
            if channels is not None:
                nc = _jpeg_components(data)
                if nc is not None and nc != channels:
                    raise VisionError(Reason.CHANNELS, f"JPEG has {nc} components, "
                                      f"metadata says {channels}")
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise VisionError(Reason.DECODE, f"{len(data)} bytes")
    if (width is not None and img.shape[1] != width) or \
            (height is not None and img.shape[0] != height):
        raise VisionError(Reason.SIZE, f"{img.shape[1]}×{img.shape[0]}, expected "
                                       f"{width}×{height}")
    return img


def _jpeg_components(data: bytes):
    """Number of colour components from the JPEG's SOF marker (None if not found)."""
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return data[i + 9] if i + 9 < n else None
        i += 2 + seg
    return None


def check_exposure(img: np.ndarray, min_std: float = 3.0, sat_level: int = 250,
                   sat_fraction: float = 0.6) -> None:
    """A blank (no contrast) or saturated (mostly clipped) image carries no pattern."""
    small = np.ascontiguousarray(img[::8, ::8])
    clipped = np.count_nonzero(small >= sat_level) / small.size
    if clipped > sat_fraction:
        raise VisionError(Reason.SATURATED, f"{100 * clipped:.0f}% of pixels clipped")
    sd = float(cv2.meanStdDev(small)[1][0, 0])  # NumPy's std to ~1e-12, 10× cheaper
    if sd < min_std:
        raise VisionError(Reason.BLANK, f"contrast σ = {sd:.1f} DN")
