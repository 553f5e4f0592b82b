"""The companion's command API: the queryable ``<fleet>/vehicle/<sysid>/companion/command``.

A request is a :class:`vtrack.wire.records.CompanionCommand` (validated there: a malformed
one is refused with its reason), the answer a :class:`~vtrack.wire.records.CompanionReply`.
:data:`TABLE` maps each name of :data:`vtrack.wire.records.COMMANDS` to its handler;
:func:`dispatch` serves one, logs it (``/companion/command``, with its reply) and never
raises.  docs/MAVLINK.md lists the commands with their arguments and replies.

**Bounded work.**  The heavy commands (:data:`HEAVY`: ``reference.load``,
``sequence.load``) are split in two: :func:`prepare` does the decoding and measuring
(pure: it reads the core, changes nothing, so it may run on a worker thread) and returns
an *apply* step that :func:`dispatch` runs on the control thread — a few microseconds.
Every image is checked by its header (vtrack/wire/images.py: pixel and byte bounds)
before anything decodes it.

**Confined paths.**  With a data directory (``sitl companion --data-dir``, the core's
``data_dir``), ``record.start`` and ``sequence.load`` take paths inside it only: relative
paths are taken from it; ``..``, absolute paths and symlinks leading out of it are refused
with one text that does not say whether the outside path exists; a sequence's
``index.csv`` entries must be relative and stay inside it; and error texts name paths
relative to it.  Without one (in-process use, replay) paths are not confined.
"""

from __future__ import annotations

import base64
import json
import time

import numpy as np

from pathlib import Path

from vtrack.wire import images
from vtrack.wire.mav import PX4
from vtrack.wire.records import (COMMANDS, CommandError, CompanionCommand, CompanionReply,
                                 Event)

__all__ = ["TABLE", "HEAVY", "dispatch", "serve", "parse", "prepare", "PathRefused",
           "confine"]

MAX_UPLOAD = images.MAX_BYTES  # bytes of a reference image
MAX_PIXELS = images.MAX_PIXELS  # pixels of any image the companion decodes
OUTSIDE = "outside the companion's data directory"


class PathRefused(ValueError):
    """A path the data directory does not allow; the text reveals nothing outside it."""


def confine(c, path: str, what: str) -> Path:
    """``path`` resolved inside the core's data directory (relative paths are taken from
    it), or PathRefused.  Without a data directory: the path as given."""
    root = getattr(c, "data_dir", None)
    if root is None:
        return Path(path)
    root = Path(root).resolve()
    p = Path(path)
    if "\0" in str(path):
        raise PathRefused(f"{what}: not a valid path")
    q = (p if p.is_absolute() else root / p).resolve()  # symlinks followed
    if q != root and root not in q.parents:
        raise PathRefused(f"{what}: {path!r} is {OUTSIDE}")
    return q


def _inside(c, text: str) -> str:
    """An error text with the data directory's prefix removed (nothing outside named)."""
    root = getattr(c, "data_dir", None)
    if root is None:
        return text
    r = str(Path(root).resolve())
    return text.replace(r + "/", "").replace(r, ".")


def _state(c, cmd):
    return CompanionReply.accept(state=c.state().to_dict())


def _engage(c, cmd):
    """follow / track: a fresh session (vision waited for again, a fresh engagement)."""
    why = c.mission.refusal(cmd.cmd, c.ref is not None)
    if why:
        return CompanionReply.refuse(why)
    if c.follow_requested:
        return CompanionReply.accept("already following" if cmd.cmd == "follow" else
                                     "already tracking")
    c.last_ok = None
    c.start_following()
    c.events.append((c.t, (Event.FOLLOW_REQUESTED if cmd.cmd == "follow" else
                           Event.TRACK_REQUESTED).value))
    return CompanionReply.accept(**c.mission.reply_data())


def _stop(c, cmd):
    if not c.follow_requested:
        return CompanionReply.accept("not following")
    c.end_following("idle")
    c.events.append((c.t, Event.STOPPED_BY_GCS.value))
    c.outbox.append(c.set_mode_msg(PX4.MAIN_AUTO, PX4.AUTO_LOITER))  # hold where it is
    return CompanionReply.accept()


def _reference_load(c, cmd):
    """Prepare (worker side): check, decode, build the reference and what depends on it."""
    from vtrack.companion.vision.result import VisionError

    blob = cmd.attachment
    if not blob:
        return CompanionReply.refuse("no image uploaded")
    try:
        images.check(blob, MAX_PIXELS, MAX_UPLOAD)
    except images.ImageRejected as e:
        return CompanionReply.refuse(f"reference rejected: {e}")
    try:
        ref = _reference_from_upload(c, blob, cmd.args)
        vision, desired = c.prepare_reference(ref)
    except VisionError as e:
        return CompanionReply.refuse(f"reference rejected: {e}")
    except Exception as e:  # e.g. SequenceError: the held sequence does not fit F*
        return CompanionReply.refuse(f"reference rejected: {e}")

    def apply(c):
        c.set_reference(ref, vision=vision, desired=desired)
        c.events.append((c.t, Event.REFERENCE_LOADED.value))
        return CompanionReply.accept(d_star_m=c.est.d_star, features=c.mission.features(ref))
    return apply


