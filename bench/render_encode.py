"""Render + JPEG-encode time per 640x480 frame (target: at most 3 ms median).

    python bench/render_encode.py [--frames 300]

Poses follow each scenario's flight: for leader-follow, camera 5-15 m above the leader,
tilted up to 25 deg, any yaw, leader anywhere in view; for track-circle, along the 25 m
circle at 10 m and the climb from the 1 m start.  Includes noise and the scenario's JPEG
quality.  JPEG decoding of the same frames is printed alongside, as the baseline a
consumer pays anyway, with the ratio from the same run.
"""

import argparse
import math
import time

import _common
import cv2
import numpy as np

from vtrack import config as scenario
from vtrack.geometry.so3 import rot_x, rot_y, rot_z
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor, intrinsics_from_scenario
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.leader import Leader


def leader_poses(sc, n, rng):
    L = Leader.from_scenario(sc)
    K = intrinsics_from_scenario(sc.camera)
    out = []
    while len(out) < n:
        ls = L.state(rng.uniform(0, 120))
        h = rng.uniform(5, 15)
        R = rot_z(rng.uniform(-math.pi, math.pi)) @ rot_x(rng.uniform(-.3, .3)) @ \
            rot_y(rng.uniform(-.3, .3))
        d = R @ (K.A_inv @ np.array([rng.uniform(150, 490), rng.uniform(130, 350), 1.0]))
        if d[2] > 0.3:
            out.append((ls.x_IL_I - d * (h / d[2]), R, ls))
    return out


def track_poses(sc, n, rng):
    tr = sc.trajectory
    out = []
    for k in range(n):
        if k % 10 == 0:  # some frames from the climb off the launch pad
            f = rng.uniform(0, 1)
            x = np.array([-1.0, 1.0, -1.0]) * (1 - f) + np.array([0, 0, -10.0]) * f
            out.append((x, rot_z(1.57 * (1 - f)), None))
            continue
        a = tr.start_angle_rad + 2 * math.pi * k / n
        x = np.array([tr.center_m[0] + tr.radius_m * math.cos(a),
                      tr.center_m[1] + tr.radius_m * math.sin(a), -tr.altitude_m])
        out.append((x, rot_z(a + math.pi / 2) @ rot_x(rng.uniform(-.1, .1)), None))
    return out


def bench(name, sc, poses, color):
    scene = Scene.from_scenario(sc) if not color else Scene(
        channels=3, ground_texel=sc.ground.texture_m_per_px, seed=sc.seed,
        markers=Scene.from_scenario(sc).markers, aruco_dictionary=sc.ground.aruco_dictionary,
        pattern=Scene.from_scenario(sc).pattern)
    cam = CameraSensor.from_scenario(sc, scene)
    it = iter(poses * 10)
    frames = []

    def one():
        x, R, ls = next(it)
        frames.append(cam.capture(0.0, x, R, GimbalState(), ls).jpeg)

    c0 = time.process_time()
    t = _common.timed(one, len(poses) - 5)
    cpu = (time.process_time() - c0) / len(poses) * 1e3
    med = _common.report(f"{name} render+noise+encode", t)
    print(f"{'':<44} process CPU {cpu:.3f} ms a frame (all threads; less sensitive to the "
          f"machine's load than the wall-clock median)")
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
    jp = iter(frames * 2)
    d = _common.timed(lambda: cv2.imdecode(np.frombuffer(next(jp), np.uint8), flag), len(frames) - 5)
    dm = _common.report(f"{name} decode (baseline)", d)
    print(f"{'':<44} ratio render+encode / decode = {med / dm:.2f};  "
          f"mean JPEG {np.mean([len(f) for f in frames]) / 1024:.1f} KiB")
    return med


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--opencv-threads", type=int, default=1,
                    help="cv2.setNumThreads (default 1: what the vehicle uses)")
    args = ap.parse_args()
    cv2.setNumThreads(args.opencv_threads)
    rng = np.random.default_rng(0)
    print(f"command: python bench/render_encode.py --frames {args.frames} "
          f"--opencv-threads {args.opencv_threads}")
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")
    lf = scenario.load("leader-follow")
    tc = scenario.load("track-circle")
    lp = leader_poses(lf, args.frames, rng)
    tp = track_poses(tc, args.frames, rng)
    m1 = bench("leader-follow mono", lf, lp, False)
    m2 = bench("track-circle mono", tc, tp, False)
    bench("leader-follow colour (camera.color=true)", lf, lp, True)
    print(f"target: median <= 3 ms for the default (mono) camera: "
          f"{'met' if max(m1, m2) <= 3.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
