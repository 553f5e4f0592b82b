"""The lockstep wire contract (vtrack.wire.lockstep): ticks and acks validated before use,
and the ack logic (registered clients, holders' ``until``), in-process."""

import json
import math

import pytest

from vtrack.wire.lockstep import Ack, AckGate, BadSample, Tick, parse_ack, parse_tick


def test_tick_round_trips_and_carries_the_frame_count():
    t = Tick(step=12, t_ns=48_000_000, frames=3)
    assert parse_tick(t.to_json().encode()) == t
    assert parse_tick(b'{"step": 0, "t_ns": 0}') == Tick(0, 0, 0)
    assert Tick(1, 4_000_000).t == pytest.approx(0.004)


@pytest.mark.parametrize("payload,reason", [
    (b'{"step":1e999,"t_ns":0}', "integer"),  # the OverflowError that killed the vehicle
    (b"{}", "missing 'step'"),
    (b'{"step":-1,"t_ns":0}', "outside"),
    (b'{"step":1.5,"t_ns":0}', "integer"),
    (b'{"step":true,"t_ns":0}', "integer"),
    (b'{"step":"3","t_ns":0}', "integer"),
    (b'[1,2]', "not an object"),
    (b"\xff\xfe", "not UTF-8"),
    (b"not json", "not JSON"),
    (b"[" * 100000, "bytes"),
    (b'{"step":1,"t_ns":0,"frames":-2}', "outside"),
])
def test_a_malformed_tick_is_a_bad_sample_with_its_reason(payload, reason):
    with pytest.raises(BadSample, match=reason):
        parse_tick(payload)


@pytest.mark.parametrize("payload", [
    b'{"step":1}', b'{"step":1,"client":""}', b'{"step":1,"client":5}',
    b'{"step":1,"client":"' + b"x" * 65 + b'"}', b'{"step":1,"client":"gcs","until":-1}',
])
def test_a_malformed_ack_is_a_bad_sample(payload):
    with pytest.raises(BadSample):
        parse_ack(payload)


def test_every_registered_client_must_answer_and_strangers_are_ignored():
    g = AckGate({"companion": False})
    assert not g.answered(0)
    assert not g.offer(Ack(0, "stranger"))
    assert not g.answered(0) and g.ignored == 1
    assert g.offer(Ack(0, "companion"))
    assert g.answered(0) and not g.answered(1)


def test_a_holders_until_releases_it_up_to_that_step_and_no_further():
    g = AckGate({"companion": False, "gcs": True})
    g.offer(Ack(0, "gcs", until=3))
    for s in range(3):
        g.offer(Ack(s, "companion"))
        assert g.answered(s), s
    g.offer(Ack(3, "companion"))
    assert not g.answered(3)  # the gcs promised up to, not including, step 3
    g.offer(Ack(3, "gcs"))
    assert g.answered(3)


def test_a_non_holder_cannot_release_the_clock_with_until():
    """A forged {"client": "companion", "until": N} no longer releases the clock."""
    g = AckGate({"companion": False})
    assert not g.offer(parse_ack(json.dumps({"step": 0, "client": "companion",
                                             "until": 10 ** 12})))
    assert g.ignored == 1 and not g.answered(0) and not g.answered(5)


def test_bookkeeping_is_bounded():
    g = AckGate({"companion": False})
    for s in range(1000):
        g.offer(Ack(s, "companion"))
        g.forget_before(s - 2)
    assert len(g._seen) <= 3


def test_pipelined_a_computing_client_lags_one_tick_but_a_holder_does_not():
    """Pipelined lockstep at tick S: the companion must have answered S − 1 (its commands
    for S arrive while the vehicle integrates S), the ground station that holds the clock
    S itself, so what it sends while holding applies at S in both modes."""
    g = AckGate({"companion": False, "gcs": True})
    assert not g.answered(0, lag=1)  # tick 0: everyone (max(0, S − 1) = 0)
    g.offer(Ack(0, "companion"))
    g.offer(Ack(0, "gcs", until=5))
    assert g.answered(0, lag=1) and g.answered(1, lag=1)  # companion's 0 is enough at 1
    assert not g.answered(2, lag=1) and g.waiting_for(2, lag=1) == ["companion"]
    for s in range(1, 5):
        g.offer(Ack(s, "companion"))
    assert g.answered(5, lag=1) is False  # the companion's 4 is in; the gcs's 5 is not
    assert g.waiting_for(5, lag=1) == ["gcs"]
    g.offer(Ack(5, "gcs", until=9))
    assert g.answered(5, lag=1)
    assert g.silent_for(6, now=10.0, since=9.0, lag=1) == 1.0  # companion's 5 awaited


