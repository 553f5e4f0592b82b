"""``HandoffChannel`` (vtrack/wire/handoff.py): the lockstep hand-off queued on zenoh's side
and read by a thread blocked in ``recv()``.  Real zenoh sessions (two, over loopback TCP),
real UDP sockets; the bounds below are liveness bounds (minutes), never timings."""

import socket
import threading

import pytest

from vtrack.wire.handoff import HandoffChannel
from vtrack.wire.session import open_session
from vehicle_helpers import free_port

LIVE = 120.0  # a liveness bound: far above any wait these tests can take


@pytest.fixture
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"  # this worker's own ports (vehicle_helpers)
    a = open_session(listen=[ep])
    b = open_session(connect=[ep])
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _wait_in_thread(ch, timeout):
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("r", ch.wait(timeout)), daemon=True)
    t.start()
    return t, out


def _until_blocked(ch):
    ev = threading.Event()
    while not ch.waiting:
        ev.wait(0.001)


def test_a_remote_sample_ends_the_wait_and_reads_in_order(sessions):
    a, b = sessions
    ch = HandoffChannel(a, "ho/t/ack", capacity=64)
    try:
        pub = b.declare_publisher("ho/t/ack")
        t, out = _wait_in_thread(ch, 3600.0)  # a timeout that never fires here
        _until_blocked(ch)
        while t.is_alive():  # until the subscription has reached the other session
            pub.put(b"first")
            t.join(0.05)
        assert out["r"] is True
        got = []
        while (s := ch.try_recv()) is not None:
            got.append(s.payload.to_bytes())
        assert got and set(got) == {b"first"}
        for i in range(20):
            pub.put(b"%d" % i, attachment=b"att")
        seen = []
        while len(seen) < 20:
            assert ch.wait(LIVE) or True  # (a wake may end a wait without a sample)
            while (s := ch.try_recv()) is not None:
                seen.append(s)
        assert [s.payload.to_bytes() for s in seen] == [b"%d" % i for i in range(20)]
        assert all(s.attachment.to_bytes() == b"att" for s in seen)
    finally:
        ch.close()


def test_wake_ends_a_blocked_wait_without_a_sample_and_is_never_on_the_wire(sessions):
    a, b = sessions
    heard = []
    sub = b.declare_subscriber("ho/w/ack", lambda s: heard.append(s))
    ch = HandoffChannel(a, "ho/w/ack")
    try:
        ch.wake()  # not blocked: nothing sent
        assert ch.wakes == 0
        t, out = _wait_in_thread(ch, 3600.0)
        _until_blocked(ch)
        ch.wake()
        t.join(LIVE)
        assert not t.is_alive() and out["r"] is False and ch.wakes == 1
        assert ch.try_recv() is None  # the wake sample is not a sample
        b.put("ho/w/ack", b"marker")  # b's own put reaches b's subscriber ...
        while not heard:
            threading.Event().wait(0.01)
        assert [s.payload.to_bytes() for s in heard] == [b"marker"]  # ... the wake never did
    finally:
        ch.close()
        sub.undeclare()


def test_a_wildcard_channel_wakes_on_its_wake_key_and_set_is_latched(sessions):
    """``sitl fleet``'s ack hub: one channel on ``…/*/ack`` (a wildcard is not put on, so
    its wakes go to ``wake_key``); ``set()`` ends a blocked wait, and a ``set()`` while
    nobody waits ends the next wait at once until ``clear()`` (as threading.Event)."""
    a, b = sessions
    ch = HandoffChannel(a, "ho/f/*/ack", wake_key="ho/f/wake/ack")
    try:
        ch.set()  # nobody waits: latched, nothing sent
        assert ch.wakes == 0 and ch.pending
        assert ch.wait(3600.0) is False  # returns at once (the latch), not a timeout
        assert ch.wait(3600.0) is False  # still set
        ch.clear()
        t, out = _wait_in_thread(ch, 3600.0)
        _until_blocked(ch)
        ch.set()  # blocked: a wake sample on wake_key, which the wildcard matches
        t.join(LIVE)
        assert not t.is_alive() and out["r"] is False and ch.wakes == 1
        ch.clear()
        assert ch.try_recv() is None
        pub = b.declare_publisher("ho/f/7/ack")
        t, out = _wait_in_thread(ch, 3600.0)
        _until_blocked(ch)
        while t.is_alive():  # until the subscription has reached the other session
            pub.put(b"ack")
            t.join(0.05)
        assert out["r"] is True
        smp = ch.try_recv()
        assert smp.payload.to_bytes() == b"ack" and str(smp.key_expr) == "ho/f/7/ack"
    finally:
        ch.close()


