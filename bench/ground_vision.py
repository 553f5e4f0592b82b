"""GroundVision per frame on a track-circle flight: full ArUco detection in every frame
(the path before issue 12) against tracking the markers between detections, timed in
the same run frame by frame (interleaved), with their errors against ground truth; then
the cost of measuring a recorded desired sequence (``sequence load``), both ways.

    python bench/ground_vision.py [--duration 60] [--sequence RUN_DIR]

Frames: the model rung's track-circle flight (the seed's start 1 m up, the climb onto the
25 m circle at 10 m, 30 Hz), its true poses and gimbal angles rendered by the simulator
(mono, JPEG q90, noise 2 DN); ground truth R̄ = R_I^Cᵀ R_I^C*, x̄/d* of (78), (80).
Paths, each frame in turn:
  old       the code before issue 12: detectMarkers on the whole image, each marker's
            edges refined one marker at a time (refine_quad), then (19), (17), (82)
  detect    GroundVision(track=False): the same detection, edges refined in one batch
  track     GroundVision(): markers tracked between full detections (marker_track.py)
Targets (issue 12): track median <= 4 ms, p90 <= 12 ms; accuracy not worse than detect.
``--sequence``: a recorded run folder (``sitl run record-circle``); its frames are
measured by desired_track() with each GroundVision, timed, and compared frame by frame.
"""

import argparse
import os
import time

import _common  # noqa: F401  (sets sys.path)
import cv2
import numpy as np

from vtrack import config as scenario
from vtrack.companion.control.trajectory_tracker import truth_signals
from vtrack.companion.vision.frames import check_exposure, decode_grey
from vtrack.companion.vision.homography import (choose_solution, decompose,
                                                estimate_collineation, euclidean_homography)
from vtrack.companion.vision.leader_pattern import refine_quad
from vtrack.companion.vision.markers import GroundVision, marker_reference
from vtrack.companion.vision.result import VisionError
from vtrack.geometry.so3 import log_so3, rpy_to_R
from vtrack.vehicle.camera.reference import survey_reference_view
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor
from vtrack.vehicle.physics.gimbal import GimbalState


class OldGroundVision:
    """GroundVision.process_image as it was at 971a802 (before issue 12), for timing."""

    def __init__(self, ref, min_side_px=30.0):
        d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_250)
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.minMarkerPerimeterRate = 0.03
        self.det, self.ref, self.min_side = cv2.aruco.ArucoDetector(d, p), ref, min_side_px

    def detect(self, img):
        corners, ids, _ = self.det.detectMarkers(img)
        out = {}
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel()):
            c = c.reshape(4, 2).astype(np.float64)
            if float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1))) < self.min_side:
                continue
            try:
                c, _ = refine_quad(img, c, dark_inside=True)
            except VisionError:
                pass
            out[int(i)] = c
        return out

    def process_image(self, img, A):
        check_exposure(img)
        found = self.detect(img)
        shared = sorted(set(found) & set(self.ref.markers))
        p_ref = np.vstack([self.ref.markers[i] for i in shared])
        p_cur = np.vstack([found[i] for i in shared])
        G, inl, rms, cond = estimate_collineation(p_ref, p_cur, robust=len(shared) > 2)
        m_ref = np.linalg.solve(self.ref.A, np.column_stack((p_ref, np.ones(len(p_ref)))).T).T
        m_cur = np.linalg.solve(A, np.column_stack((p_cur, np.ones(len(p_cur)))).T).T
        H = euclidean_homography(G, A, self.ref.A, m_ref[inl])
        R, xh, _n = choose_solution(decompose(H, m_ref[inl], m_cur[inl]), self.ref.n_star, H)
        return R, xh, int(inl.sum())


def flight(sc, duration):
    """(t, x_IF, R_I_F, pan, tilt) at the camera rate of the model rung's flight."""
    from vtrack.ladder.model_tracking import run_track_model

    log = run_track_model(sc, duration)
    return [(t, x, rpy_to_R(rpy), g[0], g[1])
            for t, x, rpy, g in zip(log.t, log.x_F, log.rpy_F, log.gimbal)]


def stats(name, ms, extra=""):
    ms = np.asarray(ms)
    print(f"  {name:<8} median {np.median(ms):6.2f} ms   p90 {np.percentile(ms, 90):6.2f} ms   "
          f"mean {ms.mean():6.2f} ms {extra}")
    return float(np.median(ms)), float(np.percentile(ms, 90))


def err_line(name, e):
    e = np.asarray(e)
    print(f"  {name:<8} rotation median {np.median(e[:, 0]):.3f} p95 {np.percentile(e[:, 0], 95):.3f} "
          f"max {e[:, 0].max():.3f} mrad | position (d*·x̄_h) median {np.median(e[:, 1]):.2f} "
          f"p95 {np.percentile(e[:, 1], 95):.2f} max {e[:, 1].max():.2f} cm")


