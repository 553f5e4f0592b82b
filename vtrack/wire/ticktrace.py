"""Per-tick timestamps of the lockstep loops, for measuring where a tick goes
(``$VTRACK_TICK_TRACE=/some/prefix``: each process writes ``prefix.<name>.json`` at exit,
rows of ``time.perf_counter_ns()`` — CLOCK_MONOTONIC, shared by the processes of one
machine).  Off (the variable unset): :data:`TRACE` is None and a loop's ``if TRACE``
costs one global look-up a tick.  A measuring aid only; nothing reads it back."""

from __future__ import annotations

import atexit
import json
import os

__all__ = ["TRACE", "open_trace"]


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
