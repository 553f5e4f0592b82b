"""Desired image sequences for trajectory tracking (Appendix I): loading and validation.

Two sources are accepted:
- a flight log: a run folder holding ``flight.mcap`` or the ``.mcap`` itself; frames from
  ``/camera/image`` with their ``/camera/meta`` (exposure time, intrinsics);
- a folder from anywhere: ``index.csv`` with a header ``t_s,file`` (time in seconds,
  strictly increasing; image path relative to the folder, PNG or JPEG) and the camera's
  intrinsics as an OpenCV calibration file ``intrinsics.yaml`` (or ``.yml``/``.json``).

Every problem is a :class:`SequenceError` naming the file and the row.

**Measurement cache** (:func:`desired_track_cached`, docs/TRACKING.md): measuring every
desired frame against F* at ``sequence load`` takes seconds (≈ 1,950 frames of a
track-circle recording).  Its result is kept beside the sequence (``<log
stem>.desired-cache.npz`` beside the ``.mcap``, ``desired-cache.npz`` in a folder
sequence), keyed by a hash of the sequence's content (times, intrinsics, every image's
bytes), of the measuring vision (its parameters and F*: ``GroundVision.cache_key``) and
of the measurement's code (:data:`MEASURE_VERSION`, the sources of this package,
OpenCV's and NumPy's versions).  A key that differs, a damaged or unreadable file: it is
measured again and the file replaced; a folder that cannot be written to: measured
every time, as before.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["SequenceError", "DesiredSequence", "load_sequence", "DesiredTrack", "desired_track",
           "desired_track_cached", "cache_path", "cache_file", "measurement_key", "MEASURE_VERSION"]

#: bump when desired_track's or GroundVision's results change in a way the hash of the
#: package's sources would not show (a dependency's behaviour, say)
MEASURE_VERSION = 1
CACHE_SUFFIX = "desired-cache.npz"

INTRINSICS_NAMES = ("intrinsics.yaml", "intrinsics.yml", "intrinsics.json")


class SequenceError(ValueError):
    pass


@dataclass
class DesiredSequence:
    source: str
    t_s: np.ndarray  # (N,) seconds from the sequence's start
    A: np.ndarray  # 3×3 intrinsics
    size: tuple  # (width, height)
    images: list = field(repr=False, default_factory=list)  # paths (folder) or JPEG bytes (log)
    # the .mcap or folder it was loaded from (where its measurement cache lives); None:
    # built in memory, never cached
    origin: str | None = None

    def __len__(self):
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0


def load_sequence(path) -> DesiredSequence:
    p = Path(path)
    if not p.exists():
        raise SequenceError(f"{p}: no such file or folder")
    if p.is_dir() and (p / "flight.mcap").is_file():
        return _from_log(p / "flight.mcap")
    if p.is_file() and p.suffix == ".mcap":
        return _from_log(p)
    if p.is_dir():
        return _from_folder(p)
    raise SequenceError(f"{p}: expected a flight log (.mcap or a run folder) or a folder "
                        "with index.csv, the images and intrinsics.yaml")


def _from_log(path: Path) -> DesiredSequence:
    from vtrack.logs.reader import messages

    metas, images = [], []
    try:
        for topic, _t, obj in messages(path, topics=["/camera/image", "/camera/meta"]):
            (images if topic == "/camera/image" else metas).append(
                obj["raw"] if topic == "/camera/image" else obj)
    except Exception as e:  # mcap raises several kinds for a damaged file
        raise SequenceError(f"{path}: not a readable flight log ({type(e).__name__}: {e})") \
            from None
    if len(images) < 2 or len(metas) != len(images):
        raise SequenceError(f"{path}: {len(images)} camera frames with {len(metas)} "
                            "metadata records; a sequence needs at least 2 of each")
    t = np.array([m["t_exposure_s"] for m in metas], dtype=float)
    if np.any(np.diff(t) <= 0):
        raise SequenceError(f"{path}: frame times are not increasing")
    m0 = metas[0]
    A = np.array([[m0["fx"], 0.0, m0["cx"]], [0.0, m0["fy"], m0["cy"]], [0.0, 0.0, 1.0]])
    return DesiredSequence(str(path), t - t[0], A, (m0["width"], m0["height"]), images,
                           origin=str(Path(path).resolve()))


def _from_folder(folder: Path) -> DesiredSequence:
    import cv2

    from vtrack.companion.vision.reference import load_intrinsics
    from vtrack.companion.vision.result import VisionError

    index = folder / "index.csv"
    if not index.is_file():
        raise SequenceError(f"{folder}: index.csv missing (header t_s,file; one row per image)")
    intr = next((folder / n for n in INTRINSICS_NAMES if (folder / n).is_file()), None)
    if intr is None:
        raise SequenceError(f"{folder}: intrinsics missing (one of {', '.join(INTRINSICS_NAMES)},"
                            " an OpenCV calibration file)")
    try:
        A, _dist, size = load_intrinsics(intr)
    except VisionError as e:
        raise SequenceError(f"{intr}: {e}") from None
    with open(index, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or [c.strip() for c in rows[0][:2]] != ["t_s", "file"]:
        raise SequenceError(f"{index}: the first line must be the header t_s,file")
    times, files = [], []
    for n, row in enumerate(rows[1:], start=2):
        if not row or not "".join(row).strip():
            continue
        if len(row) < 2:
            raise SequenceError(f"{index} line {n}: expected t_s,file")
        try:
            t = float(row[0])
        except ValueError:
            raise SequenceError(f"{index} line {n}: time {row[0]!r} is not a number") from None
        if not np.isfinite(t):
            raise SequenceError(f"{index} line {n}: time {row[0]!r} is not finite")
        if times and t <= times[-1]:
            raise SequenceError(f"{index} line {n}: time {t:g} s is out of order (after "
                                f"{times[-1]:g} s; times must increase)")
        img_path = folder / row[1].strip()
        if not img_path.is_file():
            raise SequenceError(f"{index} line {n}: frame {row[1].strip()!r} missing")
        img = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SequenceError(f"{img_path}: unreadable image (expected PNG or JPEG)")
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise SequenceError(f"{img_path}: {img.shape[1]}×{img.shape[0]}, the intrinsics "
                                f"say {size[0]}×{size[1]}")
        times.append(t)
        files.append(str(img_path))
    if len(times) < 2:
        raise SequenceError(f"{index}: {len(times)} frames; a sequence needs at least 2")
    t = np.array(times)
    return DesiredSequence(str(folder), t - t[0], A, tuple(size), files,
                           origin=str(Path(folder).resolve()))


@dataclass
class DesiredTrack:
    """R̄_d(t) and x̄_dh(t) (79), (86) of a desired sequence, measured frame by frame
    against the reference F*, and how they are read "now".

    The control loop runs at 100 Hz or more and the sequence was recorded at the camera's
    rate (30 Hz), at other instants: :meth:`at` interpolates between the two frames that
    bracket t (R̄_d along the geodesic, x̄_dh linearly) instead of taking the nearest
    frame, because a desired signal that steps 30 times a second is a step in e_θ and
    e_p each time, which the seed's torque law turns into kicks (the lesson of the
    leader rung's 30 Hz measurements).  Before the first frame and after the last the
    end poses are held (the tracker then hovers at the path's end)."""

    t_s: np.ndarray  # (N,) from the sequence's start
    R_bar_d: np.ndarray  # (N,3,3)
    xbar_dh: np.ndarray  # (N,3)
    dropped: int = 0  # frames vision could not measure (left out)
    cached: bool = False  # read from the measurement cache (desired_track_cached)

    def at(self, t: float):
        from vtrack.geometry.so3 import exp_so3, log_so3

        ts = self.t_s
        if t <= ts[0]:
            return self.R_bar_d[0], self.xbar_dh[0]
        if t >= ts[-1]:
            return self.R_bar_d[-1], self.xbar_dh[-1]
        k = int(np.searchsorted(ts, t) - 1)
        a = (t - ts[k]) / (ts[k + 1] - ts[k])
        R0, R1 = self.R_bar_d[k], self.R_bar_d[k + 1]
        R = exp_so3(a * log_so3(R1 @ R0.T)) @ R0
        return R, (1 - a) * self.xbar_dh[k] + a * self.xbar_dh[k + 1]

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])


