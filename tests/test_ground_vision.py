"""Ground-marker vision (Appendix I): R̄ and x̄/d* against the survey reference F*."""

import math

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.markers import GroundVision, marker_reference
from vtrack.companion.vision.result import Reason
from vtrack.geometry.so3 import log_so3, rot_x, rot_z
from vtrack.vehicle.camera.reference import survey_reference_view
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor, encode_jpeg
from vtrack.vehicle.physics.gimbal import GimbalState


@pytest.fixture(scope="module")
def field():
    sc = scenario.load("track-circle")
    scene = Scene.from_scenario(sc)
    img, Kr, xs, Rs = survey_reference_view(sc, scene)
    ref = marker_reference(img, Kr.A)
    return sc, scene, ref, xs, Rs, CameraSensor.from_scenario(sc, scene)


def truth(x, R, xs, Rs, d_star):
    """R̄ = R_C_I R_I_C*, x̄/d* = R_C_I (x_IC* − x_IC)/d*  (78), (80) with the errata."""
    return R.T @ Rs, R.T @ (xs - x) / d_star


def test_the_survey_reference_resolves_every_marker_and_a_nadir_normal(field):
    sc, scene, ref, *_ = field
    assert len(ref.markers) == len(scene.markers)
    np.testing.assert_allclose(ref.n_star, [0, 0, 1], atol=0.01)
    assert ref.d_star is None  # mixed marker sizes: metric d* comes from the scenario


def test_frames_along_the_flight_give_R_bar_and_x_bar_h_near_the_truth(field):
    sc, scene, ref, xs, Rs, cam = field
    gv = GroundVision(ref)
    d_star = -xs[2]  # the reference's height above the ground
    tr = sc.trajectory
    poses = [(np.array([-1.0, 1.0, -1.0]), rot_z(1.57)),  # the seed's start, 1 m up
             (np.array([-0.5, 0.5, -4.0]), rot_z(0.8) @ rot_x(0.1))]
    for a in np.linspace(0, 2 * math.pi, 12, endpoint=False):
        ang = tr.start_angle_rad + a
        poses.append((np.array([tr.center_m[0] + tr.radius_m * math.cos(ang),
                                tr.center_m[1] + tr.radius_m * math.sin(ang), -10.0]),
                      rot_z(ang + math.pi / 2) @ rot_x(0.08)))
    for x, R in poses:
        f = cam.capture(0.0, x, R, GimbalState())
        r = gv.process(f.jpeg, f.meta)
        assert r.ok, (x, r.reason, r.detail)
        Rb, xh = truth(x, R, xs, Rs, d_star)
        assert np.linalg.norm(log_so3(r.R_bar @ Rb.T)) < 0.01, x
        assert np.linalg.norm(r.xbar_h - xh) < 0.01, x
        assert r.features_used >= 8


def test_no_shared_markers_is_a_reason_not_a_result(field):
    sc, scene, ref, xs, Rs, cam = field
    gv = GroundVision(ref)
    f = cam.capture(0.0, np.array([300.0, 300.0, -10.0]), np.eye(3), GimbalState())
    r = gv.process(f.jpeg, f.meta)
    assert not r.ok and r.reason == Reason.TOO_FEW_MARKERS
    assert gv.process(encode_jpeg(np.full((480, 640), 128, np.uint8), 90),
                      f.meta).reason == Reason.BLANK
    assert gv.process(b"\xff\xd8garbage", f.meta).reason == Reason.TRUNCATED


def _climb_and_circle(sc, n_climb=20, n_circle=40):
    """Consecutive 30 Hz poses: the end of the climb from the seed's start, then along the
    circle at 1 m/s with a gentle attitude wobble (a continuous flight)."""
    tr = sc.trajectory
    out = []
    for k in range(n_climb):  # 2 m/s up from 3 m, drifting
        out.append((np.array([-1.0 + 0.01 * k, 1.0, -3.0 - 2.0 * k / 30]),
                    rot_z(1.57 - 0.01 * k) @ rot_x(0.02 * math.sin(k / 5))))
    for k in range(n_circle):
        ang = tr.start_angle_rad + 0.3 + k / 30 / tr.radius_m
        out.append((np.array([tr.center_m[0] + tr.radius_m * math.cos(ang),
                              tr.center_m[1] + tr.radius_m * math.sin(ang), -10.0]),
                    rot_z(ang + math.pi / 2) @ rot_x(0.05 * math.sin(k / 4))))
    return out


