"""Typed records of the companion's zenoh API, one definition for producer and consumer.

- :class:`CompanionCommand` — a query on ``<fleet>/vehicle/<sysid>/companion/command``:
  JSON ``{"cmd": str, "args": {...}}`` as the payload, an uploaded file as the attachment.
  :meth:`CompanionCommand.from_payload` is the one place inbound payloads are validated:
  a bad one raises :class:`CommandError`, whose text the companion sends back as a
  refusal (it never reaches a handler, it never raises in the process).
- :class:`CompanionReply` — the answer: JSON ``{"ok": bool, "reason": str, ...}``; the
  extra fields depend on the command (``d_star_m``, ``frames``, ``dir``, ``state``...).
- :class:`CompanionState` — ``<fleet>/vehicle/<sysid>/companion/state`` at 10 Hz and the
  ``state`` command's ``"state"`` field.
- :class:`Event` — the companion's events: the texts of its exit summary's ``events``
  list (``[t_s, text]``) and of the recorder's log; ``sitl run`` finds the tracker's start
  by :attr:`Event.TRACKING_STARTS`.

Units: times in simulated seconds (``t``, ``estimator_age_s``), lengths in metres.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from dataclasses import dataclass, field

from vtrack.wire.mav import PX4

__all__ = ["COMMANDS", "CommandError", "CompanionCommand", "CompanionReply", "CompanionState",
           "Event", "COUNTERS", "px4_mode_name"]

_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_AUTO = {1: "AUTO.READY", 2: "AUTO.TAKEOFF", 3: "AUTO.LOITER", 4: "AUTO.MISSION",
         5: "AUTO.RTL", 6: "AUTO.LAND"}


def px4_mode_name(custom_mode: int) -> str:
    """PX4's name of a HEARTBEAT custom_mode (main_mode bits 16-23, sub_mode 24-31)."""
    main, sub = PX4.decode(int(custom_mode))
    if main == PX4.MAIN_AUTO:
        return _AUTO.get(sub, f"AUTO.{sub}")
    return _MAIN.get(main, f"mode {main}.{sub}")


class Event(str, enum.Enum):
    """What the companion reports as ``[t, text]`` events (and some as STATUSTEXT).  A
    detail, when there is one, follows the value after ": " (see :meth:`text`)."""

    FOLLOW_REQUESTED = "follow requested"
    TRACK_REQUESTED = "track requested"
    STOPPED_BY_GCS = "stopped by the ground station"
    REFERENCE_LOADED = "reference loaded"
    REFERENCE_CAPTURED = "reference captured"
    LEADER_ACQUIRED = "Vision: leader acquired"
    MARKERS_ACQUIRED = "Vision: markers acquired"
    OFFBOARD_REQUESTED = "requested OFFBOARD"
    TRACKING_STARTS = "tracking: sequence time starts"
    HOLDING = "holding"
    STOPPED_STREAMING = "stopped streaming"
    PREEMPTED = "preempted"
    # controller.reacquire (issue 15, vtrack/companion/reacquire.py)
    LEADER_LOST = "Vision: leader lost"
    SEARCHING = "searching"
    REACQUIRED = "re-acquired"
    SEARCH_GAVE_UP = "search gave up"

    def text(self, detail: str | None = None) -> str:
        return self.value if not detail else f"{self.value}: {detail}"

    @classmethod
    def of(cls, text: str) -> "Event | None":
        """The event a summary's text names (its detail stripped), or None."""
        head = str(text).split(": ", 1)[0]
        for e in cls:
            if text == e.value or head == e.value or str(text).startswith(e.value + ": "):
                return e
        return None


#: the command names the companion answers, in the order docs/MAVLINK.md lists them
COMMANDS = ("follow", "stop", "track", "reference.load", "reference.capture", "sequence.load",
            "record.start", "record.stop", "state")

# per command: argument → accepted JSON types (anything else is refused)
_ARGS = {
    "reference.load": {"intrinsics": (str,), "image_name": (str,), "intrinsics_name": (str,)},
    "sequence.load": {"path": (str,)},
    "record.start": {"dir": (str,), "epoch_unix": (int, float), "metadata": (dict,)},
}


class CommandError(ValueError):
    """An inbound command payload is malformed; the text is the refusal's reason."""


@dataclass(frozen=True)
class CompanionCommand:
    cmd: str
    args: dict = field(default_factory=dict)
    attachment: bytes | None = None
    # lockstep: the tick at which the sender holds the clock (``sitl run``'s ground
    # station); the companion serves the command once it has computed that tick, so it
    # applies from the next period whatever the wall clock did (docs/MAVLINK.md, Lockstep)
    step: int | None = None

    def __post_init__(self):
        _validate(self.cmd, self.args)
        if self.step is not None and (isinstance(self.step, bool) or
                                      not isinstance(self.step, int) or
                                      not 0 <= self.step <= 2 ** 53):
            raise CommandError(f"malformed command: 'step' must be a tick number, got "
                               f"{self.step!r}"[:200])

    @classmethod
    def from_payload(cls, payload: bytes | None, attachment: bytes | None = None):
        """Parse and validate a query's payload; raises :class:`CommandError`."""
        try:
            req = json.loads(payload) if payload else {}
        except (ValueError, UnicodeDecodeError, RecursionError) as e:
            raise CommandError(f"malformed command: not JSON ({e})") from None
        if not isinstance(req, dict):
            raise CommandError("malformed command: expected a JSON object "
                               '{"cmd": ..., "args": {...}}')
        extra = set(req) - {"cmd", "args", "step"}
        if extra:
            raise CommandError(f"malformed command: unknown field(s) {sorted(extra)}")
        args = req.get("args")
        return cls(req.get("cmd"), {} if args is None else args, attachment or None,
                   req.get("step"))

    def payload(self) -> str:
        d = {"cmd": self.cmd, "args": self.args}
        if self.step is not None:
            d["step"] = self.step
        return json.dumps(d)