def desired_track(seq: DesiredSequence, vision) -> DesiredTrack:
    """Measure every frame of ``seq`` with ``vision`` (a GroundVision on the reference F*);
    frames it cannot measure are left out.  Raises SequenceError if fewer than 2 remain.

    The frames are measured in time order, so a tracking GroundVision follows the markers
    from one desired frame to the next (a recorded sequence is one continuous flight) and
    runs a full detection only where tracking fails: 3.4x less time than detecting in
    every frame on a 900-frame recording (bench/ground_vision.py --sequence).  Its tracking state is cleared
    before and after, so the live frames that follow start from a full detection."""
    import cv2

    reset = getattr(vision, "reset", lambda: None)
    reset()
    ts, Rs, xs = [], [], []
    A = seq.A
    try:
        for t, im in zip(seq.t_s, seq.images):
            if isinstance(im, (bytes, bytearray)):
                img = cv2.imdecode(np.frombuffer(im, np.uint8), cv2.IMREAD_GRAYSCALE)
            else:
                img = cv2.imread(str(im), cv2.IMREAD_GRAYSCALE)
            try:
                r = vision.process_image(img, A)
            except Exception:  # VisionError and friends: this frame is left out
                reset()
                continue
            if r.ok:
                ts.append(float(t))
                Rs.append(r.R_bar)
                xs.append(r.xbar_h)
    finally:
        reset()
    if len(ts) < 2:
        raise SequenceError(f"{seq.source}: only {len(ts)} of {len(seq)} frames share markers "
                            "with the reference image")
    return DesiredTrack(np.array(ts), np.array(Rs), np.array(xs), len(seq) - len(ts))


