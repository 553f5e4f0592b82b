"""Liveness both ways (issue 13, point 7), with real processes: a companion whose vehicle
is SIGKILLed mid-follow leaves "following" within its stated bound, closes its log
(readable) and exits; ``sitl run``'s children end when it is SIGKILLed; a long command in
lockstep does not trip the vehicle's ack timeout (keep-alive).  Deadlines are generous
and polled; no wall time is asserted."""

import json
import os
import subprocess
import sys
import time

import cv2
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.reference import save_intrinsics
from vtrack.vehicle.camera.reference import leader_reference_view
from vtrack.wire import keys
from vtrack.wire.lockstep import Ack, AckGate, BadSample, parse_ack
from vtrack.wire.session import open_session
from vehicle_helpers import ROOT, VehicleProcess, children_of, proc_gone

ENV = dict(os.environ, PYTHONPATH=str(ROOT))


# ------------------------------------------------------------------ the contract, in-process


def test_keepalive_parses_and_never_answers_a_tick():
    a = parse_ack(b'{"client": "companion", "alive": true}')
    assert a == Ack(None, "companion", None, True) and parse_ack(a.to_json()) == a
    for bad in (b'{"client": "c", "alive": 1}', b'{"client": "c", "alive": true, "step": 3}',
                b'{"client": "c", "alive": true, "until": 9}'):
        with pytest.raises(BadSample):
            parse_ack(bad)
    g = AckGate({"companion": False})
    assert g.offer(a, now=5.0) and not g.answered(0) and g.last_alive["companion"] == 5.0


def test_the_gate_times_out_on_silence_not_on_work():
    g = AckGate({}, admit=2, started=0.0)
    assert g.waiting_for(0) == ["?", "?"] and g.silent_for(0, 10.0) == 10.0
    g.offer(Ack(0, "companion"), now=1.0)
    g.offer(Ack(0, "gcs", until=100), now=1.0)
    assert g.answered(0) and g.clients == {"companion": True, "gcs": True}
    assert not g.offer(Ack(0, "stranger"), now=1.0)  # the slots are taken
    # step 1: the companion is busy for 100 s but alive every 0.5 s: never silent > 0.5 s
    t = 1.0
    while t < 101.0:
        t += 0.5
        g.offer(parse_ack('{"client": "companion", "alive": true}'), now=t)
        assert g.silent_for(1, t + 0.4, since=1.0) < 1.0
    assert g.silent_for(1, t + 30.0, since=1.0) == pytest.approx(30.0)
    # the holder released for 99 steps is not silent the moment the clock reaches it
    g.offer(Ack(99, "companion"), now=200.0)
    assert g.waiting_for(100) == ["companion", "gcs"]
    assert g.silent_for(100, 201.0, since=200.0) == pytest.approx(1.0)


def test_our_own_sleep_is_not_the_vehicles_silence():
    """A companion SIGSTOPped for 8 s (issue 13's trial) finds, on SIGCONT, the vehicle
    unheard for 8 s while its samples wait unread in the queues: that gap is its own, so
    the silence count starts again at the first check after it; a vehicle that stays
    silent from there is lost one bound later, as one killed while we run."""
    from vtrack.companion.links import Liveness

    a = Liveness(3.0)
    t = 0.0
    assert not a.lost(t)  # never heard: never lost
    a.heard(t)
    while t < 2.0:  # heard every period
        t += 0.01
        a.heard(t)
        assert not a.lost(t)
    t += 8.0  # stopped: no check for 8 s
    assert not a.lost(t) and a.asleep == 1
    while t < 12.9:  # the vehicle really is gone now: checked every period
        t += 0.01
        assert not a.lost(t)
    t += 0.2
    assert a.lost(t) and a.asleep == 1  # 3 s after we woke
    b = Liveness(3.0)  # checked all along: lost 3 s after the last sample
    b.heard(0.0)
    t = 0.0
    while not b.lost(t):
        t += 0.01
    assert t == pytest.approx(3.0, abs=0.011) and b.asleep == 0
    c = Liveness(3.0)  # a loop starved all the time (checks 0.6 s apart), vehicle dead
    c.heard(0.0)
    t = 0.0
    while not c.lost(t):
        t += 0.6
        assert t < 2 * 3.0 + 0.6 + 1e-9
    assert c.asleep == 1


# ------------------------------------------------------------------ real processes


def _reference(tmp):
    sc = scenario.load("leader-follow")
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp / "ref.png"), img)
    save_intrinsics(tmp / "ref.yaml", K.A, (K.width, K.height))