def _reference_from_upload(c, blob, args):
    import tempfile

    import cv2

    from vtrack.companion.vision.result import Reason, VisionError

    intr = args.get("intrinsics")
    if not intr:
        raise VisionError(Reason.INTRINSICS, "no intrinsics uploaded")
    if len(intr) > 2 ** 20:
        raise VisionError(Reason.INTRINSICS, "intrinsics over 1 MiB")
    ext = ".json" if str(args.get("intrinsics_name", "")).endswith(".json") else ".yaml"
    with tempfile.TemporaryDirectory() as d:
        img_p, intr_p = f"{d}/reference.img", f"{d}/intrinsics{ext}"
        with open(img_p, "wb") as f:
            f.write(blob)
        with open(intr_p, "w") as f:
            f.write(intr)
        try:
            ref = c.mission.load_reference(img_p, intr_p)
        except VisionError as e:  # the temporary folder is nobody's business
            raise VisionError(e.reason, e.detail.replace(d + "/", "")) from None
        except (SystemError, cv2.error):  # OpenCV's parser on garbage intrinsics
            raise VisionError(Reason.INTRINSICS, "not an OpenCV calibration file "
                              "(YAML/JSON)") from None
    ref.source = str(args.get("image_name", "upload"))[:200]
    return ref


def _reference_capture(c, cmd):
    from vtrack.companion.vision.frames import decode_grey
    from vtrack.companion.vision.result import VisionError

    if c.last_frame is None:
        return CompanionReply.refuse("no camera frame received yet")
    data, meta = c.last_frame
    try:
        img = decode_grey(data, meta.width, meta.height)
        K = meta.intrinsics
        A = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1.0]])
        ref = c.mission.reference_from_image(img, A, f"frame {meta.seq}")
    except VisionError as e:
        return CompanionReply.refuse(f"frame {meta.seq} rejected as reference: {e}")
    c.set_reference(ref)
    c.events.append((c.t, f"{Event.REFERENCE_CAPTURED.value} from frame {meta.seq}"))
    return CompanionReply.accept(frame=meta.seq, d_star_m=c.est.d_star)


def _sequence_load(c, cmd):
    """Prepare (worker side): confine, check every image's header, load and measure."""
    from vtrack.companion.vision.sequence import SequenceError, load_sequence
    try:
        path = confine(c, cmd.args.get("path", ""), "sequence rejected")
        _check_sequence_files(c, path)
        seq = load_sequence(path)
        for k, im in enumerate(seq.images):
            if isinstance(im, (bytes, bytearray, memoryview)):
                images.check(im, MAX_PIXELS, MAX_UPLOAD, f"frame {k}")
        desired = c.mission.measure(seq, c.vision_for_measuring())
    except PathRefused as e:
        return CompanionReply.refuse(str(e))
    except (SequenceError, images.ImageRejected) as e:
        return CompanionReply.refuse(_inside(c, f"sequence rejected: {e}"))
    seq.source = _inside(c, seq.source)

    def apply(c):
        c.mission.set_sequence(seq, None, desired=desired)
        data = {"frames": len(seq), "duration_s": seq.duration_s}
        if c.mission.desired is not None:
            data["measured"] = len(c.mission.desired.t_s)
            data["cached"] = bool(c.mission.desired.cached)  # read from the sequence's cache
        return CompanionReply.accept(**data)
    return apply


