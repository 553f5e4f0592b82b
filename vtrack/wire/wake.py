"""A zenoh subscriber handler that wakes its reader: samples go into a queue from zenoh's
callback thread, and :meth:`WakeChannel.wait` returns as soon as one arrives.

Why: a lockstep loop that polls a channel with short sleeps wakes late (a sleep of 0.2 ms
becomes a scheduler time slice on a busy machine) at every hand-off between the vehicle
and its clients; waiting on an event hands over at once when the sample lands.  The
callback only appends and sets an event (no blocking work in a zenoh callback,
docs/DESIGN.md).  Same reading interface as zenoh's channels: ``try_recv()``.

    ch = WakeChannel()
    sub = session.declare_subscriber(key, ch.handler())
    while (s := ch.try_recv()) is None:
        ch.wait(0.01)

Its queue is a :class:`vtrack.wire.bounded.BoundedChannel`: at most ``maxlen`` samples
and ``max_bytes`` bytes (the oldest dropped beyond), so a flood of large samples on a
lockstep key cannot take the memory (bench/zenoh_fuzz.py).
"""

from __future__ import annotations

from vtrack.wire.bounded import BoundedChannel

__all__ = ["WakeChannel"]


class WakeChannel(BoundedChannel):
    def __init__(self, maxlen: int = 100000, max_bytes: int = 16 << 20):
        super().__init__(maxlen, max_bytes)

    def wake(self) -> None:
        """Wake a reader blocked in :meth:`wait` although nothing was queued here: another
        input it serves arrived (``sitl vehicle``: a ``mavlink/in`` sample while it waits
        for acks).  Its next :meth:`try_recv` finds nothing and re-arms the wait."""
        self._ev.set()
