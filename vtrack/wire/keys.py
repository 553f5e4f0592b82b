"""The zenoh key space.  One key per stream, the vehicle id early, so that one machine or
many, one vehicle or a fleet, look the same and wildcards select one vehicle or all:

    <fleet>/vehicle/<sysid>/mavlink/out     MAVLink 2 bytes from the vehicle (all components)
    <fleet>/vehicle/<sysid>/mavlink/in      MAVLink 2 bytes to the vehicle
    <fleet>/vehicle/<sysid>/camera/jpeg     JPEG bytes; attachment: FrameMeta JSON
    <fleet>/vehicle/<sysid>/truth           ground truth JSON (logs and metrics only: the
                                            companion never subscribes to it)
    <fleet>/vehicle/<sysid>/clock           lockstep tick: JSON {"step", "t_ns"}
    <fleet>/vehicle/<sysid>/clock/ack       lockstep answer: JSON {"step", "client"}
    <fleet>/vehicle/<sysid>/companion/state companion status for the ground station
    <fleet>/vehicle/<sysid>/companion/command  queryable: ground-station commands to the
                                            companion (JSON {"cmd", "args"}, attachment =
                                            an uploaded file), reply JSON {"ok", "reason"}

The default fleet is ``vtrack``.  ``<fleet>/vehicle/*/mavlink/out`` selects every
vehicle's telemetry.  No chunk starts with ``@`` (reserved by zenoh).
"""

from __future__ import annotations

__all__ = ["DEFAULT_FLEET", "STREAMS", "key", "vehicle_prefix"]

DEFAULT_FLEET = "vtrack"

STREAMS = ("mavlink/out", "mavlink/in", "camera/jpeg", "truth", "clock", "clock/ack",
           "companion/state", "companion/command")


def vehicle_prefix(sysid: int | str, fleet: str = DEFAULT_FLEET) -> str:
    if not fleet or fleet.startswith("@") or any(c in fleet for c in "*$?#"):
        raise ValueError(f"invalid fleet name {fleet!r}")
    return f"{fleet}/vehicle/{sysid}"


def key(stream: str, sysid: int | str, fleet: str = DEFAULT_FLEET) -> str:
    if stream not in STREAMS:
        raise ValueError(f"unknown stream {stream!r} (known: {', '.join(STREAMS)})")
    return f"{vehicle_prefix(sysid, fleet)}/{stream}"
