"""Missions as PX4 flies them: the MAVLink mission protocol (upload, download, clear, set
current; mission, fence and rally lists) and the mission's guidance (which item is active,
where it puts the vehicle, when it is reached).  No I/O, no clock of its own: the flight
controller calls :meth:`MissionProtocol.handle` with each decoded message and
:meth:`MissionProtocol.tick` once per step, and sends what they return;
:class:`MissionRunner` turns the stored items into a position target.

Protocol (https://mavlink.io/en/services/mission.html), as PX4's ``mavlink_mission.cpp``
does it:

- upload: MISSION_COUNT → the vehicle asks for each item with MISSION_REQUEST_INT (seq 0,
  1, ...), re-asking after ``RETRY_S`` (PX4: 250 ms) until ``TIMEOUT_S`` (PX4: 5 s) of
  silence, when the transfer is cancelled (MISSION_ACK OPERATION_CANCELLED).  An item
  other than the one asked for is ignored and the expected one asked again; MISSION_ITEM
  (float) answers are accepted as MISSION_ITEM_INT.  After the last item: MISSION_ACK
  ACCEPTED, and only then does the new list replace the old one (a failed upload leaves
  the old mission).  An unsupported command → MISSION_ACK UNSUPPORTED, an unsupported
  frame → UNSUPPORTED_FRAME, a non-finite parameter → INVALID_PARAMn.
- download: MISSION_REQUEST_LIST → MISSION_COUNT; then MISSION_REQUEST_INT (or legacy
  MISSION_REQUEST) for any seq, in any order, any number of times → that item as
  MISSION_ITEM_INT (or MISSION_ITEM); out of range → MISSION_ACK INVALID_SEQUENCE.
- MISSION_CLEAR_ALL → cleared, MISSION_ACK ACCEPTED; MISSION_SET_CURRENT →
  MISSION_CURRENT.

Coordinates: items carry latitude/longitude in degE7 (or degrees for MISSION_ITEM) and
an altitude in m; :class:`Geo` maps them to the local NED frame I of the simulation (x
north, y east, z down, m; origin at home on the ground) by the same flat-earth tangent
plane the telemetry uses (vtrack/vehicle/telemetry.py ``Home.to_global``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from vtrack.wire.mav import mavlink as A

__all__ = ["MissionItem", "MissionProtocol", "MissionRunner", "Guidance", "Geo", "fence_breached",
           "fence_zones",
           "SUPPORTED_COMMANDS", "RETRY_S", "TIMEOUT_S", "EARTH_R"]

EARTH_R = 6378137.0  # m, as vtrack/vehicle/telemetry.py (its Home.to_global)
RETRY_S = 0.25  # PX4 MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
TIMEOUT_S = 5.0  # PX4 MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT
MAX_ITEMS = 500  # per list; a count above it is refused (MISSION_ACK NO_SPACE)

NAV_COMMANDS = {A.MAV_CMD_NAV_WAYPOINT, A.MAV_CMD_NAV_LOITER_TIME,
                A.MAV_CMD_NAV_RETURN_TO_LAUNCH, A.MAV_CMD_NAV_LAND, A.MAV_CMD_NAV_TAKEOFF}
DO_COMMANDS = {A.MAV_CMD_DO_CHANGE_SPEED, A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
               A.MAV_CMD_DO_SET_ROI_LOCATION, A.MAV_CMD_DO_SET_ROI_NONE}
FENCE_COMMANDS = {A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, A.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                  A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                  A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, A.MAV_CMD_NAV_FENCE_RETURN_POINT}
_VERTEX = (A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
           A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
SUPPORTED_COMMANDS = {A.MAV_MISSION_TYPE_MISSION: NAV_COMMANDS | DO_COMMANDS,
                      A.MAV_MISSION_TYPE_FENCE: FENCE_COMMANDS,
                      A.MAV_MISSION_TYPE_RALLY: {A.MAV_CMD_NAV_RALLY_POINT}}
GLOBAL_FRAMES = {A.MAV_FRAME_GLOBAL, A.MAV_FRAME_GLOBAL_RELATIVE_ALT, A.MAV_FRAME_GLOBAL_INT,
                 A.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
FRAMES = GLOBAL_FRAMES | {A.MAV_FRAME_MISSION}


@dataclass(frozen=True)
class MissionItem:
    """One item, as MISSION_ITEM_INT carries it (x, y in degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: int = 1
    mission_type: int = A.MAV_MISSION_TYPE_MISSION

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    def to_int_msg(self, target_sys: int, target_comp: int, current: int = 0):
        return A.MAVLink_mission_item_int_message(
            target_sys, target_comp, self.seq, self.frame, self.command, current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4, self.x,
            self.y, self.z, self.mission_type)

    def to_float_msg(self, target_sys: int, target_comp: int, current: int = 0):
        return A.MAVLink_mission_item_message(
            target_sys, target_comp, self.seq, self.frame, self.command, current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4,
            self.x * 1e-7, self.y * 1e-7, self.z, self.mission_type)


def item_from_msg(msg) -> MissionItem:
    """A MissionItem from MISSION_ITEM_INT or MISSION_ITEM (degrees → degE7)."""
    if msg.get_type() == "MISSION_ITEM":
        x = int(round(msg.x * 1e7)) if math.isfinite(msg.x) else 0
        y = int(round(msg.y * 1e7)) if math.isfinite(msg.y) else 0
    else:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), float(msg.param1),
                       float(msg.param2), float(msg.param3), float(msg.param4), x, y,
                       float(msg.z), int(msg.autocontinue),
                       int(getattr(msg, "mission_type", 0) or 0))