def bench_flight(sc, ref, xs, Rs, duration):
    scene = Scene.from_scenario(sc)
    cam = CameraSensor.from_scenario(sc, scene)
    d_star = -float(xs[2])
    poses = flight(sc, duration)
    frames = []
    for t, x, R, pan, tilt in poses:
        f = cam.capture(t, x, R, GimbalState(pan, tilt))
        Rb, xh, _, _ = truth_signals(x, R, pan, tilt, x, R, pan, tilt, xs, Rs, d_star)
        frames.append((f, Rb, xh))
    A = cam.K.A
    old, det, trk = OldGroundVision(ref), GroundVision(ref, track=False), GroundVision(ref)
    ms = {"old": [], "detect": [], "track": []}
    cpu = {"old": [], "detect": [], "track": []}  # this thread's CPU, ms (load barely moves it)
    err = {"old": [], "detect": [], "track": []}
    lost = {"old": 0, "detect": 0, "track": 0}
    paths, diff = [], []
    for k, (f, Rb, xh) in enumerate(frames):
        order = [("old", old), ("detect", det), ("track", trk)]
        order = order[k % 3:] + order[:k % 3]  # interleave: no path always runs first
        out = {}
        for name, v in order:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                img = decode_grey(f.jpeg, f.meta.width, f.meta.height)
                r = v.process_image(img, A)
            except VisionError:
                r = None
            ms[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.thread_time() - c0) * 1e3)
            if r is None:
                lost[name] += 1
                continue
            R, x = (r[0], r[1]) if name == "old" else (r.R_bar, r.xbar_h)
            if name == "track":
                paths.append(r.path)
            out[name] = (R, x)
            err[name].append((1e3 * np.linalg.norm(log_so3(R @ Rb.T)),
                              100 * d_star * np.linalg.norm(x - xh)))
        if "track" in out and "detect" in out:
            diff.append((1e3 * np.linalg.norm(log_so3(out["track"][0] @ out["detect"][0].T)),
                         100 * d_star * np.linalg.norm(out["track"][1] - out["detect"][1])))
    print(f"flight: {len(frames)} frames ({duration:g} s of the model rung's track-circle flight "
          f"at {sc.camera.rate_hz:g} Hz; decode + vision per frame)")
    res = {}
    for name in ms:
        share = f"({100 * paths.count('track') / max(1, len(paths)):.1f}% tracked)" \
            if name == "track" else ""
        res[name] = stats(name, ms[name], f"lost {lost[name]} {share}")
    print(f"  ratios: old/track median {res['old'][0] / res['track'][0]:.2f}x, p90 "
          f"{res['old'][1] / res['track'][1]:.2f}x; detect/track median "
          f"{res['detect'][0] / res['track'][0]:.2f}x")
    print("  CPU of this thread per frame (what the machine's load barely moves; the targets "
          "are wall-clock, which on a quiet machine is about this):")
    for name in cpu:
        c = np.asarray(cpu[name])
        print(f"  {name:<8} CPU median {np.median(c):6.2f} ms   p90 {np.percentile(c, 90):6.2f} ms"
              f"   mean {c.mean():6.2f} ms")
    print("accuracy against ground truth:")
    for name in err:
        err_line(name, err[name])
    d = np.asarray(diff)
    print(f"  track vs detect, same frame: rotation median {np.median(d[:, 0]):.3f} max "
          f"{d[:, 0].max():.3f} mrad, position median {np.median(d[:, 1]):.2f} max "
          f"{d[:, 1].max():.2f} cm")


def bench_sequence(ref, run_dir):
    from vtrack.companion.vision.sequence import desired_track, load_sequence

    t0 = time.perf_counter()
    seq = load_sequence(run_dir)
    t_read = time.perf_counter() - t0
    print(f"sequence {run_dir}: {len(seq)} frames, {seq.duration_s:.1f} s; reading the log "
          f"{t_read:.2f} s")

    class Old:  # desired_track() calls process_image(img, A) and reads .ok/.R_bar/.xbar_h
        def __init__(self):
            self.v = OldGroundVision(ref)

        def process_image(self, img, A):
            R, x, n = self.v.process_image(img, A)
            from vtrack.companion.vision.result import VisionResult
            return VisionResult(True, R_bar=R, xbar_h=x, features_used=n)

    walls, tracks = {}, {}
    for rep in range(2):  # old, new, old, new: the same machine state for both
        for name, mk in (("old", Old), ("track", lambda: GroundVision(ref))):
            t0 = time.perf_counter()
            tracks[name] = desired_track(seq, mk())
            walls.setdefault(name, []).append(time.perf_counter() - t0)
    for name, w in walls.items():
        print(f"  {name:<6} measuring the desired frames: {min(w):6.2f} s (best of 2: "
              f"{', '.join(f'{x:.2f}' for x in w)}), {tracks[name].dropped} dropped")
    print(f"  ratio old/track {min(walls['old']) / min(walls['track']):.2f}x")
    a, b = tracks["old"], tracks["track"]
    if len(a.t_s) == len(b.t_s):
        dR = [1e3 * np.linalg.norm(log_so3(x @ y.T)) for x, y in zip(a.R_bar_d, b.R_bar_d)]
        dx = np.linalg.norm(a.xbar_dh - b.xbar_dh, axis=1)
        print(f"  R̄_d track vs old: median {np.median(dR):.3f} max {np.max(dR):.3f} mrad; "
              f"x̄_dh: median {np.median(dx):.2e} max {np.max(dx):.2e}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--sequence", default=None, help="a recorded run folder or .mcap")
    ap.add_argument("--opencv-threads", type=int, default=1,
                    help="cv2.setNumThreads (default 1: what the companion uses)")
    a = ap.parse_args()
    cv2.setNumThreads(a.opencv_threads)
    print(f"command: python bench/ground_vision.py --duration {a.duration:g}"
          + (f" --sequence {a.sequence}" if a.sequence else "")
          + f" --opencv-threads {a.opencv_threads}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start "
          "(shared: timings are noisy, compare paths within this run)")
    sc = scenario.load("track-circle")
    img, Kr, xs, Rs = survey_reference_view(sc, Scene.from_scenario(sc))
    ref = marker_reference(img, Kr.A, source="survey")
    bench_flight(sc, ref, xs, Rs, a.duration)
    if a.sequence:
        bench_sequence(ref, a.sequence)


if __name__ == "__main__":
    main()