def test_tracking_gives_the_full_detections_measurement_over_a_flight(field):
    """Frame by frame, the tracked path (markers followed from the last frame, measured
    where predicted) agrees with a full detection of the same frame, and both with the
    truth; almost every frame is tracked."""
    sc, scene, ref, xs, Rs, cam = field
    d_star = -xs[2]
    tracked, full = GroundVision(ref), GroundVision(ref, track=False)
    paths, dR, dx = [], [], []
    for x, R in _climb_and_circle(sc):
        f = cam.capture(0.0, x, R, GimbalState())
        a, b = tracked.process(f.jpeg, f.meta), full.process(f.jpeg, f.meta)
        assert a.ok and b.ok, (x, a.reason, a.detail, b.reason)
        assert b.path == "detect"
        paths.append(a.path)
        dR.append(np.linalg.norm(log_so3(a.R_bar @ b.R_bar.T)))
        dx.append(np.linalg.norm(a.xbar_h - b.xbar_h))
        assert a.features_used >= b.features_used - 8  # at most two markers fewer
        Rb, xh = truth(x, R, xs, Rs, d_star)
        assert np.linalg.norm(log_so3(a.R_bar @ Rb.T)) < 0.01
        assert np.linalg.norm(a.xbar_h - xh) < 0.01
    assert paths[0] == "detect" and paths.count("track") >= len(paths) - 3, paths
    # the two differ only where they use different markers (tracking finds some that
    # ArUco misses): within the single-frame noise of either (≈ 0.5 mrad, 2 cm)
    assert np.median(dR) < 5e-4 and max(dR) < 3e-3, (np.median(dR), max(dR))
    assert np.median(dx) < 3e-4 and max(dx) < 2e-3, (np.median(dx), max(dx))  # × d* = 60 m


def test_after_the_view_jumps_the_markers_are_found_again_by_a_full_detection(field):
    sc, scene, ref, xs, Rs, cam = field
    d_star = -xs[2]
    gv = GroundVision(ref)
    poses = _climb_and_circle(sc, 0, 5)
    for x, R in poses:
        r = gv.process(cam.capture(0.0, x, R, GimbalState()).jpeg)
    assert r.ok and r.path == "track"
    # half way round the circle: none of the tracked markers is in view any more
    tr = sc.trajectory
    ang = tr.start_angle_rad + math.pi
    x = np.array([tr.center_m[0] + tr.radius_m * math.cos(ang),
                  tr.center_m[1] + tr.radius_m * math.sin(ang), -10.0])
    R = rot_z(ang + math.pi / 2)
    f = cam.capture(0.0, x, R, GimbalState())
    r = gv.process(f.jpeg, f.meta)
    assert r.ok and r.path == "detect", (r.reason, r.detail)
    Rb, xh = truth(x, R, xs, Rs, d_star)
    assert np.linalg.norm(log_so3(r.R_bar @ Rb.T)) < 0.01 and np.linalg.norm(r.xbar_h - xh) < 0.01
    r = gv.process(cam.capture(0.0, x + [0.03, 0.0, 0.0], R, GimbalState()).jpeg, f.meta)
    assert r.ok and r.path == "track"


def test_a_frame_without_markers_is_refused_and_the_next_one_detected_afresh(field):
    sc, scene, ref, xs, Rs, cam = field
    gv = GroundVision(ref)
    x, R = _climb_and_circle(sc, 0, 1)[0]
    f = cam.capture(0.0, x, R, GimbalState())
    assert gv.process(f.jpeg, f.meta).ok
    assert gv.process(f.jpeg, f.meta).path == "track"
    empty = cam.capture(0.0, np.array([300.0, 300.0, -10.0]), np.eye(3), GimbalState())
    r = gv.process(empty.jpeg, empty.meta)
    assert not r.ok and r.reason == Reason.TOO_FEW_MARKERS and "shared" in r.detail
    r = gv.process(f.jpeg, f.meta)
    assert r.ok and r.path == "detect"


def test_a_marker_is_kept_only_where_its_bits_read_as_its_id(field):
    """The identity check of the tracked path: the bits read inside each detected marker
    are its own id's, and not another id's."""
    from vtrack.companion.vision.marker_track import marker_codes, read_codes, verify_codes
    from vtrack.companion.vision.markers import MarkerDetector

    sc, scene, ref, xs, Rs, cam = field
    x, R = _climb_and_circle(sc, 0, 1)[0]
    img = cv2.imdecode(np.frombuffer(cam.capture(0.0, x, R, GimbalState()).jpeg, np.uint8), 0)
    det = MarkerDetector()
    found = det.detect(img)
    ids = sorted(found)
    quads = np.array([found[i] for i in ids])
    codes = marker_codes(det.dictionary, ids)
    bits, contrast = read_codes(img, quads, 4)
    assert len(ids) >= 3 and np.all(bits == codes) and np.all(contrast > 50)
    assert np.all(verify_codes(img, quads, codes))
    assert not np.any(verify_codes(img, quads, np.roll(codes, 1, axis=0)))  # wrong ids
    assert not np.any(verify_codes(img, np.roll(quads, 1, axis=1), codes))  # turned 90°


def test_edges_refined_in_one_batch_equal_one_marker_at_a_time(field):
    from vtrack.companion.vision.leader_pattern import refine_quad, refine_quads

    sc, scene, ref, xs, Rs, cam = field
    x, R = _climb_and_circle(sc, 0, 1)[0]
    img = cv2.imdecode(np.frombuffer(cam.capture(0.0, x, R, GimbalState()).jpeg, np.uint8), 0)
    corners, ids, _ = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_250)).detectMarkers(img)
    quads = np.asarray(corners, float).reshape(-1, 4, 2)
    quads = np.concatenate((quads, quads[:3] * 0.02 + 100))  # three too small to refine
    batch, rms, why = refine_quads(img, quads, dark_inside=True)
    for q, c, e, w in zip(quads, batch, rms, why):
        try:
            c1, e1 = refine_quad(img, q, dark_inside=True)
        except Exception as exc:
            assert w is not None and w[0] == exc.reason
            continue
        assert w is None and np.array_equal(c, c1) and e == e1