def test_the_waker_ends_a_wait_past_its_deadline(sessions):
    a, _ = sessions
    ch = HandoffChannel(a, "ho/d/ack", period_s=0.01)
    try:
        t, out = _wait_in_thread(ch, 0.0)  # due at once: the waker's next look ends it
        t.join(LIVE)
        assert not t.is_alive() and out["r"] is False and ch.wakes >= 1
    finally:
        ch.close()


def test_a_udp_datagram_wakes_a_blocked_wait(sessions):
    a, _ = sessions
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ch = HandoffChannel(a, "ho/u/ack", sockets=[rx])
    try:
        t, out = _wait_in_thread(ch, 3600.0)
        _until_blocked(ch)
        tx.sendto(b"mavlink", rx.getsockname())
        t.join(LIVE)
        assert not t.is_alive() and out["r"] is False and ch.wakes == 1
        assert rx.recv(100) == b"mavlink"  # still there for the reader
    finally:
        ch.close()
        rx.close()
        tx.close()


def test_a_flood_keeps_at_most_capacity_samples_the_newest_in_order(sessions):
    a, b = sessions
    ch = HandoffChannel(a, "ho/f/ack", capacity=16)
    arrived = threading.Event()  # a second subscriber in the same session: all delivered
    count = a.declare_subscriber("ho/f/ack", lambda s: s.payload.to_bytes() == b"last"
                                 and arrived.set())
    try:
        # blocking: on a starved machine zenoh's default congestion control (Drop) may drop
        # the flood's newest samples and the end marker at the sender; what is tested is
        # the receiving ring, so every sample must leave b
        import zenoh
        pub = b.declare_publisher("ho/f/ack", congestion_control=zenoh.CongestionControl.BLOCK)
        while True:  # until the subscription has reached b
            pub.put(b"probe")
            if ch.wait(0.0):
                break
        while ch.try_recv() is not None:
            pass
        n = 2000
        for i in range(n):
            pub.put(b"%06d" % i + b"x" * 1000)
        pub.put(b"last")
        assert arrived.wait(LIVE)  # every sample has reached session a: none being read
        got = []
        while not got or got[-1] != b"last":
            ch.wait(LIVE)
            while (s := ch.try_recv()) is not None:
                got.append(s.payload.to_bytes())
        assert len(got) <= 16 + 1  # the ring held at most its capacity (+ the one in flight)
        nums = [int(g[:6]) for g in got[:-1]]
        assert nums == sorted(nums) and nums[-1] == n - 1  # the newest, in order
    finally:
        ch.close()
        count.undeclare()


class _In:
    payload = b"\xfd mavlink"
    attachment = None


@pytest.mark.parametrize("serve_last", [True, False])
def test_input_queued_before_the_ack_is_served_in_the_wait(sessions, serve_last):
    """sitl vehicle's wait for acks on a HandoffChannel: a client's mavlink/in queued before
    its ack is served by the wait even when the ack is read first (``serve_last``), so the
    replies go out stamped for the next tick in every run (test_vehicle_process's
    byte-identical lockstep runs)."""
    from vtrack.vehicle import vehicle_process as vpm

    a, b = sessions
    acks = HandoffChannel(a, "ho/v/ack")
    sub_in = vpm._in_channel(16, 1 << 16, acks.wake)
    try:
        pub = b.declare_publisher("ho/v/ack")
        while not pub.matching_status.matching:
            threading.Event().wait(0.01)
        sub_in.callback(_In())  # the input, queued before the ack (not waiting: no wake)
        pub.put(b'{"step": 0, "client": "c"}')
        while not acks.wait(LIVE):  # the ack is in the ring: nothing served yet
            pass
        served = []
        ok = vpm._await_acks(acks, 0, 1, 7200.0, {"flag": False},
                             lambda: served.extend(sub_in.drain()), lambda: None, {},
                             poll_s=3600.0, serve_last=serve_last)
        assert ok is True
        assert len(served) == (1 if serve_last else 0)
    finally:
        acks.close()
