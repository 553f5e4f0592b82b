"""The companion's command API: the queryable ``<fleet>/vehicle/<sysid>/companion/command``.

A request is a :class:`vtrack.wire.records.CompanionCommand` (validated there: a malformed
one is refused with its reason), the answer a :class:`~vtrack.wire.records.CompanionReply`.
:data:`TABLE` maps each name of :data:`vtrack.wire.records.COMMANDS` to its handler;
:func:`dispatch` serves one, logs it (``/companion/command``, with its reply) and never
raises.  docs/MAVLINK.md lists the commands with their arguments and replies.
"""

from __future__ import annotations

import base64
import json
import time

import numpy as np

from vtrack.wire.mav import PX4
from vtrack.wire.records import (COMMANDS, CommandError, CompanionCommand, CompanionReply,
                                 Event)

__all__ = ["TABLE", "dispatch", "serve"]

MAX_UPLOAD = 64 * 2 ** 20  # bytes of a reference image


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
    from vtrack.companion.vision.result import VisionError

    blob = cmd.attachment
    if not blob:
        return CompanionReply.refuse("no image uploaded")
    if len(blob) > MAX_UPLOAD:
        return CompanionReply.refuse(f"image of {len(blob)} bytes: over 64 MiB")
    try:
        ref = _reference_from_upload(c, blob, cmd.args)
    except VisionError as e:
        return CompanionReply.refuse(f"reference rejected: {e}")
    c.set_reference(ref)
    c.events.append((c.t, Event.REFERENCE_LOADED.value))
    return CompanionReply.accept(d_star_m=c.est.d_star, features=c.mission.features(ref))


def _reference_from_upload(c, blob, args):
    import tempfile

    from vtrack.companion.vision.result import Reason, VisionError

    intr = args.get("intrinsics")
    if not intr:
        raise VisionError(Reason.INTRINSICS, "no intrinsics uploaded")
    ext = ".json" if str(args.get("intrinsics_name", "")).endswith(".json") else ".yaml"
    with tempfile.TemporaryDirectory() as d:
        img_p, intr_p = f"{d}/reference.img", f"{d}/intrinsics{ext}"
        with open(img_p, "wb") as f:
            f.write(blob)
        with open(intr_p, "w") as f:
            f.write(intr)
        ref = c.mission.load_reference(img_p, intr_p)
    ref.source = str(args.get("image_name", "upload"))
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
    from vtrack.companion.vision.sequence import SequenceError, load_sequence
    try:
        seq = load_sequence(cmd.args.get("path", ""))
        c.mission.set_sequence(seq, c.vision)
    except SequenceError as e:
        return CompanionReply.refuse(f"sequence rejected: {e}")
    data = {"frames": len(seq), "duration_s": seq.duration_s}
    if c.mission.desired is not None:
        data["measured"] = len(c.mission.desired.t_s)
    return CompanionReply.accept(**data)


def _record_start(c, cmd):
    from vtrack.logs.recorder import FlightRecorder

    if c.recorder is not None:
        return CompanionReply.refuse(f"already recording to {c.recorder.folder}")
    folder = cmd.args.get("dir") or f"logs/flight-{time.strftime('%Y%m%d-%H%M%S')}"
    meta = {"scenario": c.sc.name, "sysid": c.sysid,
            "companion_config": json.dumps(c.cfg.to_record()),
            "companion_launch": json.dumps(c.launch, default=str),
            **cmd.args.get("metadata", {})}
    c.recorder = FlightRecorder(folder, cmd.args.get("epoch_unix"), meta)
    return CompanionReply.accept(dir=str(c.recorder.folder))


def _record_stop(c, cmd):
    if c.recorder is None:
        return CompanionReply.refuse("not recording")
    rec, c.recorder = c.recorder, None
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


def dispatch(c, cmd, args: dict | None = None, blob: bytes | None = None) -> CompanionReply:
    """Serve one command on the core ``c`` (a :class:`CompanionCommand`, or its name with
    ``args`` and the attachment ``blob``); never raises."""
    try:
        if not isinstance(cmd, CompanionCommand):
            cmd = CompanionCommand(cmd, {} if args is None else args, blob or None)
        reply = TABLE[cmd.cmd](c, cmd)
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
        c.recorder_busy_s += c._recorder_closing.busy_s
        c._recorder_closing.close()
        c._recorder_closing = None
    return reply


def serve(c, payload: bytes | None, attachment: bytes | None) -> str:
    """A zenoh query's payload and attachment → the reply's JSON (never raises)."""
    try:
        cmd = CompanionCommand.from_payload(payload, attachment)
    except CommandError as e:  # not served, so neither counted nor logged
        return CompanionReply.refuse(str(e)).to_json()
    return dispatch(c, cmd).to_json()