@pytest.mark.slow
@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_killed_vehicle_is_noticed_the_follow_ends_and_the_log_is_readable(tmp_path, clock):
    import zenoh

    _reference(tmp_path)
    bound = 3.0
    vargs = ["--clock", clock, "--start", "air", "--no-udp"]
    with VehicleProcess(*vargs) as vp:
        s = open_session(connect=[vp.endpoint])
        st = s.declare_subscriber(keys.key("companion/state", 1),
                                  zenoh.handlers.FifoChannel(10 ** 5))
        comp = subprocess.Popen(
            [sys.executable, "-m", "vtrack.cli", "companion", "--reference",
             str(tmp_path / "ref.png"), "--intrinsics", str(tmp_path / "ref.yaml"), "--follow",
             "--connect", vp.endpoint, "--data-dir", str(tmp_path), "--record", "log",
             "--vehicle-timeout", f"{bound:g}", "--stats-out", str(tmp_path / "comp.json")]
            + (["--lockstep"] if clock == "lockstep" else []),
            env=ENV, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 240
            following = False
            while not following:
                assert comp.poll() is None and time.monotonic() < deadline, "never followed"
                smp = st.try_recv()
                if smp is None:
                    time.sleep(0.01)
                    continue
                following = json.loads(smp.payload.to_bytes())["mode"] == "following"
            vp.proc.kill()  # SIGKILL mid-follow
            t_kill = time.monotonic()
            vp.proc.wait()
            _, err = comp.communicate(timeout=120)
            t_exit = time.monotonic() - t_kill
        finally:
            if comp.poll() is None:
                comp.kill()
            s.close()
    print(f"{clock}: companion out after the vehicle's SIGKILL in {t_exit:.2f} s wall "
          f"(bound {bound:g} s + its loop)")
    assert comp.returncode == 3, err[-2000:]
    assert "vehicle lost" in err.strip().splitlines()[-1], err[-2000:]
    summ = json.loads((tmp_path / "comp.json").read_text())
    assert summ["mode"] == "stopped" and "vehicle_lost" in summ
    from vtrack.logs.reader import load
    log = load(tmp_path / "log" / "flight.mcap", ["/companion/state"])
    modes = [o["mode"] for _t, o in log["/companion/state"]]
    assert "following" in modes and modes[-1] == "stopped"


@pytest.mark.slow
def test_the_children_of_a_killed_sitl_run_end(tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                          "--duration", "600", "--out", str(out), "--no-report",
                          "--no-progress"], env=ENV, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        while not (out / "flight.mcap").is_file():
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        kids = children_of(p.pid)
        assert len(kids) == 2, kids
        p.kill()
        p.wait()
        t0 = time.monotonic()
        while not all(proc_gone(k) for k in kids):
            assert time.monotonic() - t0 < 60, [k for k in kids if not proc_gone(k)]
            time.sleep(0.05)
        print(f"sitl run SIGKILL: both children gone after {time.monotonic() - t0:.2f} s")
    finally:
        if p.poll() is None:
            p.kill()


class _FakeAcks:
    """A clock/ack subscriber: keep-alives from a busy companion for ``busy_s`` of
    (fake) wall time, then its ack; the time moves only as the vehicle polls."""

    def __init__(self, clock, busy_s, step, alive_every=0.5):
        self.clock, self.busy_s, self.step, self.every = clock, busy_s, step, alive_every
        self.next_alive = alive_every

    def try_recv(self):
        t = self.clock["t"]
        if t >= self.busy_s:
            self.busy_s = float("inf")
            return _Sample(Ack(self.step, "companion").to_json())
        if t >= self.next_alive:
            self.next_alive += self.every
            return _Sample('{"client": "companion", "alive": true}')
        return None


class _Sample:
    def __init__(self, text):
        self.payload = type("P", (), {"to_bytes": lambda _s: text.encode()})()


@pytest.mark.parametrize("alive_every,ok", [(0.5, True), (None, False)])
def test_the_vehicle_waits_for_a_busy_client_that_keeps_alive(monkeypatch, alive_every, ok):
    """vehicle_process._await_acks with a fake clock: a companion busy 100 s with a 2 s
    timeout holds the clock as long as it keeps alive, and is timed out when silent."""
    from vtrack.vehicle import vehicle_process as vpm

    clock = {"t": 0.0}
    monkeypatch.setattr(vpm.time, "perf_counter", lambda: clock["t"])

    def tick_time(_s):
        clock["t"] += 0.01
    monkeypatch.setattr(vpm.time, "sleep", tick_time)
    sub = _FakeAcks(clock, 100.0, 0, alive_every if alive_every else float("inf"))
    if alive_every is None:
        sub.next_alive = float("inf")
    state = {}
    got = vpm._await_acks(sub, 0, 1, 2.0, {"flag": False}, lambda: None, lambda: None, state)
    assert got is ok and (clock["t"] >= 100.0) is ok
    if ok:  # the next step: answered by the next ack only
        sub.busy_s, sub.step = clock["t"] + 1.0, 1
        assert vpm._await_acks(sub, 1, 1, 2.0, {"flag": False}, lambda: None, lambda: None,
                               state)


def test_heavy_commands_are_prepared_off_the_control_thread_and_applied_on_it():
    """CommandWorker: the control thread never waits for a reference load; its result is
    applied (and replied) by the control thread at a later period."""
    import threading

    from vtrack import config as scn
    from vtrack.companion.config import CompanionConfig
    from vtrack.companion.core import Companion
    from vtrack.companion.process import CommandWorker
    from vtrack.wire.records import CompanionCommand

    sc = scn.load("leader-follow")
    c = Companion(sc, None, CompanionConfig.from_scenario(sc))
    gate, where = threading.Event(), {}

    def slow_prepare(comp, cmd):
        where["prepare"] = threading.current_thread().name
        gate.wait(30)

        def apply(comp):
            where["apply"] = threading.current_thread().name
            from vtrack.wire.records import CompanionReply
            return CompanionReply.accept(done=True)
        return apply

    class Query:
        key_expr, replies, dropped = "k", [], False

        def reply(self, k, text):
            self.replies.append(text)

        def drop(self):
            self.dropped = True

    w = CommandWorker(c)
    w._prepare = slow_prepare
    q = Query()
    w.submit(q, CompanionCommand("sequence.load", {"path": "x"}))
    periods = 0
    while "prepare" not in where:
        assert w.apply_done() == 0
        periods += 1
    for _ in range(100):  # the control thread runs on while the command works
        assert w.apply_done() == 0 and not q.replies
    gate.set()
    deadline = time.monotonic() + 30
    while not q.replies:
        w.apply_done()
        assert time.monotonic() < deadline
    w.close()
    assert where == {"prepare": "commands", "apply": threading.current_thread().name}
    assert json.loads(q.replies[0])["ok"] and q.dropped and c.counts["commands"] == 1


@pytest.mark.slow
def test_a_start_up_longer_than_the_timeout_held_at_tick_0_does_not_stop_the_vehicle(tmp_path):
    """Issue 12: a companion measuring a desired sequence at tick 0 (sitl run holds the
    clock there for its t = 0 commands) for longer than the vehicle's lockstep timeout.
    Here the client is this test: keep-alives only, for 2.5× the vehicle's 2 s silence
    bound, then its ack of step 0; the vehicle waits, takes the ack, runs on, and says
    what the start-up cost (vehicle.json ``startup_*``, summary.json's start-up fields)."""
    import zenoh

    from vtrack.wire.lockstep import KEEPALIVE_S, keepalive_json, parse_tick

    stats = tmp_path / "vehicle.json"
    with VehicleProcess("--clock", "lockstep", "--lockstep-clients", "1", "--lockstep-timeout",
                        "2", "--no-camera", "--no-udp", "--duration", "0.2",
                        stats=stats) as vp:
        s = open_session(connect=[vp.endpoint])
        try:
            clk = s.declare_subscriber(keys.key("clock", 1), zenoh.handlers.FifoChannel(10 ** 4))
            ack = s.declare_publisher(keys.key("clock/ack", 1))
            held = time.monotonic() + 5.0  # "measuring": 2.5 × the timeout, alive only
            while time.monotonic() < held:
                assert vp.proc.poll() is None, vp.proc.stderr.read()[-2000:]
                ack.put(keepalive_json("companion"))
                time.sleep(KEEPALIVE_S / 2)
            steps = set()
            deadline = time.monotonic() + 120
            while vp.proc.poll() is None and time.monotonic() < deadline:
                smp = clk.try_recv()
                if smp is None:
                    time.sleep(0.001)
                    continue
                st = parse_tick(smp.payload.to_bytes()).step
                if st not in steps:
                    steps.add(st)
                    ack.put(Ack(st, "companion").to_json())
        finally:
            s.close()
        assert vp.stop() == 0, vp.stderr[-2000:]
    v = json.loads(stats.read_text())
    n = v["lockstep_ticks"]  # (0.2 s at the vehicle's own period)
    assert v["lockstep_timeouts"] == 0 and n >= 2 and steps == set(range(n)), (v, steps)
    assert 0 < v["startup_cpu_s"] <= v["cpu_s"] and v["startup_wall_s"] > 0, v
