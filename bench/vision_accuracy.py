"""Companion vision accuracy against ground truth.

    python bench/vision_accuracy.py [--frames 400]

Sweep: frames rendered by the simulator (mono, JPEG q90, noise 2 DN) over random relative
poses — camera 5-15 m from the leader's plate, tilted up to 30 deg, any yaw, the leader
anywhere in view.  For each: rotation error ‖log(R̄_meas R̄_trueᵀ)‖ (mrad) and
‖x̄_h,meas − x̄_h,true‖, plus the corner errors of the detected features (px).  A frame
whose features are not where their labels say (any corner > 3 px from its projection)
counts as a wrong correspondence (target: zero).  The same figures for the ideal
projections plus Gaussian noise of the measured corner error, so the two compare.
Then the desired pose itself (10 m above, level, aligned; target: median <= 5 mrad).
"""

import argparse
import math

import _common  # noqa: F401  (sets sys.path)
import numpy as np

from vtrack import config as scenario
from vtrack.companion.vision.homography import choose_solution, decompose, estimate_collineation, \
    euclidean_homography
from vtrack.companion.vision.pipeline import LeaderVision
from vtrack.geometry.camera import project
from vtrack.geometry.relative import leader_follow_errors, leader_in_camera
from vtrack.geometry.so3 import log_so3, rot_x, rot_y, rot_z
from vtrack.ladder.vision_rung import scenario_leader_reference
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor, intrinsics_from_scenario
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.leader import LeaderState


def truth(x, R, L, d):
    x_CL, R_LC = leader_in_camera(x, R, L.x_IL_I, L.R_I_L)
    Rb, xh, _ = leader_follow_errors(x_CL, R_LC, np.array([0, 0, d]), np.eye(3), d)
    return Rb, xh


def poses(n, K, pattern, rng, dist=(5, 15), tilt=math.radians(30)):
    out = []
    while len(out) < n:
        L = LeaderState(0.0, np.array([rng.uniform(-30, 30), rng.uniform(-30, 30),
                                       -pattern.height]), rot_z(rng.uniform(-math.pi, math.pi)),
                        np.zeros(3), np.zeros(3))
        a = rng.uniform(0, tilt)
        b = rng.uniform(-math.pi, math.pi)
        R = rot_z(rng.uniform(-math.pi, math.pi)) @ rot_x(a * math.cos(b)) @ rot_y(a * math.sin(b))
        d = R @ (K.A_inv @ np.array([rng.uniform(0, K.width), rng.uniform(0, K.height), 1.0]))
        if d[2] < 0.3:
            continue
        x = L.x_IL_I - d / np.linalg.norm(d) * rng.uniform(*dist)
        uv, z = project(K, x, R, L.features_I(pattern))
        if np.all(z > 0) and uv.min() > 8 and uv[:, 0].max() < K.width - 8 and \
                uv[:, 1].max() < K.height - 8:
            out.append((x, R, L, uv))
    return out


def ideal(ref, K, uv, sigma, rng, R_prev=None):
    p = uv + rng.normal(0, sigma, uv.shape)
    G, *_ = estimate_collineation(ref.points, p)
    m_cur = np.linalg.solve(K.A, np.column_stack((p, np.ones(8))).T).T
    H = euclidean_homography(G, K.A, ref.A, ref.m_n)
    return choose_solution(decompose(H, ref.m_n, m_cur), ref.n_star, H)[:2]


def summarize(name, rot, pos, extra=""):
    rot, pos = np.array(rot) * 1e3, np.array(pos)
    print(f"{name:<34} rotation median {np.median(rot):6.2f} p95 {np.percentile(rot, 95):6.2f} "
          f"mrad | x̄_h median {np.median(pos):.4f} p95 {np.percentile(pos, 95):.4f} {extra}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=400)
    a = ap.parse_args()
    print(f"command: python bench/vision_accuracy.py --frames {a.frames}")
    sc = scenario.load("leader-follow")
    scene = Scene.from_scenario(sc)
    d_star = sc.follow.desired_height_m
    ref = scenario_leader_reference(sc, scene)
    Lc = sc.leader
    K = intrinsics_from_scenario(sc.camera)
    cam = CameraSensor.from_scenario(sc, scene)
    rng = np.random.default_rng(0)
    ps = poses(a.frames, K, scene.pattern, rng)
    rot, pos, corner, wrong, lost = [], [], [], 0, {}
    for x, R, L, uv in ps:
        vis = LeaderVision(ref, inner_ratio=Lc.pattern_inner_m / Lc.pattern_outer_m, track=False)
        f = cam.capture(0.0, x, R, GimbalState(), L)
        r = vis.process(f.jpeg, f.meta)
        if not r.ok:
            lost[r.reason] = lost.get(r.reason, 0) + 1
            continue
        e = np.linalg.norm(r.points - uv, axis=1)
        if e.max() > 3.0:
            wrong += 1
        corner.append(e)
        Rb, xh = truth(x, R, L, d_star)
        rot.append(np.linalg.norm(log_so3(r.R_bar @ Rb.T)))
        pos.append(np.linalg.norm(r.xbar_h - xh))
    corner = np.concatenate(corner)
    n_ok = len(rot)
    print(f"poses: {len(ps)} (distance 5-15 m, tilt <= 30 deg, any yaw, anywhere in view); "
          f"measured {n_ok}, lost {sum(lost.values())} {lost}")
    print(f"corner error of detected features: median {np.median(corner):.3f} px, "
          f"p95 {np.percentile(corner, 95):.3f}, max {corner.max():.3f}; "
          f"wrong correspondences: {wrong} of {n_ok} ({100 * wrong / max(n_ok, 1):.1f}%)")
    summarize("rendered JPEG frames", rot, pos)
    sigma = float(np.sqrt(np.mean(corner ** 2) / 2))  # per-axis σ with the same RMS
    irot, ipos = [], []
    for x, R, L, uv in ps:
        Rm, xm = ideal(ref, K, uv, sigma, rng)
        Rb, xh = truth(x, R, L, d_star)
        irot.append(np.linalg.norm(log_so3(Rm @ Rb.T)))
        ipos.append(np.linalg.norm(xm - xh))
    summarize(f"ideal + Gaussian σ={sigma:.3f} px/axis", irot, ipos)
    # the desired pose: 10 m above, level, aligned (small perturbations, fresh noise)
    drot, dpos = [], []
    for k in range(100):
        L = LeaderState(0.0, np.array([0.0, 0.0, -scene.pattern.height]), rot_z(0.0),
                        np.zeros(3), np.zeros(3))
        R = rot_z(rng.normal(0, 0.01)) @ rot_x(rng.normal(0, 0.01))
        x = L.x_IL_I + np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), -d_star])
        vis = LeaderVision(ref, track=False)
        f = cam.capture(0.0, x, R, GimbalState(), L)
        r = vis.process(f.jpeg, f.meta)
        if r.ok:
            Rb, xh = truth(x, R, L, d_star)
            drot.append(np.linalg.norm(log_so3(r.R_bar @ Rb.T)))
            dpos.append(np.linalg.norm(r.xbar_h - xh))
    summarize("at the desired 10 m pose", drot, dpos,
              f"({len(drot)} frames; target median <= 5 mrad)")


if __name__ == "__main__":
    main()