def test_telemetry_stamps_round_trip_and_junk_is_no_stamp():
    from vtrack.wire.lockstep import parse_tel_stamp, tel_stamp

    assert parse_tel_stamp(tel_stamp(0)) == 0 and parse_tel_stamp(tel_stamp(2 ** 40)) == 2 ** 40
    for junk in (None, b"", b"-1", b"1e3", b"x" * 20, b"1" * 17, "Ω".encode()):
        assert parse_tel_stamp(junk) is None, junk


def test_a_companion_command_may_carry_the_tick_it_was_issued_at():
    from vtrack.wire.records import CommandError, CompanionCommand

    c = CompanionCommand.from_payload(json.dumps({"cmd": "follow", "args": {}, "step": 7}))
    assert c.step == 7 and json.loads(c.payload())["step"] == 7
    assert "step" not in json.loads(CompanionCommand("follow").payload())
    for bad in (-1, 1.5, True, "3", 2 ** 60):
        with pytest.raises(CommandError, match="step"):
            CompanionCommand.from_payload(json.dumps({"cmd": "follow", "step": bad}))


def test_a_holding_ground_station_keeps_the_newest_heartbeat_of_what_it_discards():
    """`sitl run` drops the telemetry it does not need between its steps; the autopilot's
    newest HEARTBEAT is kept, so a MAVLink step (param set) issued while it holds the
    clock (no fresh heartbeat can come) finds the vehicle (real bytes, pymavlink)."""
    from vtrack.wire.client import VehicleLink
    from vtrack.wire.mav import Codec, mavlink

    ap, other = Codec(1, 1), Codec(1, 154)
    hb = lambda c, s: c.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, s, 4, 3))  # noqa
    odom = ap.pack(mavlink.MAVLink_odometry_message(
        1, 1, 1, 0.1, 0.2, 0.3, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [math.nan] * 21,
        [math.nan] * 21, 0, 0, 0))
    samples = [hb(ap, 7) + odom, odom, hb(ap, 9), odom + hb(other, 5) + b"\xfd\x05junk"]
    link = VehicleLink(1, lambda b: None, lambda: [samples.pop(0) for _ in list(samples)],
                       lambda: None)
    assert link.discard() == 4 and not link.queue
    assert link.latest["HEARTBEAT"].custom_mode == 9  # the autopilot's, not the gimbal's
    assert link.discard() == 0 and link.latest["HEARTBEAT"].custom_mode == 9


def test_a_later_steps_ack_answers_a_lost_earlier_one():
    """One ack lost on the way (a loaded machine): the client, past that step, answers
    each re-published tick with the later step.  That answers the earlier one too (it
    cannot have computed step 113 without 112), so the clock goes on, and it is counted."""
    g = AckGate({"companion": False, "gcs": True})
    g.offer(Ack(None, "gcs", until=10 ** 9))          # the holder promised far ahead
    g.offer(Ack(111, "companion"))
    assert g.answered(112, lag=1) and g.late_answers == 0
    assert not g.answered(113, lag=1)                  # waits for 112 ...
    g.offer(Ack(113, "companion"))                     # ... whose ack was lost
    assert g.answered(113, lag=1) and g.late_answers == 1
    assert not g.answered(115, lag=1)                  # nothing later is assumed


def test_answered_in_one_pass_decides_as_waiting_for():
    # AckGate.answered (one pass, the vehicle's per-tick check) against its definition:
    # not waiting_for(step, lag), late_answers counted when a client answered only
    # through a later step; random gates, holders, promises, lost and late acks
    import random

    def reference(g, step, lag):
        if g.waiting_for(step, lag):
            return False, 0
        return True, 0 if all(g._answers(c, step, lag) for c in g.clients) else 1

    rng = random.Random(12)
    for _ in range(300):
        g = AckGate({}, admit=rng.randint(1, 3))
        names = ["companion", "gcs", "other", "late"]
        for _ in range(rng.randint(0, 30)):
            c = rng.choice(names)
            until = rng.choice([None, None, rng.randint(0, 40)])
            g.offer(Ack(rng.randint(0, 30), c, until))
        for step in range(0, 35):
            for lag in (0, 1, 2):
                want, inc = reference(g, step, lag)
                before = g.late_answers
                assert g.answered(step, lag) is want, (step, lag, g)
                assert g.late_answers - before == inc
