"""Per-tick timestamps of the lockstep loops: where a tick's wall time goes.

``$VTRACK_TICK_TRACE=/some/prefix`` (a measuring aid, off by default; ``sitl run`` hands
the environment on to its children): the vehicle and the lockstep companion each keep a
row of ``time.perf_counter_ns()`` stamps a tick — CLOCK_MONOTONIC, shared by the
processes of one machine, so the two files line up — and write ``prefix.vehicle.json`` /
``prefix.companion.json`` at exit.  Off, :func:`open_trace` returns None and a loop pays
one ``is not None`` a tick.  :func:`breakdown` turns the two files into the hand-offs
and the work of the critical cycle (``bench/tick_trace.py`` prints it).

The cycle (pipelined lockstep, docs/MAVLINK.md "Clock modes"): the vehicle puts tick S,
waits for the acks of S − 1, integrates period S and puts tick S + 1; the companion
takes tick S, computes it and puts its ack, which the vehicle takes at tick S + 1.  So
``round trip = h1 + C + h2`` and, when it dominates, ``period ≈ (h1 + C + h2 + V) / 2``.
"""

from __future__ import annotations

import atexit
import json
import os

__all__ = ["open_trace", "VEHICLE_FIELDS", "COMPANION_FIELDS", "breakdown", "load"]

#: a vehicle row, at tick S: the period before integrated (wall, main thread CPU), the
#: tick put begun (wall, CPU) and returned, the wait for acks begun, the acks of S − 1 in
#: hand and applied (wall, CPU), and the render waits so far (ns)
VEHICLE_FIELDS = ("step", "done", "done_cpu", "put0", "put0_cpu", "put1", "wait0", "acks",
                  "acks_cpu", "render_wait")
#: a companion row, at tick S: began waiting for it (= in hand if it did not wait), the
#: tick in hand (wall, CPU), its telemetry fed and its frames in hand, the ack put begun
#: (wall, CPU) and returned, the vision waits so far (ns)
COMPANION_FIELDS = ("step", "wait0", "tin", "tin_cpu", "fin", "ack0", "ack0_cpu", "ack1",
                    "vision_wait")


class _Trace:
    def __init__(self, path: str):
        self.path, self.rows = path, []
        atexit.register(self.write)

    def write(self):
        with open(self.path, "w") as f:
            json.dump(self.rows, f)


def open_trace(name: str):
    """A trace for this process (None when ``$VTRACK_TICK_TRACE`` is unset)."""
    prefix = os.environ.get("VTRACK_TICK_TRACE")
    return _Trace(f"{prefix}.{name}.json") if prefix else None


def load(prefix: str):
    """The two files of a traced run, as dicts step -> {field: ns}."""
    out = []
    for name, fields in (("vehicle", VEHICLE_FIELDS), ("companion", COMPANION_FIELDS)):
        with open(f"{prefix}.{name}.json") as f:
            out.append({r[0]: dict(zip(fields, r)) for r in json.load(f)})
    return out


def breakdown(V: dict, C: dict, skip: int = 25) -> list[tuple[str, list[int]]]:
    """The critical cycle per tick (ns), from :func:`load`'s dicts; ticks before
    ``skip`` (start-up) are left out.  Returns (what, values) pairs, in cycle order."""
    steps = [s for s in sorted(C) if s > skip and s + 1 in C and
             all(s + i in V for i in range(3))]
    rows = [
        ("tick period (tick put S -> S+1)", [V[s + 1]["put0"] - V[s]["put0"] for s in steps]),
        ("h1: tick put -> the companion has it", [C[s]["tin"] - V[s]["put0"] for s in steps]),
        ("  the companion still busy at the put",
         [max(0, C[s]["wait0"] - V[s]["put0"]) for s in steps]),
        ("  h1 when the companion was waiting",
         [C[s]["tin"] - V[s]["put0"] for s in steps if C[s]["wait0"] <= V[s]["put0"]]),
        ("  the tick's put (vehicle)", [V[s]["put1"] - V[s]["put0"] for s in steps]),
        ("C: tick in hand -> ack put", [C[s]["ack0"] - C[s]["tin"] for s in steps]),
        ("  C's main-thread CPU", [C[s]["ack0_cpu"] - C[s]["tin_cpu"] for s in steps]),
        ("  telemetry fed + the tick's frames in hand", [C[s]["fin"] - C[s]["tin"] for s in steps]),
        ("  waiting for vision results",
         [C[s]["vision_wait"] - C[s - 1]["vision_wait"] for s in steps if s - 1 in C]),
        ("  the ack's put (companion)", [C[s]["ack1"] - C[s]["ack0"] for s in steps]),
        ("h2: ack put -> the vehicle has the acks", [V[s + 1]["acks"] - C[s]["ack0"] for s in steps]),
        ("  the vehicle still busy at the put",
         [max(0, V[s + 1]["wait0"] - C[s]["ack0"]) for s in steps]),
        ("  h2 when the vehicle was waiting",
         [V[s + 1]["acks"] - C[s]["ack0"] for s in steps if V[s + 1]["wait0"] <= C[s]["ack0"]]),
        ("V: acks in hand -> the next tick's put", [V[s + 2]["put0"] - V[s + 1]["acks"] for s in steps]),
        ("  V's main-thread CPU", [V[s + 2]["put0_cpu"] - V[s + 1]["acks_cpu"] for s in steps]),
        ("  waiting for the render", [V[s + 2]["render_wait"] - V[s + 1]["render_wait"]
                                      for s in steps]),
        ("round trip: tick S put -> the acks of S", [V[s + 1]["acks"] - V[s]["put0"] for s in steps]),
    ]
    return rows
