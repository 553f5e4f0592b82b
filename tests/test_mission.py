"""The mission protocol and mission guidance (vtrack/vehicle/flight_control/mission.py),
in-process, on real MAVLink bytes: every message a ground station sends is packed by
pymavlink, parsed by the vehicle's parser, and every answer packed and parsed back."""

import math

import numpy as np

from vtrack.vehicle.flight_control.mission import (RETRY_S, TIMEOUT_S, Geo, MissionItem,
                                                   MissionProtocol, MissionRunner,
                                                   fence_breached)
from vtrack.wire.mav import Codec, Parser, mavlink as A

HOME = Geo(47.397742, 8.545594, 488.0)


class Link:
    """A ground station (255/190) talking to a MissionProtocol over real bytes."""

    def __init__(self):
        self.mp = MissionProtocol(1)
        self.gcs = A.MAVLink(None, srcSystem=255, srcComponent=190)
        self.veh_codec = Codec(1, 1)
        self.veh_rx, self.gcs_rx = Parser(), Parser()

    def send(self, msg, t=0.0):
        out = []
        for m in self.veh_rx.feed(msg.pack(self.gcs)):
            out += self.mp.handle(m, t)
        return self._back(out)

    def tick(self, t):
        return self._back(self.mp.tick(t))

    def _back(self, msgs):
        got = []
        for m in msgs:
            got += self.gcs_rx.feed(self.veh_codec.pack(m))
        return got


def wp(seq, n, e, alt, hold=0.0, radius=0.0, cmd=A.MAV_CMD_NAV_WAYPOINT):
    lat = HOME.lat_deg + math.degrees(n / 6378137.0)
    lon = HOME.lon_deg + math.degrees(e / (6378137.0 * math.cos(math.radians(HOME.lat_deg))))
    return A.MAVLink_mission_item_int_message(1, 1, seq, A.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                              cmd, 0, 1, hold, radius, 0, float("nan"),
                                              int(round(lat * 1e7)), int(round(lon * 1e7)),
                                              alt, 0)


def upload(link, items, t=0.0):
    r = link.send(A.MAVLink_mission_count_message(1, 1, len(items), 0), t)
    for it in items:
        assert r[-1].get_type() == "MISSION_REQUEST_INT" and r[-1].seq == it.seq, r
        r = link.send(it, t)
    return r


def test_upload_then_download_in_any_order():
    link = Link()
    items = [wp(0, 0, 0, 10, cmd=A.MAV_CMD_NAV_TAKEOFF), wp(1, 20, 0, 10), wp(2, 20, 20, 10)]
    r = upload(link, items)
    assert r[-1].get_type() == "MISSION_ACK" and r[-1].type == A.MAV_MISSION_ACCEPTED
    assert r[-1].target_system == 255 and r[-1].target_component == 190
    r = link.send(A.MAVLink_mission_request_list_message(1, 1, 0))
    assert r[0].get_type() == "MISSION_COUNT" and r[0].count == 3
    for seq in (2, 0, 1, 2):  # partial, out of order, repeated
        r = link.send(A.MAVLink_mission_request_int_message(1, 1, seq, 0))
        assert r[0].get_type() == "MISSION_ITEM_INT" and r[0].seq == seq
        assert (r[0].x, r[0].y, r[0].command) == (items[seq].x, items[seq].y, items[seq].command)
    r = link.send(A.MAVLink_mission_request_message(1, 1, 1, 0))  # legacy float item
    assert r[0].get_type() == "MISSION_ITEM" and abs(r[0].x - items[1].x * 1e-7) < 1e-6
    r = link.send(A.MAVLink_mission_request_int_message(1, 1, 3, 0))
    assert r[0].get_type() == "MISSION_ACK" and r[0].type == A.MAV_MISSION_INVALID_SEQUENCE


def test_an_out_of_order_item_is_ignored_and_the_expected_one_asked_again():
    link = Link()
    link.send(A.MAVLink_mission_count_message(1, 1, 2, 0))
    r = link.send(wp(1, 5, 5, 10))
    assert r[0].get_type() == "MISSION_REQUEST_INT" and r[0].seq == 0
    r = link.send(wp(0, 0, 0, 10))
    assert r[0].seq == 1
    r = link.send(wp(1, 5, 5, 10))
    assert r[0].type == A.MAV_MISSION_ACCEPTED and len(link.mp.lists[0]) == 2


