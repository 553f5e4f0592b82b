"""``sitl replay LOG``: feed a log's inputs to a fresh companion, with no vehicle, as fast as
possible, and compare its commands with the recorded ones.

The log holds every input in the order the companion consumed it (flightlog/recorder.py):
MAVLink from the vehicle, camera frames, lockstep ticks and ground-station commands.
Replay drives a new :class:`vtrack.companion.companion.Companion`, built with the recorded
scenario and options, through the same methods; its output packets are compared, in
order, with the recorded ones from the companion (component 191).  A lockstep log
reproduces them byte for byte; a real-time log does not (vision results arrived when a
thread finished them), and the report says by how much.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["replay", "main"]

COMP_COMPANION = 191


def _resolve(log) -> Path:
    p = Path(log)
    if p.is_dir():
        p = p / "flight.mcap"
    if not p.is_file():
        raise FileNotFoundError(f"{log}: no flight.mcap there")
    return p


def _scenario(meta: dict, log: Path):
    from vtrack import config as scenario

    for cand in (meta.get("scenario"), str(log.parent / "scenario.toml"),
                 meta.get("scenario_name")):
        if cand:
            try:
                return scenario.load(cand)
            except scenario.ScenarioError:
                continue
    raise ValueError(f"{log}: cannot find the scenario it was flown with")


def _decode(parser, data: bytes):
    msgs = parser.feed(data)
    return msgs[0] if msgs else None


def replay(log) -> dict:
    from vtrack.companion.companion import Companion, CompanionConfig
    from vtrack.logs.reader import messages, metadata
    from vtrack.wire.frame_meta import FrameMeta

    path = _resolve(log)
    meta = metadata(path)
    sc = _scenario(meta, path)
    cfg = CompanionConfig.from_record(sc, meta)
    comp = Companion(sc, None, cfg)
    produced, expected = [], []
    pending_image = None
    n = {"mavlink": 0, "frames": 0, "ticks": 0, "commands": 0}
    t0 = time.perf_counter()
    for topic, _t, obj in messages(path):
        if topic == "/mavlink/out":
            comp.feed_mavlink(obj["raw"])
            n["mavlink"] += 1
        elif topic == "/camera/image":
            pending_image = obj["raw"]
        elif topic == "/camera/meta":
            meta_json = json.dumps(obj, separators=(",", ":")).encode()
            comp.feed_frame(pending_image, FrameMeta(**obj), meta_json, cfg.vision_latency_s)
            n["frames"] += 1
        elif topic == "/clock":
            produced += comp.tick(obj)
            n["ticks"] += 1
        elif topic == "/companion/command":
            if not obj["cmd"].startswith("record."):
                comp.command(obj["cmd"], obj.get("args") or {}, obj.get("raw"))
                n["commands"] += 1
        elif topic == "/mavlink/in" and obj["compid"] == COMP_COMPANION:
            expected.append(obj["raw"])
    wall = time.perf_counter() - t0
    return {"log": str(path), **n, "wall_time_s": wall, **compare(produced, expected)}


def compare(produced: list, expected: list) -> dict:
    """How far two packet streams differ: identical count and the largest differences of
    the body-rate / thrust setpoints and the gimbal rates, message by message."""
    from vtrack.wire.mav import Parser

    pa, pb = Parser(), Parser()
    same = sum(a == b for a, b in zip(produced, expected))
    d_rate = d_thrust = d_gimbal = 0.0
    mismatched_types = 0
    for a, b in zip(produced, expected):
        if a == b:
            continue
        ma, mb = _decode(pa, a), _decode(pb, b)
        if ma is None or mb is None or ma.get_type() != mb.get_type():
            mismatched_types += 1
            continue
        if ma.get_type() == "SET_ATTITUDE_TARGET":
            d_rate = max(d_rate, float(np.max(np.abs(
                np.array([ma.body_roll_rate, ma.body_pitch_rate, ma.body_yaw_rate]) -
                [mb.body_roll_rate, mb.body_pitch_rate, mb.body_yaw_rate]))))
            d_thrust = max(d_thrust, abs(ma.thrust - mb.thrust))
        elif ma.get_type() == "GIMBAL_MANAGER_SET_ATTITUDE":
            d_gimbal = max(d_gimbal, float(np.max(np.abs(
                np.array([ma.angular_velocity_x, ma.angular_velocity_y, ma.angular_velocity_z])
                - [mb.angular_velocity_x, mb.angular_velocity_y, mb.angular_velocity_z]))))
    return {"commands_recorded": len(expected), "commands_replayed": len(produced),
            "identical": same, "exact": same == len(expected) == len(produced),
            "max_body_rate_diff_rad_s": d_rate, "max_thrust_diff": d_thrust,
            "max_gimbal_rate_diff_rad_s": d_gimbal, "type_mismatches": mismatched_types}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sitl replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("log", help="a run folder (with flight.mcap) or an .mcap file")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    a = ap.parse_args(argv)
    try:
        r = replay(a.log)
    except (FileNotFoundError, ValueError) as e:
        print(f"sitl replay: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a damaged log: say so, do not trace back
        print(f"sitl replay: {a.log}: cannot replay ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"replayed {r['ticks']} ticks, {r['frames']} frames, {r['mavlink']} MAVLink "
              f"packets, {r['commands']} commands in {r['wall_time_s']:.1f} s")
        print(f"commands: {r['identical']}/{r['commands_recorded']} identical "
              f"({r['commands_replayed']} replayed)" + ("  — exact" if r["exact"] else ""))
        if not r["exact"]:
            print(f"largest differences: body rate {r['max_body_rate_diff_rad_s']:.3g} rad/s, "
                  f"thrust {r['max_thrust_diff']:.3g}, gimbal rate "
                  f"{r['max_gimbal_rate_diff_rad_s']:.3g} rad/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
