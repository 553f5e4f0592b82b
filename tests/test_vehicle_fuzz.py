"""Bad input to `sitl vehicle`: 10^4+ random and mutated frames over zenoh, then a check
that nothing changed state and the vehicle still flies normally."""

import json
import math
import random

import pytest

from vtrack.wire.client import VehicleLink
from vtrack.wire.mav import PX4, Codec, mavlink as A
from vehicle_helpers import VehicleProcess

NAN = math.nan


def valid_frames():
    """Well-formed packets that would change state if they were accepted as they are."""
    c = Codec(255, 190)
    cl = lambda cmd, *p: A.MAVLink_command_long_message(1, 1, cmd, 0, *p)  # noqa: E731
    return [c.pack(m) for m in (
        cl(A.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0),
        cl(A.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN),
        cl(A.MAV_CMD_DO_SET_MODE, 1, PX4.MAIN_OFFBOARD, 0, 0, 0, 0, 0),
        cl(A.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0),
        A.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.5),
        A.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111111000, 1, 2, -3,
                                                        0, 0, 0, 0, 0, 0, 0, 0),
        A.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.0, 9),
        A.MAVLink_gimbal_manager_set_attitude_message(1, 1, 0, 0, [NAN] * 4, 0.2, 0.3, 0.0),
    )]


def semantically_bad():
    """Well-formed packets whose content must be refused or ignored."""
    c = Codec(255, 190)
    cl = lambda sysid, cmd, *p: A.MAVLink_command_long_message(sysid, 1, cmd, 0, *p)  # noqa: E731
    return [c.pack(m) for m in (
        cl(2, A.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0),  # another system
        cl(1, A.MAV_CMD_COMPONENT_ARM_DISARM, NAN, 0, 0, 0, 0, 0, 0),  # NaN
        cl(1, A.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e9),  # disarmed, absurd altitude
        cl(1, A.MAV_CMD_DO_SET_MODE, 1, PX4.MAIN_OFFBOARD, 0, 0, 0, 0, 0),  # no stream
        cl(1, A.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 1e6, 0, 0, 0, 0, 0),
        cl(1, A.MAV_CMD_REQUEST_MESSAGE, 1e12, 0, 0, 0, 0, 0, 0),
        A.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], NAN, 0, 0, 0.5),
        A.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 7.0),
        A.MAVLink_set_attitude_target_message(0, 1, 1, 0, [NAN, 0, 0, 0], 0, 0, 0, 0.5),
        A.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111111000, NAN, 0, 0,
                                                        0, 0, 0, 0, 0, 0, 0, 0),
        A.MAVLink_set_position_target_local_ned_message(0, 1, 1, 7, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                        0, 0, 0),
        A.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", NAN, 9),
        A.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 1e6, 9),
        A.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9),
        A.MAVLink_gimbal_manager_set_attitude_message(1, 1, 0, 0, [NAN] * 4, 1e6, 0, 0),
        A.MAVLink_gimbal_manager_set_pitchyaw_message(1, 1, 0, 0, NAN, NAN, NAN, NAN),
    )]


def mutate(rng, frame: bytes, breaking_only: bool = False) -> bytes:
    """A damaged copy of ``frame``.  ``breaking_only`` keeps to damage that always breaks
    the frame (flips, truncation, length or id): padding or splicing may leave a whole
    valid frame inside, which the vehicle rightly accepts."""
    b = bytearray(frame)
    r = rng.random() * (0.9 if breaking_only else 1.0)
    if breaking_only and 0.5 <= r < 0.65:
        r = 0.1
    if r < 0.35:  # flip bits
        for i in rng.sample(range(len(b)), min(len(b), rng.randint(1, 4))):  # distinct bytes
            b[i] ^= 1 << rng.randrange(8)
    elif r < 0.5:  # truncate
        b = b[:rng.randrange(1, len(b))]
    elif r < 0.65:  # extend with garbage
        b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    elif r < 0.8:  # corrupt the length byte
        b[1] = (b[1] + rng.randrange(1, 256)) % 256  # always a different value
    elif r < 0.9:  # corrupt the message id
        b[7] = (b[7] + rng.randrange(1, 256)) % 256
    else:  # splice a frame's head onto another's tail
        b = b[:rng.randrange(len(b))] + bytes(frame[rng.randrange(len(frame)):])
    return bytes(b)