def test_requests_are_retransmitted_then_the_transfer_times_out_keeping_the_old_mission():
    link = Link()
    upload(link, [wp(0, 1, 1, 5)])
    assert len(link.mp.lists[0]) == 1
    link.send(A.MAVLink_mission_count_message(1, 1, 3, 0), t=10.0)
    assert link.tick(10.0 + RETRY_S / 2) == []
    r = link.tick(10.0 + RETRY_S)
    assert r[0].get_type() == "MISSION_REQUEST_INT" and r[0].seq == 0
    r = link.tick(10.0 + TIMEOUT_S + 0.01)
    assert r[0].get_type() == "MISSION_ACK" and r[0].type == A.MAV_MISSION_OPERATION_CANCELLED
    assert len(link.mp.lists[0]) == 1  # a failed upload leaves the old mission
    assert link.tick(20.0) == []


def test_unsupported_command_and_frame_are_refused_with_their_result():
    link = Link()
    link.send(A.MAVLink_mission_count_message(1, 1, 1, 0))
    bad = A.MAVLink_mission_item_int_message(1, 1, 0, A.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                             A.MAV_CMD_NAV_VTOL_TAKEOFF, 0, 1, 0, 0, 0, 0,
                                             0, 0, 10, 0)
    assert link.send(bad)[0].type == A.MAV_MISSION_UNSUPPORTED
    link.send(A.MAVLink_mission_count_message(1, 1, 1, 0))
    bad = A.MAVLink_mission_item_int_message(1, 1, 0, A.MAV_FRAME_BODY_FRD,
                                             A.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0,
                                             10, 0)
    assert link.send(bad)[0].type == A.MAV_MISSION_UNSUPPORTED_FRAME


def test_float_items_clear_and_set_current():
    link = Link()
    link.send(A.MAVLink_mission_count_message(1, 1, 1, 0))
    f = A.MAVLink_mission_item_message(1, 1, 0, A.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                       A.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 47.4, 8.55,
                                       12, 0)
    assert link.send(f)[0].type == A.MAV_MISSION_ACCEPTED
    assert abs(link.mp.lists[0][0].x - 474000000) < 100  # float32 degrees: ~1e-5° (1 m)
    r = link.send(A.MAVLink_mission_set_current_message(1, 1, 0))
    assert r[0].get_type() == "MISSION_CURRENT" and r[0].seq == 0 and r[0].total == 1
    r = link.send(A.MAVLink_mission_clear_all_message(1, 1, 0))
    assert r[0].type == A.MAV_MISSION_ACCEPTED and link.mp.lists[0] == []


def test_messages_for_another_system_are_ignored():
    link = Link()
    assert link.send(A.MAVLink_mission_count_message(7, 1, 2, 0)) == []
    assert link.mp.upload is None


def _items(link):
    return link.mp.lists[0]


def test_the_runner_flies_takeoff_waypoints_with_hold_then_land():
    link = Link()
    upload(link, [wp(0, 0, 0, 10, cmd=A.MAV_CMD_NAV_TAKEOFF), wp(1, 20, 0, 10, hold=2.0),
                  wp(2, 20, 20, 10, radius=1.0), wp(3, 0, 0, 0, cmd=A.MAV_CMD_NAV_LAND)])
    run = MissionRunner(_items(link), HOME)
    x = np.zeros(3)
    reached, t, landed_at = [], 0.0, None
    while t < 120 and not run.done:
        g = run.step(t, x, on_ground=(landed_at is not None))
        reached += g.reached
        tgt = g.target
        if g.land:
            step = np.array([0, 0, 0.7 * 0.1]) if x[2] < 0 else np.zeros(3)
            x = np.array([tgt[0], tgt[1], min(0.0, x[2] + step[2])])
            if x[2] >= 0 and landed_at is None:
                landed_at = t
        else:  # a perfect 3 m/s point-mass toward the target
            d = tgt - x
            x = x + d * min(1.0, 0.3 / max(np.linalg.norm(d), 1e-9))
        t += 0.1
    assert reached == [0, 1, 2, 3] and run.done
    assert np.allclose(x[:2], [20, 20], atol=1e-6) or np.allclose(x[:2], [0, 0], atol=0.5)


def test_fence_inclusion_circle():
    c = MissionItem(0, A.MAV_FRAME_GLOBAL_INT, A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 30.0,
                    x=int(HOME.lat_deg * 1e7), y=int(HOME.lon_deg * 1e7), mission_type=1)
    assert fence_breached([c], HOME, np.array([10.0, 10.0, -5.0])) is None
    assert "outside" in fence_breached([c], HOME, np.array([30.0, 10.0, -5.0]))
    assert "ceiling" in fence_breached([], HOME, np.array([0.0, 0.0, -50.0]), max_alt_m=40)
