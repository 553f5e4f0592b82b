"""The lockstep clock's wire contract, stated once: the tick the vehicle publishes on
``<fleet>/vehicle/<sysid>/clock`` and the ack its clients answer on ``.../clock/ack``
(docs/MAVLINK.md, "Lockstep"), and the pure logic that decides when a tick is answered.

A tick (JSON): ``{"step": int ≥ 0, "t_ns": int ≥ 0 (sim time of the tick, ns),
"frames": int ≥ 0 (camera frames the vehicle has published before this tick)}``.  The
``frames`` count is what makes a lockstep run reproducible: a client processes every
frame published before the tick before it answers.  ``"telemetry": true`` (``sitl
vehicle``): the tick's *attachment* holds the vehicle's MAVLink for this tick, exactly
the bytes of every ``mavlink/out`` sample stamped with it (:func:`tel_stamp`), in order:
the replies sent while it waited at the tick before, then the period's telemetry.  A
client may read its telemetry from the ticks and not subscribe to ``mavlink/out`` (one
zenoh delivery a tick fewer; the companion does, docs/MAVLINK.md); ``mavlink/out`` still
carries all of it for everyone else.  A tick re-published (every 0.25 s while the
vehicle waits) carries the same attachment: a client that subscribed after the tick was
first published — at tick 0 a companion starting beside its vehicle, whichever comes up
first — reads the same bytes as one that was there (it missed the ``mavlink/out``
samples; a run that depended on that race was not reproducible, issue 16).

An ack (JSON): ``{"step": int, "client": str, "until": int (optional)}``.  ``until``
(a *holder*'s promise, e.g. the ground station of ``sitl run`` that only holds the clock
at its scheduled steps): that client need not acknowledge again before step ``until``.

A keep-alive (JSON, on the same key): ``{"client": str, "alive": true}`` — no step.  A
client busy between two acks (a long command served synchronously in lockstep) publishes
one from a background thread every :data:`KEEPALIVE_S`; the vehicle then times out only
when a client it waits for has been *silent* (no ack, no keep-alive) for its timeout
(:meth:`AckGate.silent_for`), not merely slow.  A keep-alive never answers a tick.

Inbound bytes are validated before use: :func:`parse_tick` / :func:`parse_ack` raise
:class:`BadSample` (a ``ValueError``) with the reason, never anything else, so a shell can
count and drop a bad sample.  :class:`AckGate` answers only to the clients it was told
about; acks from anyone else, and ``until`` from a client that is not a holder, are ignored
(and counted)."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field

__all__ = ["Tick", "Ack", "BadSample", "parse_tick", "parse_ack", "AckGate", "MAX_STEP",
           "KEEPALIVE_S", "keepalive_json", "tel_stamp", "parse_tel_stamp", "TickTelemetry",
           "holder_ack_due"]

KEEPALIVE_S = 0.5  # wall seconds between a client's keep-alives

MAX_STEP = 2 ** 53  # JSON-safe integers; a step count no run reaches (≈ 285 years at 1 kHz)
MAX_T_NS = 2 ** 63 - 1
MAX_CLIENT_LEN = 64


class BadSample(ValueError):
    """An inbound sample that does not match its contract; the message says why."""


def _json_object(payload: bytes | str, what: str) -> dict:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        if len(payload) > 4096:
            raise BadSample(f"{what}: {len(payload)} bytes, more than 4096")
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as e:
            raise BadSample(f"{what}: not UTF-8 ({e.reason})") from None
    try:
        d = json.loads(payload)
    except (ValueError, RecursionError) as e:
        raise BadSample(f"{what}: not JSON ({e})") from None
    if not isinstance(d, dict):
        raise BadSample(f"{what}: a JSON {type(d).__name__}, not an object")
    return d


def _int(d: dict, key: str, what: str, lo: int, hi: int, default=None) -> int:
    if key not in d:
        if default is not None:
            return default
        raise BadSample(f"{what}: missing {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadSample(f"{what}: {key!r} must be an integer, got {type(v).__name__}")
    if isinstance(v, float):
        if not math.isfinite(v) or v != int(v):
            raise BadSample(f"{what}: {key!r} must be an integer, got {v!r}")
        v = int(v)
    if not lo <= v <= hi:
        raise BadSample(f"{what}: {key!r} = {v} outside [{lo}, {hi}]")
    return v


@dataclass(frozen=True)
class Tick:
    step: int
    t_ns: int
    frames: int = 0
    # pipelined lockstep: the vehicle integrates period ``step`` while the client computes,
    # and applies the commands the client attaches to its ack of ``step`` at the *next*
    # tick (one period later); otherwise it waits for the ack before integrating
    pipelined: bool = False
    # the tick's attachment is the MAVLink stamped for it (module docstring)
    telemetry: bool = False

    @property
    def t(self) -> float:
        """Sim time of the tick, s."""
        return self.t_ns * 1e-9

    def to_json(self) -> str:
        """``json.dumps(self.as_dict())``, formatted directly (one a tick: 10 → 1 µs)."""
        s = f'{{"step": {int(self.step)}, "t_ns": {int(self.t_ns)}, "frames": {int(self.frames)}'
        if self.pipelined:
            s += ', "pipelined": true'
        if self.telemetry:
            s += ', "telemetry": true'
        return s + "}"

    def as_dict(self) -> dict:
        d = {"step": self.step, "t_ns": self.t_ns, "frames": self.frames}
        if self.pipelined:
            d["pipelined"] = True
        if self.telemetry:
            d["telemetry"] = True
        return d


@dataclass(frozen=True)
class Ack:
    step: int | None  # None for a keep-alive
    client: str
    until: int | None = None
    alive: bool = False  # a keep-alive: the client lives, it answers nothing

    def to_json(self) -> str:
        if self.alive:
            return keepalive_json(self.client)
        d = {"step": self.step, "client": self.client}
        if self.until is not None:
            d["until"] = self.until
        return json.dumps(d)


def tel_stamp(step: int) -> bytes:
    """The attachment of a lockstep ``mavlink/out`` sample: the first tick whose control
    period may use it (ASCII digits).  A sample published before tick S says S; one
    published while the vehicle waits at tick S (its replies) says S + 1.  A client that
    computes tick S reads only the samples stamped ≤ S, so a vehicle that runs ahead
    (pipelined lockstep) never hands it the next period's state early."""
    return str(int(step)).encode()


