"""A zenoh subscriber handler that wakes its reader: samples go into a queue from zenoh's
callback thread, and :meth:`WakeChannel.wait` returns as soon as one arrives.

Why: a lockstep loop that polls a channel with short sleeps wakes late (a sleep of 0.2 ms
becomes a scheduler time slice on a busy machine) at every hand-off between the vehicle
and its clients; waiting on an event hands over at once when the sample lands.  The
callback only appends and sets an event (no blocking work in a zenoh callback,
docs/DESIGN.md).  Same reading interface as zenoh's channels: ``try_recv()``.

    ch = WakeChannel()
    sub = session.declare_subscriber(key, ch.callback)
    while (s := ch.try_recv()) is None:
        ch.wait(0.01)
"""

from __future__ import annotations

import collections
import threading

__all__ = ["WakeChannel"]


class WakeChannel:
    def __init__(self, maxlen: int = 100000):
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self._ev = threading.Event()

    def callback(self, sample) -> None:
        self._q.append(sample)
        self._ev.set()

    def try_recv(self):
        try:
            return self._q.popleft()
        except IndexError:
            self._ev.clear()
            # a sample that landed between the pop and the clear must not be slept on
            if self._q:
                self._ev.set()
            return None

    def wait(self, timeout: float) -> bool:
        """Block until a sample is queued (True) or ``timeout`` s pass (False)."""
        if self._q:
            return True
        return self._ev.wait(timeout)
