"""The lockstep clock's wire contract, stated once: the tick the vehicle publishes on
``<fleet>/vehicle/<sysid>/clock`` and the ack its clients answer on ``.../clock/ack``
(docs/MAVLINK.md, "Lockstep"), and the pure logic that decides when a tick is answered.

A tick (JSON): ``{"step": int ≥ 0, "t_ns": int ≥ 0 (sim time of the tick, ns),
"frames": int ≥ 0 (camera frames the vehicle has published before this tick)}``.  The
``frames`` count is what makes a lockstep run reproducible: a client processes every
frame published before the tick before it answers.

An ack (JSON): ``{"step": int, "client": str, "until": int (optional)}``.  ``until``
(a *holder*'s promise, e.g. the ground station of ``sitl run`` that only holds the clock
at its scheduled steps): that client need not acknowledge again before step ``until``.

Inbound bytes are validated before use: :func:`parse_tick` / :func:`parse_ack` raise
:class:`BadSample` (a ``ValueError``) with the reason, never anything else, so a shell can
count and drop a bad sample.  :class:`AckGate` answers only to the clients it was told
about; acks from anyone else, and ``until`` from a client that is not a holder, are ignored
(and counted)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

__all__ = ["Tick", "Ack", "BadSample", "parse_tick", "parse_ack", "AckGate", "MAX_STEP"]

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

    @property
    def t(self) -> float:
        """Sim time of the tick, s."""
        return self.t_ns * 1e-9

    def to_json(self) -> str:
        return json.dumps({"step": self.step, "t_ns": self.t_ns, "frames": self.frames})

    def as_dict(self) -> dict:
        return {"step": self.step, "t_ns": self.t_ns, "frames": self.frames}


@dataclass(frozen=True)
class Ack:
    step: int
    client: str
    until: int | None = None

    def to_json(self) -> str:
        d = {"step": self.step, "client": self.client}
        if self.until is not None:
            d["until"] = self.until
        return json.dumps(d)


def parse_tick(payload: bytes | str) -> Tick:
    d = _json_object(payload, "clock tick")
    return Tick(_int(d, "step", "clock tick", 0, MAX_STEP),
                _int(d, "t_ns", "clock tick", 0, MAX_T_NS),
                _int(d, "frames", "clock tick", 0, MAX_STEP, default=0))


def parse_ack(payload: bytes | str) -> Ack:
    d = _json_object(payload, "clock ack")
    client = d.get("client", "")
    if not isinstance(client, str) or not 0 < len(client) <= MAX_CLIENT_LEN:
        raise BadSample(f"clock ack: 'client' must be a non-empty string of at most "
                        f"{MAX_CLIENT_LEN} characters")
    until = _int(d, "until", "clock ack", 0, MAX_STEP) if "until" in d else None
    return Ack(_int(d, "step", "clock ack", 0, MAX_STEP), client, until)


@dataclass
class AckGate:
    """When is a tick answered?  ``clients`` maps each registered client's name to whether
    it is a *holder* (may promise ``until``).  Pure: no clock, no I/O.

    ``offer(ack)`` takes one parsed ack; ``answered(step)`` is true once every registered
    client has acknowledged ``step`` or promised past it."""

    clients: dict[str, bool]
    released: dict[str, int] = field(default_factory=dict)  # client -> first step to ack again
    ignored: int = 0  # acks from unregistered clients, or `until` from a non-holder
    _seen: dict[int, set] = field(default_factory=dict)

    def offer(self, ack: Ack) -> bool:
        """Take an ack; False (and counted) when it is ignored."""
        holder = self.clients.get(ack.client)
        if holder is None:
            self.ignored += 1
            return False
        if ack.until is not None:
            if not holder:
                self.ignored += 1
                return False
            self.released[ack.client] = ack.until
        self._seen.setdefault(ack.step, set()).add(ack.client)
        return True

    def answered(self, step: int) -> bool:
        seen = self._seen.get(step, set())
        for c in self.clients:
            if c not in seen and self.released.get(c, -1) <= step:
                return False
        return True

    def forget_before(self, step: int) -> None:
        """Drop the bookkeeping of steps before ``step`` (bounded memory)."""
        for s in [s for s in self._seen if s < step]:
            del self._seen[s]