def _check_sequence_files(c, path: Path):
    """Before the sequence loader opens anything: with a data directory, a folder's
    index.csv entries (and its intrinsics and flight log) must be relative and inside it;
    every image's header within the bounds."""
    import csv

    from vtrack.companion.vision.sequence import INTRINSICS_NAMES, SequenceError

    if getattr(c, "data_dir", None) is None or not path.is_dir():
        return
    for name in ("flight.mcap", "index.csv", *INTRINSICS_NAMES):
        if (path / name).exists():
            confine(c, str(path / name), "sequence rejected")
    index = path / "index.csv"
    if (path / "flight.mcap").is_file() or not index.is_file():
        return
    try:
        with open(index, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise SequenceError(f"{index}: unreadable ({type(e).__name__})") from None
    for n, row in enumerate(rows[1:], start=2):
        if len(row) < 2 or not row[1].strip():
            continue  # the loader names it
        entry = row[1].strip()
        if Path(entry).is_absolute():
            raise PathRefused(f"sequence rejected: index.csv line {n}: {entry!r} is an "
                              "absolute path (entries are relative to the folder)")
        f = confine(c, str(path / entry), f"sequence rejected: index.csv line {n}")
        if f.is_file():
            with open(f, "rb") as fh:
                head = fh.read(65536)
            images.check(head, MAX_PIXELS, MAX_UPLOAD, f"index.csv line {n}: {entry}")
            if f.stat().st_size > MAX_UPLOAD:
                raise images.ImageRejected(f"index.csv line {n}: {entry}: over "
                                           f"{MAX_UPLOAD} bytes")


def _record_start(c, cmd):
    from vtrack.logs.recorder import FlightRecorder

    if c.recorder is not None:
        return CompanionReply.refuse(f"already recording to {c.recorder.folder}")
    folder = cmd.args.get("dir") or f"logs/flight-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        folder = confine(c, folder, "record.start")
    except PathRefused as e:
        return CompanionReply.refuse(str(e))
    meta = {"scenario": c.sc.name, "sysid": c.sysid,
            "companion_config": json.dumps(c.cfg.to_record()),
            "companion_launch": json.dumps(c.launch, default=str),
            **cmd.args.get("metadata", {})}
    try:
        # its own writer thread: logging never delays a setpoint (vtrack/logs/recorder.py)
        c.recorder = FlightRecorder(folder, cmd.args.get("epoch_unix"), meta, threaded=True)
    except OSError as e:
        return CompanionReply.refuse(_inside(c, f"record.start: {e.strerror or e}: "
                                                f"{cmd.args.get('dir') or folder}"))
    return CompanionReply.accept(dir=str(c.recorder.folder))


def _record_stop(c, cmd):
    if c.recorder is None:
        return CompanionReply.refuse("not recording")
    rec, c.recorder = c.recorder, None
    rec.drain()  # the counts below are what is written
    c._recorder_closing = rec  # closed once this command is logged
    return CompanionReply.accept(dir=str(rec.folder), messages=rec.counts)


TABLE = {
    "state": _state,
    "follow": _engage,
    "track": _engage,
    "stop": _stop,
    "reference.load": _reference_load,
    "reference.capture": _reference_capture,
    "sequence.load": _sequence_load,
    "record.start": _record_start,
    "record.stop": _record_stop,
}
assert set(TABLE) == set(COMMANDS)


#: commands whose work (decode, measure) runs off the control thread in real time
HEAVY = frozenset({"reference.load", "sequence.load"})


def prepare(c, cmd: CompanionCommand):
    """A heavy command's work, off the control thread: returns an *apply* step (a
    callable taking the core, run by :func:`dispatch` on the control thread) or the
    refusal.  Never raises."""
    try:
        return TABLE[cmd.cmd](c, cmd)
    except Exception as e:  # a bad upload must never take the companion down
        return CompanionReply.refuse(f"{cmd.cmd}: {type(e).__name__}: {e}")


def dispatch(c, cmd, args: dict | None = None, blob: bytes | None = None,
             prepared=None) -> CompanionReply:
    """Serve one command on the core ``c`` (a :class:`CompanionCommand`, or its name with
    ``args`` and the attachment ``blob``); never raises.  ``prepared``: what
    :func:`prepare` returned for this (heavy) command, done elsewhere; else it is
    prepared here, synchronously."""
    try:
        if not isinstance(cmd, CompanionCommand):
            cmd = CompanionCommand(cmd, {} if args is None else args, blob or None)
        reply = prepare(c, cmd) if prepared is None else prepared
        if callable(reply):
            reply = reply(c)
    except CommandError as e:
        reply = CompanionReply.refuse(str(e))
    except Exception as e:  # a bad upload must never take the companion down
        name = getattr(cmd, "cmd", cmd)
        reply = CompanionReply.refuse(f"{name}: {type(e).__name__}: {e}")
    c.counts["commands"] += 1
    rec = c.recorder or c._recorder_closing
    if rec is not None:
        a = getattr(cmd, "args", args)
        b = getattr(cmd, "attachment", blob)
        rec.json("/companion/command", c.t, {
            "cmd": getattr(cmd, "cmd", cmd), "args": a if isinstance(a, dict) else {},
            "reply": reply.to_dict(),
            "attachment": base64.b64encode(b).decode() if b else None})
    if c._recorder_closing is not None:
        c._recorder_closing.close()
        c.recorder_busy_s += c._recorder_closing.busy_s
        c._recorder_closing = None
    return reply


def parse(payload: bytes | None, attachment: bytes | None):
    """A zenoh query's payload and attachment → a CompanionCommand, or the refusal's JSON
    (a malformed command is neither served, counted nor logged)."""
    try:
        return CompanionCommand.from_payload(payload, attachment)
    except CommandError as e:
        return CompanionReply.refuse(str(e)).to_json()


def serve(c, payload: bytes | None, attachment: bytes | None) -> str:
    """A zenoh query's payload and attachment → the reply's JSON (never raises)."""
    cmd = parse(payload, attachment)
    return cmd if isinstance(cmd, str) else dispatch(c, cmd).to_json()
