"""Image headers checked before any decode (vtrack/wire/images.py), and their use: the
companion refuses a decompression bomb as a reference in milliseconds, and drops an
oversized camera frame, without decoding either."""

import struct
import time
import zlib

import cv2
import numpy as np
import pytest

from vtrack.wire import images


def _chunk(t, d):
    return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)


def png_bomb(w=30000, h=30000) -> bytes:
    """A real PNG of w×h grey zeros (≈ 875 KB for 30000²): identical deflate blocks
    repeated (a full flush resets the compressor), the Adler-32 of the whole computed."""
    block = (b"\x00" * (w + 1)) * 100
    co = zlib.compressobj(9)
    first = co.compress(block) + co.flush(zlib.Z_FULL_FLUSH)
    rep = co.compress(block) + co.flush(zlib.Z_FULL_FLUSH)
    n = h // 100
    ad = 1
    for _ in range(n):
        ad = zlib.adler32(block, ad)
    body = first + rep * (n - 1) + co.flush(zlib.Z_FINISH)
    body = body[:-4] + struct.pack(">I", ad)
    return (images.PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", body) + _chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def bomb():
    return png_bomb()


def test_png_and_jpeg_headers_give_size_and_channels():
    grey = np.zeros((48, 64), np.uint8)
    colour = np.zeros((48, 64, 3), np.uint8)
    for img, ch in ((grey, 1), (colour, 3)):
        for ext, fmt in ((".png", "png"), (".jpg", "jpeg")):
            ok, buf = cv2.imencode(ext, img)
            h = images.header(buf.tobytes())
            assert (h.format, h.width, h.height, h.channels) == (fmt, 64, 48, ch)
    ok, buf = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert images.header(buf.tobytes()).width == 64


@pytest.mark.parametrize("data,why", [
    (b"", "not a PNG or JPEG"),
    (b"GIF89a" + b"\0" * 40, "not a PNG or JPEG"),
    (images.PNG_SIGNATURE + b"\0\0\0\x0dIHDR", "truncated"),
    (images.PNG_SIGNATURE + _chunk(b"IDAT", b"\0" * 13), "without an IHDR"),
    (images.PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", 0, 5, 8, 0, 0, 0, 0)),
     "invalid dimensions"),
    (images.PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", 5, 5, 7, 0, 0, 0, 0)),
     "invalid IHDR"),
    (b"\xff\xd8", "truncated"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF", "truncated"),
    (b"\xff\xd8\xff\xda\x00\x08", "without a frame header"),
    (b"\xff\xd8\x00\x00", "corrupt"),
    (b"\xff\xd8\xff\xc0\x00\x11\x08\x00\x00\x00\x10\x01", "invalid dimensions"),
])
def test_anything_else_or_truncated_is_refused(data, why):
    with pytest.raises(images.ImageRejected, match=why):
        images.header(data)


def test_bounds_on_pixels_and_bytes():
    ok, buf = cv2.imencode(".png", np.zeros((100, 100), np.uint8))
    assert images.check(buf.tobytes()).pixels == 10000
    with pytest.raises(images.ImageRejected, match="pixel bound"):
        images.check(buf.tobytes(), max_pixels=9999)
    with pytest.raises(images.ImageRejected, match="byte bound"):
        images.check(buf.tobytes(), max_bytes=10)
    # every truncation of a valid header is refused, never an IndexError
    for data in (buf.tobytes(), cv2.imencode(".jpg", np.zeros((9, 9), np.uint8))[1].tobytes()):
        head_end = 33 if data[:1] == b"\x89" else data.index(b"\xff\xc0") + 10
        for n in range(head_end):
            with pytest.raises(images.ImageRejected):
                images.header(data[:n])


def test_the_bomb_is_refused_by_its_header_in_milliseconds(bomb):
    assert 800_000 < len(bomb) < 950_000
    t0 = time.perf_counter()
    with pytest.raises(images.ImageRejected, match="30000×30000"):
        images.check(bomb)
    print(f"bomb ({len(bomb)} B) refused by header in {1e3 * (time.perf_counter() - t0):.3f} ms")


def test_the_companion_refuses_the_bomb_as_reference_and_an_oversized_frame(bomb):
    from vtrack import config as scenario
    from vtrack.companion.config import CompanionConfig
    from vtrack.companion.core import Companion
    from vtrack.wire.frame_meta import FrameMeta  # noqa: F401 (the type fed below)

    sc = scenario.load("leader-follow")
    c = Companion(sc, None, CompanionConfig.from_scenario(sc))
    t0 = time.perf_counter()
    r = c.command("reference.load", {"intrinsics": "x"}, bomb)
    ms = 1e3 * (time.perf_counter() - t0)
    print(f"companion refused the bomb reference in {ms:.2f} ms: {r.reason}")
    assert not r.ok and "30000×30000" in r.reason and "pixel bound" in r.reason
    assert c.ref is None

    class Meta:
        t_exposure_s, width, height = 0.0, 30000, 30000

        def to_json(self):
            return "{}"
    c.feed_frame(bomb, Meta())
    assert c.counts["frames_in"] == 1 and c.last_frame is None


def test_gcs_refuses_the_bomb_before_decoding(bomb, tmp_path):
    from vtrack.gcs.client import GcsError, upload_reference_args

    (tmp_path / "bomb.png").write_bytes(bomb)
    (tmp_path / "bomb.yaml").write_text("%YAML:1.0\n")
    with pytest.raises(GcsError, match="pixel bound"):
        upload_reference_args(str(tmp_path / "bomb.png"), str(tmp_path / "bomb.yaml"))
