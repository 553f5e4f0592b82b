"""A lockstep hand-off whose zenoh receive thread never takes the GIL.

:class:`vtrack.wire.wake.WakeChannel` is a Python callback run on zenoh's receive thread:
for every sample that thread must take the GIL (and waits for it while the render or
vision thread holds it), then the reader's ``Event`` wakes the main thread, which takes
the GIL again.  :class:`HandoffChannel` queues on the Rust side instead (zenoh-python's
``RingChannel``: no Python runs on the receive thread) and the reader blocks in
``recv()``, which releases the GIL while it waits: one GIL acquisition per hand-off
instead of two.  ``bench/vehicle_handoff.py`` (two processes, ping-pong, alternating,
load 6): round trip p50 124-133 → 62-81 µs, CPU per round trip 66-85 → 39-58 µs a
process; with a thread in each process holding the GIL 0.3 ms in every 1 ms, mean
312-404 → 187-295 µs.

``recv()`` has no timeout in zenoh-python 1.10, so a wait is ended early by a *wake
sample*: an empty sample put on the channel's own key with
``allowed_destination=SESSION_LOCAL`` (never on the wire), from

- :meth:`wake` — another input the reader serves arrived (the vehicle's ``mavlink/in``
  callback, while the reader is blocked: :attr:`waiting`);
- the *waker* thread, only when needed: every :data:`WAKER_PERIOD_S` it looks whether the
  reader has been blocked past the deadline it gave :meth:`wait` (its republish or
  silence bound, the stop flag of a signal), and ``select()``\\ s on ``sockets`` (the UDP
  MAVLink links) so a datagram wakes the reader at once.  A timeout is therefore late by
  up to :data:`WAKER_PERIOD_S`, never early; a wait with nothing to time out costs the
  reader no thread wake-up at all.

Any empty sample (a wake, or an empty one from elsewhere) reads as "nothing": it is
skipped by :meth:`try_recv` and ends a :meth:`wait` with False.

Bounded: the ring holds at most ``capacity`` samples, the oldest dropped beyond (zenoh's
``RingChannel``), so a flood cannot queue more than ``capacity`` samples; a lockstep
reader empties it every tick.  It is bounded by count, not by bytes: what a sample may
weigh is zenoh's ``max_message_size``; an ack is at most 4 KiB of JSON and 64 KiB of
attached MAVLink (vtrack.vehicle.vehicle_process.MAX_ATTACHED), so the default 256 is
≤ 17 MiB of legitimate acks (the callback queue it replaces allowed 1 MiB).  Same
reading interface as :class:`vtrack.wire.bounded.BoundedChannel`: ``try_recv()``,
``wait(timeout)``, ``len()`` (0 or 1: samples still in zenoh's ring are not counted).

One channel for many keys (``sitl fleet``'s world: every vehicle's ``clock/ack`` on one
wildcard subscriber, ``<fleet>/vehicle/*/clock/ack``, the sample's key telling the
vehicle): a wildcard cannot be put on, so ``wake_key`` names the concrete key its wake
samples go to (one the wildcard matches).  :meth:`set` is a *latched* wake for such a
reader, as ``threading.Event.set``: it wakes a blocked :meth:`wait` and, if none is
blocked, makes the next one return at once (False) until :meth:`clear` — so a wake that
comes between the reader's last look and its wait is not lost (a finished render the
world must publish).  :meth:`wake` (``sitl vehicle``) is not latched.

Order: one channel, one key: its samples arrive in order (one channel, many keys: each
key's samples in order).  A sample of another key that
a Python callback queues on the same receive thread (``mavlink/in`` before an ack on the
same link) is queued before the ack reaches this ring, so a reader that has taken the ack
finds the input queued already.
"""

from __future__ import annotations

import select
import threading
import time

__all__ = ["HandoffChannel", "WAKER_PERIOD_S"]

WAKER_PERIOD_S = 0.05  # how often the waker looks at a blocked reader (a timeout's resolution)


