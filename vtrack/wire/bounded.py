"""A zenoh handler whose queue is bounded by bytes as well as by count.

zenoh's ``FifoChannel(n)`` bounds a subscriber's queue by samples only: 10^5 queued
samples of up to 64 KB each is gigabytes, and a flood of large malformed samples
(bench/zenoh_fuzz.py) took the vehicle from 87 to 755 MB and the companion from 55 to
803 MB.  :class:`BoundedChannel` holds at most ``maxlen`` samples *and* ``max_bytes``
bytes of payload + attachment; a sample that would go beyond is kept and the oldest
queued ones are dropped until it fits (a ring, as zenoh's ``RingChannel``: the reader
gets the newest), and one larger than ``max_bytes`` on its own is dropped.  Drops are
counted (``dropped``, ``dropped_bytes``); a query dropped from the queue is finalised
(``drop()``) so its caller is answered "no reply" at once instead of timing out.

The callback only does arithmetic and a deque append under a lock (no blocking work
in a zenoh callback, docs/DESIGN.md).  Same reading interface as zenoh's channels,
``try_recv()``, plus ``wait(timeout)`` (True once a sample is queued), which is what
:class:`vtrack.wire.wake.WakeChannel` adds to a lockstep hand-off.

    ch = BoundedChannel(max_bytes=8 << 20)
    sub = session.declare_subscriber(key, ch.handler())  # keep ``sub`` referenced
    while (s := ch.try_recv()) is not None: ...
    for s in ch.drain(): ...   # only what was queued when called (bounded per call)

Sizes are those of the payload and attachment as zenoh received them; what a queued
sample costs in memory is about that plus ~200 bytes of objects, so ``maxlen`` still
matters for floods of tiny samples.
"""

from __future__ import annotations

import collections
import threading

__all__ = ["BoundedChannel", "sample_bytes"]


def sample_bytes(s) -> int:
    """Bytes of a sample's (or query's) payload plus attachment."""
    n = 0
    p = getattr(s, "payload", None)
    if p is not None:
        n += len(p)
    a = getattr(s, "attachment", None)
    if a is not None:
        n += len(a)
    return n


def _finalise(x):
    drop = getattr(x, "drop", None)  # a Query: answer "no more replies" now
    if drop is not None:
        try:
            drop()
        except Exception:  # already finalised, session closing
            pass


class BoundedChannel:
    def __init__(self, maxlen: int = 100000, max_bytes: int = 8 << 20, on_sample=None):
        """``on_sample``: called (no argument) after each sample is queued, outside the
        lock, e.g. to wake a reader that waits on another channel (sitl vehicle's
        ``mavlink/in`` wakes its wait for acks)."""
        if maxlen < 1 or max_bytes < 1:
            raise ValueError("maxlen and max_bytes must be at least 1")
        self.maxlen, self.max_bytes = int(maxlen), int(max_bytes)
        self._on_sample = on_sample
        self._q: collections.deque = collections.deque()  # (sample, bytes)
        self._lock = threading.Lock()
        self._ev = threading.Event()
        self.bytes = 0            # bytes queued now
        self.high_bytes = 0       # the most ever queued
        self.dropped = 0          # samples dropped (over maxlen or max_bytes)
        self.dropped_bytes = 0

    def callback(self, sample) -> None:
        n = sample_bytes(sample)
        out = []
        with self._lock:
            if n > self.max_bytes:
                self.dropped += 1
                self.dropped_bytes += n
                out.append(sample)
            else:
                self._q.append((sample, n))
                self.bytes += n
                while self.bytes > self.max_bytes or len(self._q) > self.maxlen:
                    old, m = self._q.popleft()
                    self.bytes -= m
                    self.dropped += 1
                    self.dropped_bytes += m
                    out.append(old)
                self.high_bytes = max(self.high_bytes, self.bytes)
                self._ev.set()
        for x in out:
            _finalise(x)
        if self._on_sample is not None:
            self._on_sample()

    def handler(self):
        """The zenoh handler to declare with: :meth:`callback` called *directly* on the
        session's receiving thread (``Callback(..., indirect=False)``).  zenoh-python's
        default runs each Python callback on a thread of its own, which does not keep the
        arrival order across subscribers: a lockstep tick then overtook the telemetry
        published before it (runs differed from run to run).  Direct is safe here: the
        callback is a deque append under a lock."""
        import zenoh

        return zenoh.handlers.Callback(self.callback, indirect=False)

    def try_recv(self):
        with self._lock:
            if self._q:
                s, n = self._q.popleft()
                self.bytes -= n
                return s
            self._ev.clear()
            return None

    def drain(self):
        """The samples queued when called, oldest first; those that arrive meanwhile wait
        for the next call.  Bounded work for the reader: under a flood that refills the
        queue as fast as it is read, ``while try_recv()`` never ends (a fuzzed companion's
        control loop stayed in it for 21 s; bench/zenoh_fuzz.py)."""
        for _ in range(len(self._q)):
            s = self.try_recv()
            if s is None:
                return
            yield s

    def wait(self, timeout: float) -> bool:
        """Block until a sample is queued (True) or ``timeout`` s pass (False)."""
        if self._q:
            return True
        return self._ev.wait(timeout)

    def __len__(self) -> int:
        return len(self._q)

    def stats(self) -> dict:
        return {"dropped": self.dropped, "dropped_bytes": self.dropped_bytes,
                "high_bytes": self.high_bytes}
