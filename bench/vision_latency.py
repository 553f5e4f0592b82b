"""Companion vision latency per 640x480 frame: decode + features + homography +
decomposition, tracking and re-detection paths separately, against decoding alone.

    python bench/vision_latency.py [--frames 400]

Targets (issue 4): median at most 3 ms, and at most 3x the decode of the same frame.
Frames: rendered by the simulator (mono, JPEG q90, noise 2 DN) along a smooth flight-like
path, camera 7-13 m above the leader, gently rolling and yawing, leader turning.
"""

import argparse
import math
import time

import _common
import cv2
import numpy as np

from vtrack import config as scenario
from vtrack.companion.vision.pipeline import LeaderVision
from vtrack.geometry.so3 import rot_x, rot_y, rot_z
from vtrack.ladder.vision_rung import scenario_leader_reference
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.leader import LeaderState


def frames(n, sc, scene):
    cam = CameraSensor.from_scenario(sc, scene)
    p = scene.pattern
    out = []
    for k in range(n):
        t = k / 30.0
        L = LeaderState(t, np.array([0.5 * t, 0.0, -p.height]), rot_z(0.05 * t), np.zeros(3),
                        np.zeros(3))
        R = rot_z(0.3 * math.sin(0.2 * t)) @ rot_x(0.1 * math.sin(0.7 * t)) @ \
            rot_y(0.08 * math.cos(0.5 * t))
        x = L.x_IL_I + np.array([0.8 * math.sin(0.3 * t), 0.6 * math.cos(0.4 * t),
                                 -(10 + 3 * math.sin(0.1 * t))])
        out.append(cam.capture(t, x, R, GimbalState(), L))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--opencv-threads", type=int, default=1,
                    help="cv2.setNumThreads (default 1: what the companion uses)")
    a = ap.parse_args()
    cv2.setNumThreads(a.opencv_threads)
    print(f"command: python bench/vision_latency.py --frames {a.frames} "
          f"--opencv-threads {a.opencv_threads} (OpenCV threads {cv2.getNumThreads()})")
    sc = scenario.load("leader-follow")
    L = sc.leader
    scene = Scene.from_scenario(sc)
    ref = scenario_leader_reference(sc, scene)
    fs = frames(a.frames, sc, scene)
    it = iter(fs * 3)
    dec = _common.timed(lambda: cv2.imdecode(np.frombuffer(next(it).jpeg, np.uint8),
                                             cv2.IMREAD_GRAYSCALE), len(fs) - 5)
    res = {}
    for name, track in (("tracking path", True), ("re-detection path", False)):
        vis = LeaderVision(ref, inner_ratio=L.pattern_inner_m / L.pattern_outer_m, track=track)
        ts, paths, lost = [], [], 0
        c0 = time.process_time()
        for f in fs:
            r = vis.process(f.jpeg, f.meta)
            if not r.ok:
                lost += 1
                continue
            paths.append(r.path)
            ts.append(r.timing_ms["total"] * 1e-3)
        cpu = (time.process_time() - c0) / len(fs) * 1e3
        res[name] = ts
        share = paths.count("track" if track else "detect") / max(1, len(paths))
        _common.report(f"{name} (decode..decomposition)", ts)
        print(f"{'':<44} {100 * share:.0f}% of frames on this path, {lost} lost; "
              f"process CPU {cpu:.3f} ms a frame (all threads; less sensitive to the "
              f"machine's load than the wall-clock median)")
    dm = _common.report("JPEG decode alone (baseline)", dec)
    for name, ts in res.items():
        import statistics
        print(f"{name:<44} ratio to decode {statistics.median(ts) * 1e3 / dm:.2f}  "
              f"(targets: median <= 3 ms, ratio <= 3)")


if __name__ == "__main__":
    main()