@pytest.mark.slow
def test_ten_thousand_bad_frames_change_nothing_and_the_vehicle_still_flies(tmp_path):
    rng = random.Random(1234)
    stats = tmp_path / "stats.json"
    good, bad = valid_frames(), semantically_bad()
    with VehicleProcess("--clock", "realtime", "--speed", "4", "--no-udp", "--no-camera",
                        stats=stats) as vp:
        with VehicleLink.zenoh(1, connect=[vp.endpoint]) as v:
            v.wait_heartbeat(20)
            sent = 0
            for i in range(12000):
                k = i % 3
                if k == 0:
                    data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 300)))
                elif k == 1:
                    data = mutate(rng, rng.choice(good), breaking_only=True)
                else:
                    data = rng.choice(bad) if i % 6 == 2 else mutate(rng, rng.choice(bad))
                v.send_raw(data)
                sent += 1
                if i % 500 == 0:
                    v.drain()
            # Wait until the vehicle has taken everything sent: it answers in order, so the
            # reply to a request no fuzz frame makes (a read of MPC_XY_VEL_MAX) comes after
            # the replies to the flood's own commands.  Without this the checks below could
            # read those: the flood's ARM_DISARM(NaN) is answered DENIED, and a COMMAND_ACK
            # names only the command (the "mystery" of a byte-bounded mavlink/in queue,
            # docs/MAVLINK.md "Bad input")
            v.send(A.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1))
            assert v.recv("PARAM_VALUE", 60, cond=lambda m: m.param_id == "MPC_XY_VEL_MAX") \
                .param_value == pytest.approx(5.0)
            # nothing changed: still disarmed, in hold, on the ground, parameter unchanged
            v.drain()
            hb = v.wait_heartbeat(10)
            assert not v.armed_of(hb) and v.mode_of(hb) == (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
            v.send(A.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
            assert v.recv("PARAM_VALUE", 5).param_value == pytest.approx(2.5)
            assert abs(v.recv("LOCAL_POSITION_NED").z) < 1e-6
            # and it still flies normally
            assert v.command(A.MAV_CMD_COMPONENT_ARM_DISARM, 1) == A.MAV_RESULT_ACCEPTED
            assert v.command(A.MAV_CMD_NAV_TAKEOFF, p7=NAN) == A.MAV_RESULT_ACCEPTED
            z = 0.0
            for _ in range(4000):
                z = v.recv("LOCAL_POSITION_NED", 10).z
                if z < -2.4:
                    break
            assert z < -2.4
        assert vp.stop() == 0
    s = json.loads(stats.read_text())
    assert sent >= 10_000
    # every sample was parsed, or dropped by the bounded queue and counted
    dropped = s.get("dropped_queue_full", {}).get("mavlink/in", 0)
    assert s["mavlink_in_zenoh"] + dropped >= sent
    assert s["parser_bad"] + s["parser_unknown"] > 5000
    assert s["rejected"] > 500 and s["foreign"] > 100


def test_a_statustext_claiming_to_be_the_autopilot_is_not_relayed_as_its_own():
    """Issue 13 point 9: a STATUSTEXT from another component is routed on as it came (its
    sender's ids in the header, as PX4 routes); one that claims the autopilot's own
    identity (sysid 1, compid 1) is neither relayed nor taken."""
    from vtrack import config as scn
    from vtrack.vehicle.telemetry import Home
    from vtrack.vehicle.vehicle_sim import VehicleSim
    from vtrack.wire.mav import Parser

    sim = VehicleSim(scn.load("leader-follow"), 1, "ground", Home(47.4, 8.5, 488.0), {},
                     camera=False)
    sim.replies()
    spoof = Codec(1, 1).pack(A.MAVLink_statustext_message(2, b"Failsafe: battery empty", 0, 0))
    other = Codec(1, 191).pack(A.MAVLink_statustext_message(6, b"companion says hi", 0, 0))
    sim.receive(spoof)
    sim.receive(other)
    texts = [(m.get_srcSystem(), m.get_srcComponent(), m.text)
             for b in sim.replies() for m in Parser().feed(b) if m.get_type() == "STATUSTEXT"]
    assert (1, 191, "companion says hi") in texts
    assert not any("battery empty" in t for _, _, t in texts)
