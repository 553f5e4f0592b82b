"""A lockstep companion whose counted camera frame never comes (a real companion
process, a real zenoh session standing in for the vehicle's clock: the vehicle itself
never loses one, so the loss is made here)."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from vtrack.wire import keys
from vtrack.wire.lockstep import Tick, parse_ack
from vtrack.wire.session import open_session
from vtrack.wire.wake import WakeChannel

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


@pytest.mark.slow
def test_a_frame_that_never_comes_is_counted_lost_once_not_waited_for_at_every_tick(tmp_path):
    port = 17000 + os.getpid() % 2000
    ep = f"tcp/127.0.0.1:{port}"
    s = open_session(listen=[ep])
    acks = WakeChannel()
    sub = s.declare_subscriber(keys.key("clock/ack", 1), acks.callback)
    clk = s.declare_publisher(keys.key("clock", 1), express=True)
    stats = tmp_path / "companion.json"
    log = open(tmp_path / "companion.log", "w")
    comp = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "companion", "--lockstep",
                             "--connect", ep, "--stats-out", str(stats),
                             "--vehicle-timeout", "120"], env=ENV, stderr=log)

    def answered(step, frames, within):
        tick = Tick(step, int(step * 4e6), frames).to_json()
        deadline = time.monotonic() + within
        next_pub = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() > next_pub:  # re-published, as the vehicle does
                clk.put(tick)
                next_pub = time.monotonic() + 0.25
            smp = acks.try_recv()
            if smp is None:
                acks.wait(0.01)
                continue
            a = parse_ack(smp.payload.to_bytes())
            if not a.alive and a.step == step:
                return True
        return False

    try:
        assert answered(0, 0, 120), (tmp_path / "companion.log").read_text()[-2000:]
        # tick 1 counts a frame nobody publishes: answered after the companion's 5 s
        assert answered(1, 1, 120)
        # and tick 2 (the same count) at once: the lost frame is not waited for again
        t0 = time.monotonic()
        assert answered(2, 1, 120) and answered(3, 1, 120)
        t_after = time.monotonic() - t0
    finally:
        comp.send_signal(signal.SIGINT)
        comp.wait(60)
        log.close()
        sub.undeclare()
        s.close()
    text = (tmp_path / "companion.log").read_text()
    assert "tick 1: 1 camera frame(s) the vehicle published never arrived" in text, text[-2000:]
    assert text.count("never arrived") == 1
    assert json.loads(stats.read_text())["frames_missing"] == 1
    print(f"ticks 2 and 3 answered {t_after:.2f} s wall after the loss")