class HandoffChannel:
    def __init__(self, session, key: str, capacity: int = 256, sockets=(),
                 period_s: float = WAKER_PERIOD_S, wake_key: str | None = None):
        import zenoh

        if capacity < 2:
            raise ValueError("capacity must be at least 2 (a sample and a wake)")
        self._session, self._key = session, key
        self._wake_key = wake_key or key  # where wake samples go (a wildcard key: wake_key)
        self.pending = False  # set(): a latched wake, cleared by clear()
        self._local = zenoh.Locality.SESSION_LOCAL
        self._capacity = int(capacity)
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(self._capacity))
        self._peek = None  # a sample a wait() took, for the next try_recv()
        self._sockets = list(sockets)
        self._period = float(period_s)
        self._gen = 0  # waits so far: the waker wakes a given wait once
        self.waiting = False  # the reader is blocked in wait(): a wake() is needed
        self._deadline = 0.0
        self.wakes = 0  # wake samples sent (by wake() and the waker)
        self._closed = threading.Event()
        self._waker = threading.Thread(target=self._waker_loop, name="handoff-waker",
                                       daemon=True)
        self._waker.start()

    # -- reading ------------------------------------------------------------------------
    def try_recv(self):
        """The next sample, or None (nothing queued; wake samples are skipped)."""
        s = self._peek
        if s is not None:
            self._peek = None
            return s
        for _ in range(self._capacity):  # bounded: a flood of empty samples cannot hold it
            s = self._sub.try_recv()
            if s is None or len(s.payload) or s.attachment is not None:
                return s
        return None

    def wait(self, timeout: float) -> bool:
        """Block until a sample is queued (True: :meth:`try_recv` returns it) or woken
        without one (False): by :meth:`wake`, a UDP datagram, or ``timeout`` s passing
        (late by up to the waker's period)."""
        if self._peek is not None:
            return True
        s = self._sub.try_recv()
        if s is None:
            self._deadline = time.perf_counter() + max(0.0, timeout)
            self._gen += 1
            self.waiting = True
            if self.pending:  # a latched set() came before the wait (after waiting: race-free)
                self.waiting = False
                return False
            try:
                s = self._sub.recv()  # releases the GIL while it blocks
            finally:
                self.waiting = False
        if len(s.payload) or s.attachment is not None:
            self._peek = s
            return True
        return False  # a wake

    def __len__(self) -> int:
        return 0 if self._peek is None else 1

    # -- waking -------------------------------------------------------------------------
    def wake(self) -> None:
        """End a blocked :meth:`wait` (no-op when the reader is not blocked)."""
        if self.waiting:
            self._put_wake()

    def set(self) -> None:
        """A latched wake (as ``threading.Event.set``): ends a blocked :meth:`wait` or, if
        none is blocked, the next one at once, until :meth:`clear`.  From any thread."""
        self.pending = True
        if self.waiting:
            self._put_wake()

    def clear(self) -> None:
        self.pending = False

    def _put_wake(self):
        # counted before the put: the woken reader may look at ``wakes`` before this
        # thread runs again (tests/test_handoff.py's UDP case saw 0 under load)
        self.wakes += 1
        try:
            self._session.put(self._wake_key, b"", allowed_destination=self._local)
        except Exception:  # the session is closing
            self.wakes -= 1

    def _waker_loop(self):
        woken = -1  # the wait already woken (once each)
        while not self._closed.is_set():
            gen = self._gen
            socks = self._sockets if self.waiting and gen != woken else ()
            if socks:
                try:
                    ready = select.select(socks, [], [], self._period)[0]
                except (OSError, ValueError):  # a socket closed under us
                    ready, self._sockets = [], []
            else:
                ready = []
                if self._closed.wait(self._period):
                    return
            if self.waiting and self._gen == gen != woken and \
                    (ready or time.perf_counter() >= self._deadline):
                woken = gen
                self._put_wake()

    def close(self) -> None:
        self._closed.set()
        self._waker.join(timeout=1.0)
        try:
            self._sub.undeclare()
        except Exception:  # the session is closed already
            pass
