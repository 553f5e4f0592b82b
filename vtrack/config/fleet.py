"""A fleet scenario: several followers of one leader in one world (``[[followers]]``).

Each follower becomes a complete single-follower scenario table
(:func:`follower_tables`), so its vehicle airframe, its companion, its reference image
and its scoring are those of a one-follower run: the scenario's sections, with the
follower's own keys (schema ``Follower``) merged over them:

- ``sysid`` (PX4's multi-instance convention: instance i = sysid − 1, zenoh key space
  ``<fleet>/vehicle/<sysid>/…``, UDP 14540 + i and 14550 + i);
- ``desired_offset_m`` / ``desired_height_m`` → ``follow.*`` (the desired view,
  vtrack/geometry/formation.py); the gimbal starts at that view's pan and tilt unless the
  follower's ``gimbal`` table says otherwise;
- ``initial_position_m`` (relative to the leader's start, axes of I) and
  ``initial_rpy_rad`` → ``vehicle.*``; default: above the desired offset at the
  scenario's start height;
- ``vehicle``, ``camera``, ``controller``, ``gimbal``, ``companion`` tables, key by key.

The leader, the world (ground), the run steps and the duration are the scenario's: one
world.  ``followers`` and ``min_separation_m`` are not copied into the followers' tables.
"""

from __future__ import annotations

import copy

from vtrack.geometry.formation import desired_view

from .schema import Scenario, ScenarioError, parse

__all__ = ["follower_tables", "follower_scenarios", "instance"]

SECTIONS = ("vehicle", "camera", "controller", "gimbal", "companion")


def instance(sysid: int) -> int:
    """PX4 SITL's instance number of a vehicle: sysid − 1 (its UDP ports add it)."""
    return int(sysid) - 1


def _merge(dst: dict, src: dict) -> dict:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = copy.deepcopy(v)
    return dst


def follower_tables(table: dict) -> list[tuple[int, dict]]:
    """``[(sysid, scenario table)]`` of a fleet scenario's raw TOML table, in the order of
    its ``[[followers]]`` (not validated: :func:`follower_scenarios` does)."""
    base = copy.deepcopy(table)
    followers = base.pop("followers", []) or []
    base.pop("min_separation_m", None)
    out = []
    for f in followers:
        t = copy.deepcopy(base)
        for sec in SECTIONS:
            if isinstance(f.get(sec), dict):
                _merge(t.setdefault(sec, {}), f[sec])
        follow = t.setdefault("follow", {})
        if f.get("desired_height_m"):
            follow["desired_height_m"] = f["desired_height_m"]
        if "desired_offset_m" in f:
            follow["desired_offset_m"] = list(f["desired_offset_m"])
        off = follow.get("desired_offset_m", [0.0, 0.0])
        h = float(follow.get("desired_height_m", 10.0))
        veh = t.setdefault("vehicle", {})
        if "initial_position_m" in f:
            veh["initial_position_m"] = list(f["initial_position_m"])
            veh["initial_position_relative_to"] = "leader"
        elif off != [0.0, 0.0]:
            z = veh.get("initial_position_m", [0.0, 0.0, -5.0])[2]
            veh["initial_position_m"] = [float(off[0]), float(off[1]), z]
            veh["initial_position_relative_to"] = "leader"
        if "initial_rpy_rad" in f:
            veh["initial_rpy_rad"] = list(f["initial_rpy_rad"])
        gim = t.setdefault("gimbal", {})
        try:
            _p, pan, tilt, _x, _R = desired_view(off, h)
        except (TypeError, ValueError):
            pan = tilt = 0.0  # a malformed offset: parse() names it
        fg = f.get("gimbal") if isinstance(f.get("gimbal"), dict) else {}
        if "initial_pan_rad" not in fg:
            gim["initial_pan_rad"] = pan
        if "initial_tilt_rad" not in fg:
            gim["initial_tilt_rad"] = tilt
        out.append((int(f.get("sysid", 1)), t))
    return out


def follower_scenarios(table: dict, source: str | None = None) -> list[tuple[int, Scenario]]:
    """``[(sysid, Scenario)]``, each follower's table validated (a problem names the
    follower: ``followers[1]: camera.focal_px: must be > 0, got -1.0``)."""
    out = []
    for i, (sysid, t) in enumerate(follower_tables(table)):
        try:
            out.append((sysid, parse(t)))
        except ScenarioError as e:
            raise ScenarioError(f"followers[{i}]", f"{e.key}: {e.message}", source) from None
    return out
