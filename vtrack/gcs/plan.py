"""QGroundControl ``.plan`` files and the ground station's side of the MAVLink mission
protocol (upload, download), as ``gcs mission upload FILE`` uses them.

A .plan is JSON (QGC's format, ``fileType: "Plan"``): ``mission.items`` (``SimpleItem``:
``command``, ``frame``, ``params`` — seven values, lat/lon in degrees at 4 and 5 —,
``autoContinue``), ``geoFence.circles`` (``circle: {center: [lat, lon], radius}``,
``inclusion``), ``geoFence.polygons`` (``polygon: [[lat, lon], ...]``, ``inclusion``: each
vertex one item, param1 the vertex count) and ``rallyPoints.points`` (``[lat, lon, alt]``).  QGC's complex items
(surveys, corridor scans) are refused with a message: QGC expands them to simple items
when it uploads, and so must whoever writes the file.  ``mission.plannedHomePosition``
is ignored (the vehicle's home is where it is).

Items become MISSION_ITEM_INT messages (lat/lon in degE7); :func:`upload` runs the
protocol against a :class:`vtrack.wire.client.VehicleLink` (answer each
MISSION_REQUEST_INT / MISSION_REQUEST, then wait for MISSION_ACK), and :func:`download`
reads a list back.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from vtrack.wire.mav import mavlink as A

__all__ = ["PlanError", "load_plan", "upload", "download", "MAX_PLAN_BYTES"]

MAX_PLAN_BYTES = 4 * 1024 * 1024


class PlanError(ValueError):
    pass


def _item(seq, command, frame, params, autocontinue, mission_type):
    p = [float("nan") if v is None else float(v) for v in (list(params) + [0.0] * 7)[:7]]
    lat, lon = p[4], p[5]
    x = int(round(lat * 1e7)) if math.isfinite(lat) else 0
    y = int(round(lon * 1e7)) if math.isfinite(lon) else 0
    z = p[6] if math.isfinite(p[6]) else 0.0
    return A.MAVLink_mission_item_int_message(0, 0, seq, int(frame), int(command), 0,
                                              int(bool(autocontinue)), p[0], p[1], p[2], p[3],
                                              x, y, z, mission_type)


def load_plan(path: str | Path) -> dict[int, list]:
    """{mission_type: [MISSION_ITEM_INT, ...]} from a .plan file; PlanError says what is
    wrong (and where) otherwise."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_PLAN_BYTES:
            raise PlanError(f"{path.name}: larger than {MAX_PLAN_BYTES // 2**20} MB")
        plan = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise PlanError(f"{path.name}: cannot read it ({e.strerror})") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise PlanError(f"{path.name}: not a JSON .plan file ({e})") from None
    if not isinstance(plan, dict) or plan.get("fileType") != "Plan":
        raise PlanError(f"{path.name}: not a QGroundControl plan (fileType is not \"Plan\")")
    out: dict[int, list] = {A.MAV_MISSION_TYPE_MISSION: [], A.MAV_MISSION_TYPE_FENCE: [],
                            A.MAV_MISSION_TYPE_RALLY: []}
    items = (plan.get("mission") or {}).get("items") or []
    for i, it in enumerate(items):
        where = f"{path.name}: mission.items[{i}]"
        if not isinstance(it, dict):
            raise PlanError(f"{where}: not an object")
        if it.get("type") == "ComplexItem":
            raise PlanError(f"{where}: complex item {it.get('complexItemType')!r} (survey, "
                            "corridor scan): save the plan after QGC expands it, or list the "
                            "waypoints as SimpleItems")
        try:
            params = it["params"]
            if not isinstance(params, list) or len(params) != 7:
                raise PlanError(f"{where}: 'params' must be a list of 7 values")
            out[A.MAV_MISSION_TYPE_MISSION].append(
                _item(len(out[A.MAV_MISSION_TYPE_MISSION]), it["command"],
                      it.get("frame", A.MAV_FRAME_GLOBAL_RELATIVE_ALT), params,
                      it.get("autoContinue", True), A.MAV_MISSION_TYPE_MISSION))
        except KeyError as e:
            raise PlanError(f"{where}: missing {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise PlanError(f"{where}: {e}") from None
    fence = plan.get("geoFence") or {}
    for i, c in enumerate(fence.get("circles") or []):
        try:
            lat, lon = c["circle"]["center"]
            radius = float(c["circle"]["radius"])
            cmd = A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if c.get("inclusion", True) else \
                A.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
        except (KeyError, TypeError, ValueError):
            raise PlanError(f"{path.name}: geoFence.circles[{i}]: needs circle.center "
                            "[lat, lon] and circle.radius") from None
        out[A.MAV_MISSION_TYPE_FENCE].append(
            _item(i, cmd, A.MAV_FRAME_GLOBAL, [radius, 0, 0, 0, lat, lon, 0], True,
                  A.MAV_MISSION_TYPE_FENCE))
    for i, pg in enumerate(fence.get("polygons") or []):
        try:
            verts = [(float(a), float(b)) for a, b in pg["polygon"]]
            cmd = A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION if pg.get("inclusion", True) \
                else A.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
        except (KeyError, TypeError, ValueError):
            raise PlanError(f"{path.name}: geoFence.polygons[{i}]: needs polygon "
                            "[[lat, lon], ...]") from None
        if len(verts) < 3:
            raise PlanError(f"{path.name}: geoFence.polygons[{i}]: needs 3 vertices or more")
        for lat, lon in verts:
            items = out[A.MAV_MISSION_TYPE_FENCE]
            items.append(_item(len(items), cmd, A.MAV_FRAME_GLOBAL,
                               [len(verts), 0, 0, 0, lat, lon, 0], True,
                               A.MAV_MISSION_TYPE_FENCE))
    for i, p in enumerate((plan.get("rallyPoints") or {}).get("points") or []):
        try:
            lat, lon, alt = p
        except (TypeError, ValueError):
            raise PlanError(f"{path.name}: rallyPoints.points[{i}]: needs [lat, lon, alt]") from None
        out[A.MAV_MISSION_TYPE_RALLY].append(
            _item(i, A.MAV_CMD_NAV_RALLY_POINT, A.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                  [0, 0, 0, 0, lat, lon, alt], True, A.MAV_MISSION_TYPE_RALLY))
    return out


def upload(link, items: list, mission_type: int = A.MAV_MISSION_TYPE_MISSION,
           timeout: float = 5.0) -> int:
    """Upload ``items`` to the vehicle; its MISSION_ACK result (MAV_MISSION_ACCEPTED = 0).
    Raises TimeoutError when the vehicle stops answering for ``timeout`` s."""
    link.send(A.MAVLink_mission_count_message(link.sysid, 1, len(items), mission_type))
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("mission upload: no answer from the vehicle")
        try:
            m = link.recv(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"),
                          timeout=left,
                          cond=lambda m: getattr(m, "mission_type", 0) == mission_type)
        except TimeoutError:
            raise TimeoutError("mission upload: no answer from the vehicle") from None
        if m.get_type() == "MISSION_ACK":
            return int(m.type)
        if not 0 <= m.seq < len(items):
            continue
        it = items[m.seq]
        it.target_system, it.target_component = link.sysid, 1
        if m.get_type() == "MISSION_REQUEST":  # legacy: answer in kind
            link.send(A.MAVLink_mission_item_message(
                link.sysid, 1, it.seq, it.frame, it.command, 0, it.autocontinue, it.param1,
                it.param2, it.param3, it.param4, it.x * 1e-7, it.y * 1e-7, it.z, mission_type))
        else:
            link.send(it)
        deadline = time.monotonic() + timeout


def download(link, mission_type: int = A.MAV_MISSION_TYPE_MISSION, timeout: float = 5.0,
             retries: int = 3) -> list:
    """The vehicle's list (MISSION_ITEM_INT messages), each request retried on silence."""
    link.send(A.MAVLink_mission_request_list_message(link.sysid, 1, mission_type))
    count = link.recv(("MISSION_COUNT",), timeout=timeout,
                      cond=lambda m: getattr(m, "mission_type", 0) == mission_type).count
    out = []
    for seq in range(count):
        for attempt in range(retries):
            link.send(A.MAVLink_mission_request_int_message(link.sysid, 1, seq, mission_type))
            try:
                out.append(link.recv(("MISSION_ITEM_INT",), timeout=timeout / retries,
                                     cond=lambda m, s=seq: m.seq == s))
                break
            except TimeoutError:
                if attempt == retries - 1:
                    raise
    link.send(A.MAVLink_mission_ack_message(link.sysid, 1, A.MAV_MISSION_ACCEPTED, mission_type))
    return out