def check_item(it: MissionItem) -> int:
    """MAV_MISSION_RESULT for one item: ACCEPTED, or why not."""
    if it.command not in SUPPORTED_COMMANDS.get(it.mission_type, set()):
        return A.MAV_MISSION_UNSUPPORTED
    if it.frame not in FRAMES:
        return A.MAV_MISSION_UNSUPPORTED_FRAME
    # NaN is allowed where MAVLink says "unchanged/default" (yaw, hold time); ±Inf never
    for i, v in enumerate((it.param1, it.param2, it.param3, it.param4), start=1):
        if math.isinf(v):
            return getattr(A, f"MAV_MISSION_INVALID_PARAM{i}")
    if it.command in NAV_COMMANDS | FENCE_COMMANDS and it.frame in GLOBAL_FRAMES:
        if not (-900_000_000 <= it.x <= 900_000_000):
            return A.MAV_MISSION_INVALID_PARAM5_X
        if not (-1_800_000_000 <= it.y <= 1_800_000_000):
            return A.MAV_MISSION_INVALID_PARAM6_Y
        if not math.isfinite(it.z) or abs(it.z) > 10000:
            return A.MAV_MISSION_INVALID_PARAM7
    return A.MAV_MISSION_ACCEPTED


@dataclass
class _Upload:
    mission_type: int
    count: int
    peer: tuple  # (sysid, compid) of the uploader
    items: list = field(default_factory=list)
    last_rx: float = 0.0
    last_req: float = 0.0
    use_int: bool = True