def parse_tel_stamp(attachment: bytes | None) -> int | None:
    """A ``mavlink/out`` sample's stamp, or None (none, or not a stamp: used at once)."""
    if not attachment or len(attachment) > 16 or not attachment.isdigit():
        return None
    return int(attachment)


class TickTelemetry:
    """A vehicle's side of ``"telemetry": true`` (module docstring): what tick S's
    attachment holds.  :meth:`replied` takes the replies sent while the vehicle waits at
    tick S − 1 (stamped S, :func:`tel_stamp`); :meth:`attachment` at tick S adds the
    period's telemetry (the sample stamped S) after them and starts over; the tick is
    re-published with the same bytes."""

    def __init__(self):
        self.pending: list = []

    def replied(self, packets) -> None:
        self.pending.extend(packets)

    def attachment(self, telemetry) -> bytes | None:
        """The bytes for tick S's attachment (None when there are none)."""
        data = b"".join(self.pending + list(telemetry)) or None
        self.pending.clear()
        return data


def holder_ack_due(last_tick: int, promised: int, nxt: int) -> bool:
    """A holder (``sitl run``'s ground station) at tick ``last_tick``, which promised to
    acknowledge ``promised`` next and now would promise ``nxt``: answer now?  Only when
    the clock has reached the promised step or the promise gets shorter (the vehicle
    waits for it nowhere else: :meth:`AckGate.waiting_for`), not at every tick."""
    return last_tick >= promised or nxt < promised


def keepalive_json(client: str) -> str:
    return json.dumps({"client": client, "alive": True})


# the exact form Tick.to_json writes (one a tick, 250 a second): read without json.loads;
# anything else (other spacing, keys, order, leading zeros) takes the validated JSON path
_TICK_RE = re.compile(rb'\{"step": (0|[1-9][0-9]{0,18}), "t_ns": (0|[1-9][0-9]{0,18}), '
                      rb'"frames": (0|[1-9][0-9]{0,18})(, "pipelined": true)?'
                      rb'(, "telemetry": true)?\}')