def _validate(cmd, args):
    if not isinstance(cmd, str) or not cmd:
        raise CommandError(f"malformed command: 'cmd' must be a command name, got {cmd!r}")
    if cmd not in COMMANDS:
        raise CommandError(f"unknown command {cmd!r} (known: {', '.join(COMMANDS)})")
    if not isinstance(args, dict):
        raise CommandError(f"{cmd}: 'args' must be an object, got {type(args).__name__}")
    allowed = _ARGS.get(cmd, {})
    for k, v in args.items():
        if k not in allowed:
            raise CommandError(f"{cmd}: unknown argument {k!r}"
                               + (f" (known: {', '.join(allowed)})" if allowed else
                                  " (it takes none)"))
        types = allowed[k]
        if isinstance(v, bool) or not isinstance(v, types) or \
                (isinstance(v, float) and not math.isfinite(v)):
            want = " or ".join({str: "a string", int: "a number", float: "a number",
                                dict: "an object"}[t] for t in types[:1])
            raise CommandError(f"{cmd}: argument {k!r} must be {want}, got {v!r}"[:200])


@dataclass(frozen=True)
class CompanionReply:
    """``ok``; ``reason`` (why not, or a note when ok); ``data``: the command's fields."""

    ok: bool
    reason: str = ""
    data: dict = field(default_factory=dict)

    @classmethod
    def refuse(cls, reason: str) -> "CompanionReply":
        return cls(False, reason)

    @classmethod
    def accept(cls, reason: str = "", **data) -> "CompanionReply":
        return cls(True, reason, data)

    def to_dict(self) -> dict:
        d = {"ok": self.ok, **self.data}
        if self.reason:
            d["reason"] = self.reason
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), default=str)

    @classmethod
    def from_dict(cls, d: dict) -> "CompanionReply":
        if not isinstance(d, dict) or not isinstance(d.get("ok"), bool):
            raise CommandError(f"malformed reply: {str(d)[:200]}")
        data = {k: v for k, v in d.items() if k not in ("ok", "reason")}
        return cls(d["ok"], str(d.get("reason") or ""), data)

    @classmethod
    def from_json(cls, data: bytes | str) -> "CompanionReply":
        try:
            d = json.loads(data)
        except (ValueError, RecursionError) as e:
            raise CommandError(f"malformed reply: not JSON ({e})") from None
        return cls.from_dict(d)

    def __getitem__(self, k):
        return self.data[k]

    def get(self, k, default=None):
        if k == "reason":
            return self.reason or default
        return self.data.get(k, default)


#: the companion's counters, flat in its state and exit summary
COUNTERS = ("frames_in", "frames", "vision_ok", "setpoints", "ticks", "commands")


@dataclass(frozen=True)
class CompanionState:
    """The companion's state.  ``mode``: idle, waiting (for vision), engaging (asking for
    OFFBOARD), following, holding (vision lost), searching (vision lost,
    controller.reacquire: looking for the leader), stopped (vision lost too long: the
    vehicle's failsafe has it), preempted (the pilot, a ground-station command or a
    failsafe took the vehicle out of OFFBOARD: ``preempted`` says how; nothing is streamed
    until a new follow/track).  ``xbar_h`` (x̄/d*, camera frame C) and ``e_theta``
    (log R̄, rad) only while the estimator is valid."""

    t: float
    mode: str
    streaming: bool
    reference: dict | None = None  # {"source", "d_star_m"}
    sequence: dict | None = None  # {"source", "frames"}
    recording: str | None = None
    estimator_age_s: float | None = None
    vision: dict | None = None  # {"ok", "reason", "features", "reproj_rms_px", "path"}
    preempted: str | None = None
    frames_in: int = 0
    frames: int = 0
    vision_ok: int = 0
    setpoints: int = 0
    ticks: int = 0
    commands: int = 0
    xbar_h: list | None = None
    e_theta: list | None = None
    # the feed-forward's sources (issue 15), NED: leader-follow {"mode",
    # "leader_velocity_m_s", "leader_rate_rad_s", "weight", "fed_velocity_m_s",
    # "mismatch_m_s"}; track {"mode", "desired_velocity_m_s", "weight", "fed_velocity_m_s"}
    feedforward: dict | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if self.xbar_h is None:
            d.pop("xbar_h")
            d.pop("e_theta")
        if self.feedforward is None:
            d.pop("feedforward")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CompanionState":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})