class MissionProtocol:
    """The vehicle's side of the mission protocol.  ``handle(msg, t)`` and ``tick(t)``
    return the messages to send (pymavlink message objects from the autopilot).
    ``lists[mission_type]`` holds the committed items; ``version`` counts commits."""

    def __init__(self, sysid: int):
        self.sysid = sysid
        self.lists: dict[int, list[MissionItem]] = {A.MAV_MISSION_TYPE_MISSION: [],
                                                    A.MAV_MISSION_TYPE_FENCE: [],
                                                    A.MAV_MISSION_TYPE_RALLY: []}
        self.current = 0
        self.version = 0
        self.upload: _Upload | None = None
        self.events: list[str] = []

    # ------------------------------------------------------------------ messages
    def handle(self, msg, t: float) -> list:
        typ = msg.get_type()
        if getattr(msg, "target_system", self.sysid) not in (self.sysid, 0):
            return []
        fn = getattr(self, "_on_" + typ.lower(), None)
        return fn(msg, t) if fn else []

    def _peer(self, msg):
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _ack(self, msg_or_peer, result, mission_type):
        sys_, comp = msg_or_peer if isinstance(msg_or_peer, tuple) else self._peer(msg_or_peer)
        return A.MAVLink_mission_ack_message(sys_, comp, result, mission_type)

    def _request(self, up: _Upload, seq: int, t: float):
        up.last_req = t
        cls = A.MAVLink_mission_request_int_message if up.use_int else \
            A.MAVLink_mission_request_message
        return cls(up.peer[0], up.peer[1], seq, up.mission_type)

    def _on_mission_count(self, msg, t):
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt not in self.lists:
            return [self._ack(msg, A.MAV_MISSION_UNSUPPORTED, mt)]
        if not 0 <= msg.count <= MAX_ITEMS:
            return [self._ack(msg, A.MAV_MISSION_NO_SPACE, mt)]
        if msg.count == 0:
            self._commit(mt, [])
            return [self._ack(msg, A.MAV_MISSION_ACCEPTED, mt)]
        self.upload = _Upload(mt, int(msg.count), self._peer(msg), last_rx=t)
        return [self._request(self.upload, 0, t)]

    def _on_mission_item_int(self, msg, t):
        up = self.upload
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if up is None or mt != up.mission_type or self._peer(msg) != up.peer:
            return []  # not part of a transfer we run: ignored, as PX4 does
        up.use_int = msg.get_type() == "MISSION_ITEM_INT"
        expected = len(up.items)
        if msg.seq != expected:
            return [self._request(up, expected, t)]  # out of order: ask again
        up.last_rx = t
        it = item_from_msg(msg)
        res = check_item(it)
        if res != A.MAV_MISSION_ACCEPTED:
            self.upload = None
            self.events.append(f"mission upload refused at item {it.seq}: result {res}")
            return [self._ack(up.peer, res, mt)]
        up.items.append(it)
        if len(up.items) < up.count:
            return [self._request(up, len(up.items), t)]
        self.upload = None
        self._commit(mt, up.items)
        return [self._ack(up.peer, A.MAV_MISSION_ACCEPTED, mt)]

    _on_mission_item = _on_mission_item_int

    def _on_mission_request_list(self, msg, t):
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt not in self.lists:
            return [self._ack(msg, A.MAV_MISSION_UNSUPPORTED, mt)]
        s, c = self._peer(msg)
        return [A.MAVLink_mission_count_message(s, c, len(self.lists[mt]), mt)]

    def _on_mission_request_int(self, msg, t):
        mt = int(getattr(msg, "mission_type", 0) or 0)
        items = self.lists.get(mt)
        if items is None:
            return [self._ack(msg, A.MAV_MISSION_UNSUPPORTED, mt)]
        if self.upload is not None and self._peer(msg) == self.upload.peer:
            return []  # a request during our own upload: not a download
        if not 0 <= msg.seq < len(items):
            return [self._ack(msg, A.MAV_MISSION_INVALID_SEQUENCE, mt)]
        s, c = self._peer(msg)
        cur = int(mt == A.MAV_MISSION_TYPE_MISSION and msg.seq == self.current)
        it = items[msg.seq]
        return [it.to_int_msg(s, c, cur) if msg.get_type() == "MISSION_REQUEST_INT"
                else it.to_float_msg(s, c, cur)]

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, msg, t):
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt == A.MAV_MISSION_TYPE_ALL:
            for k in self.lists:
                self._commit(k, [])
        elif mt in self.lists:
            self._commit(mt, [])
        else:
            return [self._ack(msg, A.MAV_MISSION_UNSUPPORTED, mt)]
        return [self._ack(msg, A.MAV_MISSION_ACCEPTED, mt)]

    def _on_mission_set_current(self, msg, t):
        if 0 <= msg.seq < len(self.lists[A.MAV_MISSION_TYPE_MISSION]):
            self.current = int(msg.seq)
        return [self.current_msg()]

    def _on_mission_ack(self, msg, t):
        return []  # the end of a download: nothing to do

    def _commit(self, mission_type: int, items: list):
        self.lists[mission_type] = [replace(it, seq=i) for i, it in enumerate(items)]
        self.version += 1
        if mission_type == A.MAV_MISSION_TYPE_MISSION:
            self.current = 0
        self.events.append(f"{_TYPE_NAMES.get(mission_type, mission_type)}: "
                           f"{len(items)} items")

    def current_msg(self, state: int | None = None):
        """MISSION_CURRENT; ``state`` a MISSION_STATE (default: NO_MISSION or NOT_STARTED)."""
        n = len(self.lists[A.MAV_MISSION_TYPE_MISSION])
        if state is None:
            state = A.MISSION_STATE_NO_MISSION if n == 0 else A.MISSION_STATE_NOT_STARTED
        return A.MAVLink_mission_current_message(self.current, n, state, 0)

    # ------------------------------------------------------------------ time
    def tick(self, t: float) -> list:
        """Retransmit a pending request, or cancel a transfer that went silent."""
        up = self.upload
        if up is None:
            return []
        if t - up.last_rx > TIMEOUT_S:
            self.upload = None
            self.events.append(f"mission upload timed out at item {len(up.items)}")
            return [self._ack(up.peer, A.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)]
        if t - up.last_req >= RETRY_S:
            return [self._request(up, len(up.items), t)]
        return []