def parse_tick(payload: bytes | str) -> Tick:
    if isinstance(payload, bytes):
        m = _TICK_RE.fullmatch(payload)
        if m is not None:
            step, t_ns, frames = int(m[1]), int(m[2]), int(m[3])
            if step <= MAX_STEP and t_ns <= MAX_T_NS and frames <= MAX_STEP:
                return Tick(step, t_ns, frames, m[4] is not None, m[5] is not None)
    d = _json_object(payload, "clock tick")
    flags = [d.get(k, False) for k in ("pipelined", "telemetry")]
    for k, v in zip(("pipelined", "telemetry"), flags):
        if not isinstance(v, bool):
            raise BadSample(f"clock tick: {k!r} must be true or false")
    return Tick(_int(d, "step", "clock tick", 0, MAX_STEP),
                _int(d, "t_ns", "clock tick", 0, MAX_T_NS),
                _int(d, "frames", "clock tick", 0, MAX_STEP, default=0), *flags)


# the exact form a companion's ack takes (json.dumps of {"step", "client"[, "until"]}, one
# a tick): read without json.loads; anything else takes the validated JSON path below
_ACK_RE = re.compile(rb'\{"step": (0|[1-9][0-9]{0,18}), "client": "([A-Za-z0-9_.:-]{1,64})"'
                     rb'(?:, "until": (0|[1-9][0-9]{0,18}))?\}')


def parse_ack(payload: bytes | str) -> Ack:
    if isinstance(payload, bytes):
        m = _ACK_RE.fullmatch(payload)
        if m is not None:
            step = int(m[1])
            if step <= MAX_STEP:
                until = None if m[3] is None else min(int(m[3]), MAX_STEP)
                if until is None or int(m[3]) <= 2 ** 63:
                    return Ack(step, m[2].decode(), until)
    d = _json_object(payload, "clock ack")
    client = d.get("client", "")
    if not isinstance(client, str) or not 0 < len(client) <= MAX_CLIENT_LEN:
        raise BadSample(f"clock ack: 'client' must be a non-empty string of at most "
                        f"{MAX_CLIENT_LEN} characters")
    alive = d.get("alive", False)
    if not isinstance(alive, bool):
        raise BadSample(f"clock ack: 'alive' must be true or false, got "
                        f"{type(alive).__name__}")
    if alive:
        extra = set(d) - {"client", "alive"}
        if extra:
            raise BadSample(f"clock ack: a keep-alive carries only 'client' and 'alive' "
                            f"(got {sorted(extra)})")
        return Ack(None, client, None, True)
    # a promise past MAX_STEP ("forever", e.g. 2**62 from older ground stations) is
    # MAX_STEP; still a finite integer, never a float's inf or nan
    until = min(_int(d, "until", "clock ack", 0, 2 ** 63), MAX_STEP) if "until" in d else None
    return Ack(_int(d, "step", "clock ack", 0, MAX_STEP), client, until)


