"""vtrack/wire/bounded.py with a real zenoh session: a flood of large samples on a
subscribed key stays within the queue's byte bound (the oldest dropped, counted), small
ones still pass, and a query dropped from a full command queue is answered at once."""

import time

import pytest

from vtrack.wire.bounded import BoundedChannel
from vtrack.wire.session import open_session


@pytest.fixture
def session():
    s = open_session()
    yield s
    s.close()


def _until(fn, timeout=30.0):
    t0 = time.monotonic()
    while not fn():
        assert time.monotonic() - t0 < timeout
        time.sleep(0.01)


def test_a_flood_of_large_samples_is_bounded_by_bytes(session):
    ch = BoundedChannel(maxlen=100000, max_bytes=1 << 20)
    sub = session.declare_subscriber("vtrack/test/bounded", ch.callback)  # noqa: F841
    pub = session.declare_publisher("vtrack/test/bounded")
    big = bytes(60000)
    for i in range(200):  # 12 MB, nobody reading
        pub.put(big, attachment=b"%d" % i)
    _until(lambda: ch.dropped + len(ch) >= 200)
    assert ch.bytes <= 1 << 20 and ch.high_bytes <= 1 << 20
    assert len(ch) == (1 << 20) // (60000 + 3)  # as many as fit, no more
    assert ch.dropped == 200 - len(ch) and ch.dropped_bytes >= ch.dropped * 60000
    # the newest are kept, in order
    got = []
    while (s := ch.try_recv()) is not None:
        got.append(int(s.attachment.to_bytes()))
    assert got == list(range(200 - len(got), 200)) and ch.bytes == 0
    # a sample larger than the whole bound is dropped; small ones pass again
    pub.put(bytes(2 << 20))
    pub.put(b"small")
    _until(lambda: len(ch) == 1)
    assert ch.try_recv().payload.to_bytes() == b"small"
    assert ch.dropped == 200 - len(got) + 1


def test_a_count_bound_still_holds_for_tiny_samples(session):
    ch = BoundedChannel(maxlen=10, max_bytes=1 << 20)
    sub = session.declare_subscriber("vtrack/test/tiny", ch.callback)  # noqa: F841
    pub = session.declare_publisher("vtrack/test/tiny")
    for i in range(50):
        pub.put(b"%d" % i)
    _until(lambda: ch.dropped + len(ch) >= 50)
    assert len(ch) == 10 and ch.dropped == 40
    assert [int(ch.try_recv().payload.to_bytes()) for _ in range(10)] == list(range(40, 50))


def test_a_query_dropped_from_a_full_queue_is_answered_at_once(session):
    ch = BoundedChannel(maxlen=1, max_bytes=1 << 20)
    q = session.declare_queryable("vtrack/test/cmd", ch.callback)  # noqa: F841
    # long query timeouts: were the evicted query not finalised, its caller would wait
    # the full 600 s here (and the suite would overrun) instead of hearing "done" at once
    first = session.get("vtrack/test/cmd", payload=b"1", timeout=600.0)
    _until(lambda: len(ch) == 1)
    second = session.get("vtrack/test/cmd", payload=b"2", timeout=600.0)
    # the queue holds one: the first query is evicted (finalised): no reply
    assert list(first) == []
    assert ch.dropped == 1
    held = ch.try_recv()
    assert held.payload.to_bytes() == b"2"
    held.reply(held.key_expr, b"ok")
    held.drop()
    assert [r.ok.payload.to_bytes() for r in second] == [b"ok"]


def test_drain_takes_only_what_was_queued_when_called(session):
    """A reader under a flood that refills the queue as fast as it reads it still gets
    out of its loop: ``drain()`` yields the samples queued when called, and those that
    arrive meanwhile wait, in order, for the next call (a fuzzed companion's control
    loop stayed in ``while try_recv()`` for 21 s)."""
    ch = BoundedChannel(maxlen=1000, max_bytes=1 << 20)
    sub = session.declare_subscriber("vtrack/test/drain", ch.callback)  # noqa: F841
    pub = session.declare_publisher("vtrack/test/drain")
    for i in range(10):
        pub.put(b"%d" % i)
    _until(lambda: len(ch) == 10)
    first = []
    for s in ch.drain():
        first.append(int(s.payload.to_bytes()))
        pub.put(b"%d" % (100 + len(first)))  # the flood goes on while we read
    assert first == list(range(10))
    _until(lambda: len(ch) == 10)
    assert [int(s.payload.to_bytes()) for s in ch.drain()] == list(range(101, 111))
    assert list(ch.drain()) == []