# ------------------------------------------------------------------ measurement cache
def cache_file(origin) -> Path:
    """The measurement cache of the sequence at ``origin`` (a ``.mcap``, a run folder
    holding ``flight.mcap``, or a folder sequence): beside the ``.mcap`` (``flight.mcap``
    → ``flight.desired-cache.npz``) or inside the folder."""
    o = Path(origin)
    if o.is_dir() and (o / "flight.mcap").is_file():
        o = o / "flight.mcap"
    return o.with_name(f"{o.stem}.{CACHE_SUFFIX}") if o.suffix == ".mcap" else o / CACHE_SUFFIX


def cache_path(seq: DesiredSequence) -> Path | None:
    """Where ``seq``'s measurement cache lives (:func:`cache_file`); None for an
    in-memory sequence."""
    return cache_file(seq.origin) if seq.origin else None


def _code_hash() -> str:
    """The measurement's code: MEASURE_VERSION, this package's sources, OpenCV, NumPy."""
    import hashlib

    import cv2

    h = hashlib.blake2b(digest_size=16)
    h.update(f"{MEASURE_VERSION}|{cv2.__version__}|{np.__version__}".encode())
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def measurement_key(seq: DesiredSequence, vision) -> str | None:
    """The cache key of measuring ``seq`` with ``vision``: a hex digest of the sequence's
    content, the vision's ``cache_key()`` and the code (None: ``vision`` has no key, or an
    image cannot be read: not cached)."""
    import hashlib

    key = getattr(vision, "cache_key", None)
    if key is None:
        return None
    h = hashlib.blake2b(digest_size=20)
    h.update(_code_hash().encode())
    h.update(key())
    h.update(np.ascontiguousarray(seq.t_s, float).tobytes())
    h.update(np.ascontiguousarray(seq.A, float).tobytes())
    h.update(repr(tuple(seq.size)).encode())
    for im in seq.images:
        try:
            b = bytes(im) if isinstance(im, (bytes, bytearray, memoryview)) else \
                Path(im).read_bytes()
        except OSError:
            return None
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


def _read_cache(path: Path, key: str) -> DesiredTrack | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            t, R, x, dropped = z["t_s"], z["R_bar_d"], z["xbar_dh"], int(z["dropped"])
    except Exception:  # missing, truncated, not an npz, a field missing: measure again
        return None
    n = len(t)
    if n < 2 or R.shape != (n, 3, 3) or x.shape != (n, 3) or not (
            np.all(np.isfinite(t)) and np.all(np.isfinite(R)) and np.all(np.isfinite(x))):
        return None
    return DesiredTrack(t.astype(float), R.astype(float), x.astype(float), dropped, cached=True)


def _write_cache(path: Path, key: str, d: DesiredTrack) -> bool:
    """Atomically (a temporary file renamed); False if the folder cannot be written."""
    import os
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(prefix=".desired-", suffix=".npz", dir=path.parent)
    except OSError:
        return False
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, key=np.array(key), t_s=d.t_s, R_bar_d=d.R_bar_d, xbar_dh=d.xbar_dh,
                     dropped=np.array(d.dropped))
        os.chmod(tmp, 0o644)  # as the log beside it (mkstemp makes it 0600)
        os.replace(tmp, path)
        return True
    except OSError:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        return False


def desired_track_cached(seq: DesiredSequence, vision) -> DesiredTrack:
    """:func:`desired_track`, read from the sequence's measurement cache when its key
    matches (``cached`` True), else measured and the cache (re)written.  The same arrays
    either way (saved and read as float64)."""
    path = cache_path(seq)
    key = measurement_key(seq, vision) if path is not None else None
    if key is not None:
        d = _read_cache(path, key)
        if d is not None:
            return d
    d = desired_track(seq, vision)
    if key is not None:
        _write_cache(path, key, d)
    return d