@dataclass
class AckGate:
    """When is a tick answered?  ``clients`` maps each registered client's name to whether
    it is a *holder* (may promise ``until``).  Pure: no clock, no I/O.

    ``offer(ack, now)`` takes one parsed ack or keep-alive; ``answered(step)`` is true once
    every registered client has acknowledged ``step`` or promised past it;
    ``silent_for(step, now)`` is how long the quietest client that ``step`` still waits
    for has been silent (``last_alive``: the time of its last ack or keep-alive).

    ``admit`` > 0: a vehicle told only *how many* clients (``--lockstep-clients N``)
    registers the first ``admit`` distinct names it hears, as holders; others are then
    ignored.  ``started`` (the time the gate was made) stands for the last word of a
    client not heard yet."""

    clients: dict[str, bool]
    released: dict[str, int] = field(default_factory=dict)  # client -> first step to ack again
    ignored: int = 0  # acks from unregistered clients, or `until` from a non-holder
    admit: int = 0
    started: float = 0.0
    last_alive: dict[str, float] = field(default_factory=dict)  # client -> time last heard
    # client -> the latest step it acknowledged: a client that has answered a later step
    # has computed the earlier ones, so that answers them too.  Without it, one ack lost
    # on a loaded machine (seen once in make test-under-load: the vehicle waited for step
    # 112 while the companion, past it, re-acknowledged each re-published tick 113) held
    # the clock for ever, since the client's keep-alives kept the silence bound from firing
    latest: dict[str, int] = field(default_factory=dict)
    late_answers: int = 0  # steps answered only by a later step's ack (an ack was lost)
    _seen: dict[int, set] = field(default_factory=dict)

    def offer(self, ack: Ack, now: float | None = None) -> bool:
        """Take an ack or keep-alive; False (and counted) when it is ignored."""
        holder = self.clients.get(ack.client)
        if holder is None and len(self.clients) < self.admit:
            holder = self.clients[ack.client] = True
        if holder is None:
            self.ignored += 1
            return False
        if now is not None:
            self.last_alive[ack.client] = now
        if ack.alive:
            return True
        if ack.until is not None:
            if not holder:
                self.ignored += 1
                return False
            self.released[ack.client] = ack.until
        self._seen.setdefault(ack.step, set()).add(ack.client)
        if ack.step is not None and ack.step > self.latest.get(ack.client, -1):
            self.latest[ack.client] = ack.step
        return True

    def waiting_for(self, step: int, lag: int = 0) -> list[str]:
        """The registered clients that have neither acknowledged ``step`` nor promised past
        it (an unfilled ``admit`` slot is named ``"?"``).

        ``lag`` = 1 is pipelined lockstep at tick ``step``: a client that computes periods
        must have acknowledged ``step − 1`` only (its commands for period ``step`` arrive
        while the vehicle integrates it), but a *holder* (a client that has promised
        ``until``: a ground station issuing commands at its own steps) ``step`` itself, so
        that what it sends while the clock is held at ``step`` applies at ``step`` in both
        modes (the same run, sample for sample)."""
        out = [c for c in self.clients if not self._answers(c, step, lag)
               and self.latest.get(c, -1) <= self._due(c, step, lag)]
        return out + ["?"] * max(0, self.admit - len(self.clients))

    def answered(self, step: int, lag: int = 0) -> bool:
        """``not waiting_for(step, lag)``, counting a step answered only through a later
        step's ack (:attr:`late_answers`).  One pass over the clients, without the lists
        (called at least twice a tick: issue 12, turn 12); the same decisions as
        :meth:`waiting_for` and :meth:`_answers` (tests/test_lockstep.py)."""
        late = False
        seen, released, latest = self._seen, self.released, self.latest
        for c in self.clients:
            s = step if c in released else max(0, step - lag)  # _due
            if c in seen.get(s, ()) or released.get(c, -1) > s:  # _answers
                continue
            if latest.get(c, -1) <= s:
                return False  # waiting for c
            late = True
        if len(self.clients) < self.admit:
            return False  # a client not heard yet ("?")
        if late:
            self.late_answers += 1  # answered only through a later step's ack
        return True

    def _due(self, c: str, step: int, lag: int) -> int:
        """The step client ``c`` must have answered at tick ``step`` (waiting_for)."""
        return step if c in self.released else max(0, step - lag)

    def _answers(self, c: str, step: int, lag: int) -> bool:
        """``c`` acknowledged its due step itself, or promised past it."""
        s = self._due(c, step, lag)
        return c in self._seen.get(s, ()) or self.released.get(c, -1) > s

    def silent_for(self, step: int, now: float, since: float | None = None,
                   lag: int = 0) -> float:
        """Seconds the quietest client ``step`` waits for has been silent (0 when none
        is awaited), counted from ``since`` at the earliest (the start of this wait;
        default ``started``): a holder released for minutes is not silent the moment the
        clock reaches its step."""
        base = self.started if since is None else since
        return max((now - max(self.last_alive.get(c, base), base)
                    for c in self.waiting_for(step, lag)), default=0.0)

    def forget_before(self, step: int) -> None:
        """Drop the bookkeeping of steps before ``step`` (bounded memory)."""
        for s in [s for s in self._seen if s < step]:
            del self._seen[s]
