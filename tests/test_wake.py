"""``WakeChannel.wake``: the vehicle's wait for acks is woken by a ``mavlink/in`` sample
too (vtrack/vehicle/vehicle_process.py), so it needs no 1 ms poll to read its input."""

import threading
import time

from vtrack.wire.wake import WakeChannel


class _Sample:
    payload = b'{"step": 0, "client": "c"}'
    attachment = None


def test_wake_returns_a_waiting_reader_at_once_and_the_next_empty_read_rearms_it():
    ch = WakeChannel(16, 1 << 16)
    assert ch.try_recv() is None and ch.wait(0.0) is False  # armed, nothing queued
    woke = {}

    def reader():
        woke["got"] = ch.wait(30.0)  # far longer than any test may take: woken, not timed out

    t = threading.Thread(target=reader)
    t.start()
    ch.wake()
    t.join(30.0)
    assert not t.is_alive() and woke["got"] is True
    assert ch.try_recv() is None  # nothing queued: the wake-up is spent ...
    assert ch.wait(0.0) is False  # ... and the wait is armed again
    ch.callback(_Sample())  # an ack still wakes it and is read
    assert ch.wait(0.0) is True and ch.try_recv() is not None


def test_the_vehicle_wait_for_acks_is_woken_by_input_not_by_its_poll_timeout():
    from vtrack.vehicle import vehicle_process as vpm

    acks = WakeChannel(16, 1 << 16)
    sub_in = vpm._in_channel(16, 1 << 16, acks.wake)
    served = []

    def while_waiting():
        served.append(sub_in.try_recv())
        if len(served) == 2:  # the input that arrived woke the wait: now the ack
            acks.callback(type("S", (), {"payload": _Ack(b'{"step": 0, "client": "c"}'),
                                         "attachment": None})())

    def feeder():
        while not served:
            time.sleep(0.001)
        sub_in.callback(_Sample())  # a mavlink/in sample (the vehicle's own queue)

    f = threading.Thread(target=feeder)
    f.start()
    res, stop = {}, {"flag": False}
    w = threading.Thread(target=lambda: res.setdefault("ok", vpm._await_acks(
        acks, 0, 1, 7200.0, stop, while_waiting, lambda: None, {},
        poll_s=3600.0)), daemon=True)  # a poll that never fires here: only the wake-up can
    w.start()
    w.join(120.0)  # (a liveness bound, an hour below the poll's, not a timing)
    stop["flag"] = True
    f.join()
    assert not w.is_alive() and res["ok"] is True and len(served) == 2
    assert served[0] is None and served[1] is not None  # read the input it was woken by


class _Ack(bytes):
    def to_bytes(self):
        return bytes(self)
