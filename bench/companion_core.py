"""The companion's core on a recorded flight, in one process, without zenoh: CPU per
simulated second of each stage of the control thread and of the vision, and whether the
commands are the recorded ones byte for byte (``sitl replay``'s check).

    python bench/companion_core.py RUN_DIR [--rounds 3] [--no-vision] [--vision-thread]
                                   [--until S] [--tree DIR]

Measured (issue 12, turn 10, load 10-11, A/B alternating with --tree, a 20 s
leader-follow log): telemetry in 12.0 / 12.8 → 8.9 / 9.3 ms per simulated s, a tick
0.163 / 0.169 → 0.119 / 0.126 ms, vision 2.61 / 2.81 → 2.41 / 2.72 ms a frame; every
command of the log byte for byte in all four.

RUN_DIR is a ``sitl run`` folder (its flight.mcap holds every input the companion had:
``sitl run`` records from the companion's start).  The log is read into memory first, so
only the companion's own work is timed: per input, the calling thread's CPU time
(``time.thread_time``), summed per stage and divided by the simulated time, best of
``--rounds`` (the figure the machine's load moves least).  Stages:

  telemetry in   Companion.feed_mavlink (split, parse ODOMETRY / gimbal / heartbeat,
                 recorder off), the estimator's propagation to the sample
  tick           Companion.tick: due vision results applied, the control period (the
                 estimate, the law (50), setpoint packing)
  vision         Companion.feed_frame with the vision inline: JPEG decode, the pattern,
                 the homography and its decomposition

A replay of a log recorded by another tree checks that the numbers are the same:
``exact`` means every packet the companion sent is the recorded one.  ``--tree DIR``
imports that tree's ``vtrack`` instead of this one's (an A/B from one copy of the script:
``bench/_common.py`` puts the script's own tree first on ``sys.path``).
"""

import argparse
import json
import sys
import time

import _common  # noqa: F401  (sets sys.path)


def load_inputs(path):
    from vtrack.logs.reader import messages
    from vtrack.ladder.replay import COMP_COMPANION, _resolve

    path = _resolve(path)
    out, pending = [], None
    for topic, _t, obj in messages(path):
        if topic == "/mavlink/out":
            out.append(("mav", obj["raw"]))
        elif topic == "/camera/image":
            pending = obj["raw"]
        elif topic == "/camera/meta":
            out.append(("frame", (pending, obj,
                                  json.dumps(obj, separators=(",", ":")).encode())))
        elif topic == "/clock":
            out.append(("tick", obj))
        elif topic == "/companion/command":
            if not obj["cmd"].startswith("record."):
                out.append(("cmd", obj))
        elif topic == "/mavlink/in" and obj["compid"] == COMP_COMPANION:
            out.append(("expected", obj["raw"]))
    return path, out


def run_once(path, inputs, vision=True, thread=False, until=None):
    from vtrack.companion.companion import Companion, CompanionConfig
    from vtrack.ladder.replay import _scenario, compare
    from vtrack.logs.reader import metadata
    from vtrack.wire.frame_meta import FrameMeta

    meta = metadata(path)
    sc = _scenario(meta, path)
    cfg = CompanionConfig.from_record(sc, meta)
    comp = Companion(sc, None, cfg)
    pool = None
    if thread:  # as the lockstep companion: vision on a worker thread, joined when due
        from concurrent.futures import ThreadPoolExecutor

        from vtrack.companion.process import SWITCH_INTERVAL_S
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        pool = comp.vision_pool = ThreadPoolExecutor(1, thread_name_prefix="vision")
    tt = time.thread_time
    p0 = time.process_time()
    cpu = {"telemetry in": 0.0, "tick": 0.0, "vision": 0.0, "commands": 0.0}
    produced, expected = [], []
    for kind, obj in inputs:
        if until is not None and comp.t >= until:
            break
        if kind == "mav":
            t0 = tt()
            comp.feed_mavlink(obj)
            cpu["telemetry in"] += tt() - t0
        elif kind == "tick":
            t0 = tt()
            produced += comp.tick(obj)
            cpu["tick"] += tt() - t0
        elif kind == "frame":
            if not vision:
                continue
            data, m, mj = obj
            t0 = tt()
            comp.feed_frame(data, FrameMeta(**m), mj, cfg.vision_latency_s)
            cpu["vision"] += tt() - t0
        elif kind == "cmd":
            t0 = tt()
            comp.command(obj["cmd"], obj.get("args") or {}, obj.get("raw"))
            cpu["commands"] += tt() - t0
        else:
            expected.append(obj)
    if pool is not None:
        pool.shutdown(wait=True)
        comp.vision_pool = None
        cpu["vision"] = time.process_time() - p0 - sum(cpu.values())  # the other threads
    if until is not None:  # what was sent up to there (the same number of packets)
        expected = expected[:len(produced)]
    return comp, cpu, compare(produced, expected), len(comp.vision_ms)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("log", help="a sitl run folder or its flight.mcap")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-vision", action="store_true",
                    help="leave the frames out (the control thread's stages only; the "
                         "commands then differ from the recorded ones)")
    ap.add_argument("--until", type=float, default=None, metavar="S",
                    help="replay up to this sim time only (the commands compared up to it)")
    ap.add_argument("--vision-thread", action="store_true",
                    help="vision on a worker thread as in a lockstep flight (its CPU: the "
                         "process's less the control thread's)")
    ap.add_argument("--tree", metavar="DIR",
                    help="the repository whose vtrack to measure (default: this script's)")
    a = ap.parse_args()
    if a.tree:
        sys.path.insert(0, str(a.tree))
    import vtrack

    print(f"vtrack from {vtrack.__file__}")
    print(f"command: python bench/companion_core.py {a.log} --rounds {a.rounds}"
          + (" --no-vision" if a.no_vision else "")
          + (" --vision-thread" if a.vision_thread else "")
          + (f" --until {a.until:g}" if a.until is not None else "")
          + (f" --tree {a.tree}" if a.tree else ""))
    path, inputs = load_inputs(a.log)
    best, res = {}, None
    for _ in range(a.rounds):
        comp, cpu, res, frames = run_once(path, inputs, not a.no_vision, a.vision_thread,
                                           a.until)
        for k, v in cpu.items():
            best[k] = min(best.get(k, v), v)
    sim = comp.t
    ticks = comp.counts["ticks"]
    print(f"simulated {sim:.2f} s, {ticks} ticks, {frames} frames; CPU (best of "
          f"{a.rounds}), ms per simulated s and per call:")
    for k, v in best.items():
        if v == 0:
            continue
        n = {"tick": ticks, "vision": frames}.get(k)
        per = f"   {1e3 * v / n:.3f} ms per {k}" if n else ""
        print(f"  {k:14s} {1e3 * v / sim:7.1f}{per}")
    print(f"  {'(sum)':14s} {1e3 * sum(best.values()) / sim:7.1f}")
    print(f"commands: {res['identical']}/{res['commands_recorded']} identical "
          f"({res['commands_replayed']} replayed)" + ("  exact" if res["exact"] else
                                                     f"  NOT exact: {res}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