_TYPE_NAMES = {A.MAV_MISSION_TYPE_MISSION: "mission", A.MAV_MISSION_TYPE_FENCE: "fence",
               A.MAV_MISSION_TYPE_RALLY: "rally"}


# ---------------------------------------------------------------------- guidance
@dataclass(frozen=True)
class Geo:
    """Local NED (m, origin at home on the ground) ↔ latitude/longitude (deg), altitude
    AMSL (m): the flat-earth tangent plane of vtrack/vehicle/telemetry.py."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        n = math.radians(lat_deg - self.lat_deg) * EARTH_R
        e = math.radians(lon_deg - self.lon_deg) * EARTH_R * math.cos(math.radians(self.lat_deg))
        return n, e

    def item_position(self, it: MissionItem, here_ned: np.ndarray) -> np.ndarray:
        """The NED point an item names (lat/lon 0,0 = here, as PX4 reads it)."""
        if it.x == 0 and it.y == 0:
            n, e = float(here_ned[0]), float(here_ned[1])
        else:
            n, e = self.to_local(it.lat_deg, it.lon_deg)
        if it.frame in (A.MAV_FRAME_GLOBAL, A.MAV_FRAME_GLOBAL_INT):
            d = -(it.z - self.alt_m)  # AMSL
        else:
            d = -it.z  # relative to home
        return np.array([n, e, d])


@dataclass
class Guidance:
    """What the active item asks of the position loop this step (NED, m; yaw rad)."""

    target: np.ndarray | None  # position setpoint; None: hold where you are
    yaw: float | None = None
    speed: float | None = None  # horizontal cruise speed (m/s), DO_CHANGE_SPEED
    land: bool = False  # descend and land at target's x, y
    rtl: bool = False  # hand over to RTL
    gimbal_pitch_yaw_deg: tuple | None = None  # DO_GIMBAL_MANAGER_PITCHYAW
    reached: list = field(default_factory=list)  # seqs reached this step
    finished: bool = False


class MissionRunner:
    """Sequences a committed mission: ``step(t, x_ned, on_ground) -> Guidance``.
    Acceptance: NAV_WAYPOINT's param2 (0 → ``accept_radius_m``, PX4's NAV_ACC_RAD),
    param1 hold time (s), param4 yaw (deg, NaN = unchanged); NAV_LOITER_TIME param1 s;
    NAV_TAKEOFF to its altitude over here; NAV_LAND at its point (0,0 = here);
    DO_* items take effect and are passed at once.  After the last item PX4 holds at the
    last position (or stays landed)."""

    def __init__(self, items: list[MissionItem], geo: Geo, accept_radius_m: float = 2.0,
                 start: int = 0):
        self.items, self.geo, self.accept = items, geo, accept_radius_m
        self.seq = start
        self.arrived_at: float | None = None
        self.speed: float | None = None
        self.target: np.ndarray | None = None
        self.yaw: float | None = None
        self.done = not items or start >= len(items)

    def step(self, t: float, x_ned: np.ndarray, on_ground: bool) -> Guidance:
        g = Guidance(self.target, self.yaw, self.speed)
        while not self.done:
            it = self.items[self.seq]
            cmd = it.command
            if cmd in DO_COMMANDS:
                if cmd == A.MAV_CMD_DO_CHANGE_SPEED and it.param2 > 0:
                    self.speed = g.speed = float(it.param2)
                elif cmd == A.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
                    g.gimbal_pitch_yaw_deg = (float(it.param1), float(it.param2))
                g.reached.append(self.seq)
                self._advance()
                continue
            if cmd == A.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                g.rtl = True
                g.reached.append(self.seq)
                self._advance()
                self.done = True
                break
            pos = self.geo.item_position(it, x_ned)
            if cmd == A.MAV_CMD_NAV_TAKEOFF:
                pos[:2] = x_ned[:2] if self.target is None else self.target[:2]
            if self.target is None or not np.allclose(self.target, pos):
                self.target = pos
            if cmd in (A.MAV_CMD_NAV_WAYPOINT, A.MAV_CMD_NAV_TAKEOFF) and \
                    math.isfinite(it.param4):
                self.yaw = math.radians(it.param4)
            g.target, g.yaw = self.target, self.yaw
            if cmd == A.MAV_CMD_NAV_LAND:
                g.land = True
                if on_ground:
                    g.reached.append(self.seq)
                    self._advance()
                    self.done = True
                break
            radius = it.param2 if cmd == A.MAV_CMD_NAV_WAYPOINT and it.param2 > 0 \
                else self.accept
            if cmd == A.MAV_CMD_NAV_TAKEOFF:
                close = abs(x_ned[2] - pos[2]) < max(0.5, 0.1 * abs(pos[2]))
            else:
                close = float(np.linalg.norm(x_ned - pos)) <= radius
            if not close and self.arrived_at is None:
                break
            if self.arrived_at is None:
                self.arrived_at = t
            hold = it.param1 if cmd in (A.MAV_CMD_NAV_WAYPOINT, A.MAV_CMD_NAV_LOITER_TIME) \
                and math.isfinite(it.param1) else 0.0
            if t - self.arrived_at < hold:
                break
            g.reached.append(self.seq)
            self._advance()
        g.finished = self.done
        return g

    def _advance(self):
        self.seq += 1
        self.arrived_at = None
        if self.seq >= len(self.items):
            self.done = True
            self.seq = len(self.items) - 1 if self.items else 0


def _inside_polygon(n, e, pts) -> bool:
    """Even-odd rule on the local (north, east) plane."""
    inside = False
    for (n1, e1), (n2, e2) in zip(pts, pts[1:] + pts[:1]):
        if (e1 > e) != (e2 > e) and n < n1 + (n2 - n1) * (e - e1) / (e2 - e1):
            inside = not inside
    return inside


def fence_zones(fence: list[MissionItem], geo: Geo) -> list:
    """(inclusion, contains(n, e)) for each zone of a fence list: circles (param1 radius m,
    centre lat/lon) and polygons (consecutive vertex items, param1 their count)."""
    zones, i = [], 0
    while i < len(fence):
        it = fence[i]
        if it.command in (A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                          A.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
            cn, ce = geo.to_local(it.lat_deg, it.lon_deg)
            zones.append((it.command == A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                          lambda n, e, cn=cn, ce=ce, r=it.param1: math.hypot(n - cn, e - ce) <= r))
            i += 1
        elif it.command in _VERTEX:
            k = max(1, int(it.param1)) if math.isfinite(it.param1) else 1
            verts = [v for v in fence[i:i + k] if v.command == it.command]
            pts = [geo.to_local(v.lat_deg, v.lon_deg) for v in verts]
            if len(pts) >= 3:
                zones.append((it.command == A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                              lambda n, e, pts=pts: _inside_polygon(n, e, pts)))
            i += max(1, len(verts))
        else:
            i += 1
    return zones


def fence_breached(fence: list[MissionItem], geo: Geo, x_ned: np.ndarray,
                   max_alt_m: float = 0.0) -> str | None:
    """Why the vehicle at ``x_ned`` (NED, m) is outside the fence, or None.  As PX4's
    geofence: inside at least one inclusion zone (circle or polygon) when any is set, and
    outside every exclusion zone; and, when ``max_alt_m`` > 0 (PX4's GF_MAX_VER_DIST),
    below a ceiling above home."""
    zones = fence_zones(fence, geo)
    n, e = float(x_ned[0]), float(x_ned[1])
    incl = [z for inc, z in zones if inc]
    if incl and not any(z(n, e) for z in incl):
        return "outside the inclusion zone"
    if any(z(n, e) for inc, z in zones if not inc):
        return "inside an exclusion zone"
    if max_alt_m > 0 and -x_ned[2] > max_alt_m:
        return f"above the {max_alt_m:g} m ceiling"
    return None
