"""Desired image sequences (Appendix I): the loader's errors for a foreign folder, the
desired track's interpolation, and a short record-then-track flight through `sitl run`."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from vtrack.companion.vision.reference import save_intrinsics
from vtrack.companion.vision.sequence import DesiredTrack, SequenceError, load_sequence
from vtrack.geometry.so3 import exp_so3, log_so3
from vehicle_helpers import ROOT

A = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _folder(tmp_path, n=3, times=None, intrinsics=True, index=True):
    d = tmp_path / "seq"
    d.mkdir()
    for i in range(n):
        cv2.imwrite(str(d / f"f{i:03d}.png"), np.full((480, 640), 100 + i, np.uint8))
    if intrinsics:
        save_intrinsics(d / "intrinsics.yaml", A, (640, 480))
    if index:
        times = times if times is not None else [0.1 * i for i in range(n)]
        rows = ["t_s,file"] + [f"{t},f{i:03d}.png" for i, t in enumerate(times)]
        (d / "index.csv").write_text("\n".join(rows) + "\n")
    return d


def test_a_valid_folder_loads(tmp_path):
    s = load_sequence(_folder(tmp_path))
    assert len(s) == 3 and s.duration_s == pytest.approx(0.2) and s.size == (640, 480)


@pytest.mark.parametrize("case,needle", [
    ("missing-frame", "frame 'gone.png' missing"),
    ("unreadable", "unreadable image"),
    ("out-of-order", "out of order"),
    ("no-intrinsics", "intrinsics missing"),
    ("no-index", "index.csv missing"),
    ("bad-time", "is not a number"),
    ("wrong-size", "the intrinsics say 640×480"),
    ("no-such-path", "no such file or folder"),
])
def test_foreign_sequence_errors_name_the_problem(tmp_path, case, needle):
    if case == "no-such-path":
        path = tmp_path / "nothing"
    elif case == "no-intrinsics":
        path = _folder(tmp_path, intrinsics=False)
    elif case == "no-index":
        path = _folder(tmp_path, index=False)
    elif case == "out-of-order":
        path = _folder(tmp_path, times=[0.0, 0.2, 0.1])
    else:
        path = _folder(tmp_path)
        idx = (path / "index.csv").read_text().splitlines()
        if case == "missing-frame":
            idx[2] = "0.1,gone.png"
        elif case == "unreadable":
            (path / "f001.png").write_bytes(b"not an image at all")
        elif case == "bad-time":
            idx[2] = "soon,f001.png"
        elif case == "wrong-size":
            cv2.imwrite(str(path / "f001.png"), np.zeros((240, 320), np.uint8))
        (path / "index.csv").write_text("\n".join(idx) + "\n")
    with pytest.raises(SequenceError, match=needle.replace("(", r"\(")):
        load_sequence(path)


def test_desired_track_interpolates_between_the_bracketing_frames():
    R0, R1 = np.eye(3), exp_so3(np.array([0.0, 0.0, 0.2]))
    tr = DesiredTrack(np.array([0.0, 1.0]), np.array([R0, R1]),
                      np.array([[0.0, 0, 0], [1.0, 2.0, 0]]))
    R, x = tr.at(0.25)
    assert np.allclose(log_so3(R), [0, 0, 0.05]) and np.allclose(x, [0.25, 0.5, 0])
    assert np.allclose(tr.at(-1)[1], [0, 0, 0]) and np.allclose(tr.at(5)[1], [1, 2, 0])


@pytest.mark.slow
def test_record_a_short_sequence_then_track_it_from_vision(tmp_path):
    """sitl run track-circle without --sequence flies record-circle first (the vehicle's
    own position controller along the circle), then tracks that recording from the
    camera alone: the error must shrink from the 9 m start towards the law's ultimate
    bound (≈ 4.6 m for d* = 60 m, tests/test_control_trajectory.py).  6.5 s: engaged at
    1.23 s, the error is below 6.5 m from 2.56 s and below 5 m from 3.24 s on (its least,
    3.35 m, at 5 s; 4.5 m at 9 s, the duration this test flew before)."""
    run = tmp_path / "track"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "track-circle",
                        "--duration", "6.5", "--out", str(run), "--no-progress"], env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (run / "record" / "flight.mcap").is_file()
    s = json.loads((run / "summary.json").read_text())
    assert s["diverged"] is False and s["tracking"]["engaged_at_s"] is not None
    from vtrack.logs.reader import load
    from vtrack.ladder.summary import track_errors
    cur = [o for _t, o in load(run / "flight.mcap", ["/truth"])["/truth"]]
    des = [o for _t, o in load(run / "record" / "flight.mcap", ["/truth"])["/truth"]]
    t, pos, ori = track_errors(cur, des, s["tracking"]["engaged_at_s"])
    assert pos[0] > 8.5 and pos[-1] < 6.5 and pos.min() < 5.0, (pos[0], pos.min(), pos[-1])
    assert ori[-1] < 0.1
    assert s["vision"]["ok"] > 0.9 * s["frames"]["processed"]


def test_measuring_a_desired_sequence_tracks_the_markers_from_frame_to_frame():
    """desired_track() measures a continuous desired flight with a tracking GroundVision:
    the same R̄_d, x̄_dh as a full detection in every frame (to the frames' noise), most
    frames tracked, an unmeasurable frame left out and the one after it detected afresh,
    and no tracking state left behind for the live frames."""
    import math

    from vtrack import config as scenario
    from vtrack.companion.vision.markers import GroundVision, marker_reference
    from vtrack.companion.vision.sequence import DesiredSequence, desired_track
    from vtrack.geometry.so3 import rot_z
    from vtrack.vehicle.camera.reference import survey_reference_view
    from vtrack.vehicle.camera.render import Scene
    from vtrack.vehicle.camera.sensor import CameraSensor, encode_jpeg
    from vtrack.vehicle.physics.gimbal import GimbalState

    sc = scenario.load("track-circle")
    scene = Scene.from_scenario(sc)
    img, Kr, _xs, _Rs = survey_reference_view(sc, scene)
    ref = marker_reference(img, Kr.A)
    cam = CameraSensor.from_scenario(sc, scene)
    tr = sc.trajectory
    ts = np.arange(25) / 30.0
    frames = []
    for t in ts:
        ang = tr.start_angle_rad + (2.0 + t) / tr.radius_m
        x = np.array([tr.center_m[0] + tr.radius_m * math.cos(ang),
                      tr.center_m[1] + tr.radius_m * math.sin(ang), -10.0])
        frames.append(cam.capture(t, x, rot_z(ang + math.pi / 2), GimbalState()).jpeg)
    frames[12] = encode_jpeg(np.full((480, 640), 128, np.uint8), 90)  # a blank frame
    seq = DesiredSequence("rendered", ts, cam.K.A, (640, 480), frames)

    class Counting(GroundVision):
        def process_image(self, img, A, timing=None):
            r = super().process_image(img, A, timing)
            self.paths.append(r.path)
            return r

    vis = Counting(ref)
    vis.paths = []
    tracked = desired_track(seq, vis)
    full = desired_track(seq, GroundVision(ref, track=False))
    assert tracked.dropped == full.dropped == 1 and len(tracked.t_s) == 24
    assert np.array_equal(tracked.t_s, full.t_s)
    dR = [np.linalg.norm(log_so3(a @ b.T)) for a, b in zip(tracked.R_bar_d, full.R_bar_d)]
    assert max(dR) < 3e-3 and np.max(np.abs(tracked.xbar_dh - full.xbar_dh)) < 2e-3
    assert vis.paths[0] == "detect" and vis.paths[12] == "detect"  # after the blank frame
    assert vis.paths.count("track") >= 20
    assert vis._prev_img is None  # the live frames start from a full detection
