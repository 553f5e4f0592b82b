"""Companion vision against known geometry, and every bad input with its own reason."""

import itertools
import math

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.homography import (choose_solution, decompose, estimate_collineation,
                                         euclidean_homography)
from vtrack.companion.vision.pipeline import LeaderVision
from vtrack.companion.vision.reference import (leader_reference, load_intrinsics, load_leader_reference,
                                        save_intrinsics)
from vtrack.companion.vision.result import Reason, VisionError
from vtrack.geometry.camera import Intrinsics, project
from vtrack.geometry.relative import leader_follow_errors, leader_in_camera
from vtrack.geometry.so3 import exp_so3, log_so3, rot_x, rot_y, rot_z
from vtrack.vehicle.camera.reference import leader_reference_view
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor, encode_jpeg
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.leader import LeaderPattern, LeaderState

K = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
A = K.A
PATTERN = LeaderPattern(4.0, 2.0, 0.4, 0.5)


@pytest.fixture(scope="module")
def world():
    sc = scenario.load("leader-follow")
    scene = Scene(channels=1, pattern=PATTERN, seed=3)
    img, Kr = leader_reference_view(sc, scene)
    ref = leader_reference(img, Kr.A)
    cam = CameraSensor(scene, K, jpeg_quality=90, noise_std_dn=2.0, seed=1)
    return sc, scene, ref, cam, img


def leader_at(x, y, yaw):
    return LeaderState(0.0, np.array([x, y, -PATTERN.height]), rot_z(yaw), np.zeros(3),
                       np.zeros(3))


def truth(x, R, L, d=10.0):
    x_CL, R_LC = leader_in_camera(x, R, L.x_IL_I, L.R_I_L)
    Rb, xh, _ = leader_follow_errors(x_CL, R_LC, np.array([0, 0, d]), np.eye(3), d)
    return Rb, xh


def frame(cam, x, R, L):
    return cam.capture(0.0, x, R, GimbalState(), L)


# ------------------------------------------------------------------ known geometry

def synthetic(R, t, n, d=10.0, N=8, seed=0):
    """Reference points on the plane nᵀm = d, seen after (R, t): ideal pixels."""
    rng = np.random.default_rng(seed)
    # points on the plane in C*: pick plane coordinates and lift
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    m_ref = np.array([d * n + a * u + b * v for a, b in rng.uniform(-3, 3, (N, 2))])
    m_cur = m_ref @ R.T + t * d
    p_ref = (m_ref[:, :2] / m_ref[:, 2:]) * 500 + [319.5, 239.5]
    p_cur = (m_cur[:, :2] / m_cur[:, 2:]) * 500 + [319.5, 239.5]
    return p_ref, p_cur, m_ref / m_ref[:, 2:], m_cur / m_cur[:, 2:]


def test_a_homography_built_from_known_R_x_n_decomposes_back_to_it():
    rng = np.random.default_rng(2)
    for k in range(40):
        n = np.array([0.0, 0.0, 1.0]) if k % 2 else exp_so3(rng.normal(size=3) * 0.2) @ [0, 0, 1.0]
        R = exp_so3(rng.normal(size=3) * 0.3)
        t = rng.normal(size=3) * 0.2
        p_ref, p_cur, mr, mc = synthetic(R, t, n, seed=k)
        G, inl, rms, cond = estimate_collineation(p_ref, p_cur)
        assert rms < 1e-3 and inl.all()
        H = euclidean_homography(G, A, A, mr)
        np.testing.assert_allclose(H, R + np.outer(t, n), atol=1e-5)
        Rb, xh, nn = choose_solution(decompose(H, mr, mc), n)
        np.testing.assert_allclose(Rb, R, atol=1e-5)
        np.testing.assert_allclose(xh, t, atol=1e-5)
        np.testing.assert_allclose(nn, n, atol=1e-5)


def test_solution_choice_does_not_depend_on_the_order_opencv_returns():
    R, t, n = exp_so3([0.1, -0.2, 0.4]), np.array([0.1, 0.05, -0.2]), np.array([0, 0, 1.0])
    p_ref, p_cur, mr, mc = synthetic(R, t, n)
    G, *_ = estimate_collineation(p_ref, p_cur)
    H = euclidean_homography(G, A, A, mr)
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    sols = [(np.asarray(a), np.asarray(b).ravel(), np.asarray(c).ravel()) for a, b, c in
            zip(Rs, ts, ns)]
    assert len(sols) == 4
    for perm in itertools.permutations(sols):
        for HH in (None, H):  # by normal alone, and the pipeline's known-normal way
            Rb, xh, _ = choose_solution(list(perm), n, HH)
            np.testing.assert_allclose(Rb, R, atol=1e-5)
            np.testing.assert_allclose(xh, t, atol=1e-5)


def test_at_the_goal_the_single_n_zero_solution_gives_identity_and_zero():
    p_ref, p_cur, mr, mc = synthetic(np.eye(3), np.zeros(3), np.array([0, 0, 1.0]))
    G, *_ = estimate_collineation(p_ref, p_cur)
    H = euclidean_homography(G, A, A, mr)
    sols = decompose(H, mr, mc)
    assert len(sols) == 1 and np.linalg.norm(sols[0][2]) == 0  # OpenCV's n = 0 case
    for HH in (None, H):
        Rb, xh, _ = choose_solution(sols, np.array([0, 0, 1.0]), HH)
        np.testing.assert_allclose(Rb, np.eye(3), atol=1e-6)
        assert np.linalg.norm(xh) < 1e-6


def test_near_the_goal_the_known_normal_solution_holds_when_opencvs_normals_do_not():
    """A tiny translation leaves the plane normal unobservable from H: OpenCV's normals
    are noise, the known-normal solution is still right."""
    rng = np.random.default_rng(4)
    R, t, n = exp_so3([0.004, -0.003, 0.2]), np.array([0.003, -0.002, 0.001]), np.array([0, 0, 1.0])
    p_ref, p_cur, mr, mc = synthetic(R, t, n)
    p_cur = p_cur + rng.normal(0, 0.1, p_cur.shape)
    G, *_ = estimate_collineation(p_ref, p_cur)
    mc = np.linalg.solve(A, np.column_stack((p_cur, np.ones(8))).T).T
    H = euclidean_homography(G, A, A, mr)
    Rb, xh, nn = choose_solution(decompose(H, mr, mc), n, H)
    assert np.linalg.norm(log_so3(Rb @ R.T)) < 0.005 and np.linalg.norm(xh - t) < 0.005
    np.testing.assert_allclose(nn, n)


def test_rendered_frames_give_R_bar_and_x_bar_h_near_the_truth(world):
    _, _, ref, cam, _ = world
    assert ref.n_star == pytest.approx([0, 0, 1], abs=1e-3)
    assert ref.d_star == pytest.approx(10.0, abs=0.02)
    vis = LeaderVision(ref)
    rng = np.random.default_rng(9)
    errs = []
    for k in range(12):
        L = leader_at(0.0, 0.0, rng.uniform(-math.pi, math.pi))
        R = rot_z(rng.uniform(-math.pi, math.pi)) @ rot_x(rng.uniform(-.2, .2))
        x = L.x_IL_I + R @ np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(8, 12)])
        r = vis.process(frame(cam, x, R, L).jpeg, frame(cam, x, R, L).meta)
        assert r.ok, r.reason
        Rb, xh = truth(x, R, L)
        errs.append(np.linalg.norm(log_so3(r.R_bar @ Rb.T)))
        assert np.linalg.norm(r.xbar_h - xh) < 0.03
        assert r.features_used == 8 and r.reproj_rms_px < 1.0
    assert np.median(errs) < 0.01


def test_a_known_90_degree_rotation_is_recovered_not_aliased(world):
    _, _, ref, cam, _ = world
    vis = LeaderVision(ref, track=False)
    for turn in (math.pi / 2, -math.pi / 2, math.pi * 0.999):
        L = leader_at(0.0, 0.0, turn)  # the leader turned, the camera as in the reference
        x = L.x_IL_I + np.array([0.0, 0.0, -10.0])
        f = frame(cam, x, np.eye(3), L)
        r = vis.process(f.jpeg, f.meta)
        assert r.ok, r.reason
        e = log_so3(r.R_bar)
        assert abs(np.linalg.norm(e) - abs(turn)) < 0.02  # not 0: the cue breaks the symmetry
        assert abs(abs(e[2]) - abs(turn)) < 0.02


def test_tracking_path_and_reacquisition_after_a_loss(world):
    _, _, ref, cam, _ = world
    vis = LeaderVision(ref)
    L = leader_at(0.0, 0.0, 0.3)
    R = rot_z(0.2)
    paths = []
    for k in range(5):
        x = L.x_IL_I + np.array([0.1 * k, 0.0, -10.0])
        f = frame(cam, x, R, L)
        paths.append(vis.process(f.jpeg, f.meta).path)
    assert paths[0] == "detect" and paths[1:] == ["track"] * 4
    blank = encode_jpeg(np.full((480, 640), 90, np.uint8), 90)
    assert vis.process(blank, {"width": 640, "height": 480}).reason == Reason.BLANK
    f = frame(cam, L.x_IL_I + np.array([2.0, 1.0, -9.0]), R, L)
    r = vis.process(f.jpeg, f.meta)
    assert r.ok and r.path == "detect"


def test_hidden_cue_keeps_its_labels_by_continuity_only_when_tracking(world):
    _, scene, ref, cam, _ = world
    L = leader_at(0.0, 0.0, 0.5)
    x, R = L.x_IL_I + np.array([0.0, 0.0, -10.0]), np.eye(3)
    f = frame(cam, x, R, L)
    img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    cue_uv, _ = project(K, x, R, (L.x_IL_I + L.R_I_L @ PATTERN.cue_center_L)[None, :])
    hidden = img.copy()
    cv2.circle(hidden, tuple(int(v) for v in cue_uv[0]), 16, 22, -1)  # paint the cue black
    vis = LeaderVision(ref)
    assert vis.process(f.jpeg, f.meta).ok
    r = vis.process(encode_jpeg(hidden, 90), f.meta)
    assert r.ok and np.linalg.norm(log_so3(r.R_bar @ truth(x, R, L)[0].T)) < 0.01
    fresh = LeaderVision(ref)
    assert fresh.process(encode_jpeg(hidden, 90), f.meta).reason == Reason.NO_CUE


# ------------------------------------------------------------------ bad input

def _good(world):
    _, _, ref, cam, _ = world
    L = leader_at(0.0, 0.0, 0.2)
    x = L.x_IL_I + np.array([0.3, -0.2, -10.0])
    return ref, frame(cam, x, np.eye(3), L), L, x


def _reason(ref, data, meta):
    r = LeaderVision(ref).process(data, meta)
    assert not r.ok and r.R_bar is None and r.xbar_h is None
    return r.reason


def test_each_bad_frame_gets_its_own_reason_and_nothing_raises(world):
    ref, f, L, x = _good(world)
    meta = f.meta
    img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    cases = {
        Reason.EMPTY: b"",
        Reason.TRUNCATED: f.jpeg[: len(f.jpeg) // 2],
        Reason.DECODE: f.jpeg[:200] + bytes(range(256)) * 4 + b"\xff\xd9",
        Reason.SIZE: encode_jpeg(cv2.resize(img, (320, 240)), 90),
        Reason.CHANNELS: encode_jpeg(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), 90),
        Reason.BLANK: encode_jpeg(np.full((480, 640), 128, np.uint8), 90),
        Reason.SATURATED: encode_jpeg(np.full((480, 640), 255, np.uint8), 90),
    }
    for reason, data in cases.items():
        assert _reason(ref, data, meta) == reason, reason
    # the pattern partly out of view
    L2 = leader_at(0.0, 0.0, 0.2)
    part = frame(world[3], L2.x_IL_I + np.array([0.0, 3.5, -10.0]), np.eye(3), L2)
    assert _reason(ref, part.jpeg, part.meta) == Reason.OUT_OF_VIEW
    # occluded: a bar across the pattern; merged: the inner square filled in
    occ = img.copy()
    uv, _ = project(K, x, np.eye(3), L.features_I(PATTERN))
    c = uv.mean(axis=0).astype(int)
    cv2.rectangle(occ, (c[0] - 150, c[1] - 12), (c[0] + 150, c[1] + 12), 150, -1)
    assert _reason(ref, encode_jpeg(occ, 90), meta) in (Reason.OCCLUDED, Reason.NOT_FOUND)
    merged = img.copy()
    cv2.fillConvexPoly(merged, uv[4:].astype(np.int32), 22)
    assert _reason(ref, encode_jpeg(merged, 90), meta) == Reason.OCCLUDED
    # a frame of the ground only
    ground = frame(world[3], np.array([200.0, 200.0, -10.0]), np.eye(3), L)
    assert _reason(ref, ground.jpeg, ground.meta) == Reason.NOT_FOUND


def test_pattern_seen_nearly_edge_on_is_refused_as_degenerate(world):
    ref, _, L, _ = _good(world)
    # 84° off the plate's normal: the squares collapse towards a line
    R = rot_y(math.radians(84))
    d = R @ np.array([0.0, 0.0, 1.0])
    x = L.x_IL_I - d * 12.0
    f = frame(world[3], x, R, L)
    r = LeaderVision(ref).process(f.jpeg, f.meta)
    assert not r.ok and r.reason in (Reason.COLLINEAR, Reason.NOT_FOUND, Reason.TOO_SMALL,
                                     Reason.OCCLUDED, Reason.NO_CUE)


def test_nearly_collinear_correspondences_are_a_failure_not_a_result():
    p_ref = np.array([[0, 0], [100, 1], [200, 0.5], [300, 1.2], [400, 0.1]], float)
    p_cur = p_ref + [10, 5]
    with pytest.raises(VisionError) as e:
        estimate_collineation(p_ref, p_cur)
    assert e.value.reason == Reason.COLLINEAR
    with pytest.raises(VisionError) as e:
        estimate_collineation(p_ref[:3], p_cur[:3])
    assert e.value.reason == Reason.TOO_FEW_MARKERS


def test_reference_files_round_trip_and_wrong_references_are_refused(world, tmp_path):
    sc, scene, ref, cam, img = world
    png = tmp_path / "ref.png"
    cv2.imwrite(str(png), img)
    for ext in ("yaml", "json"):
        path = tmp_path / f"cam.{ext}"
        save_intrinsics(path, K.A, (640, 480))
        A2, dist, size = load_intrinsics(path)
        np.testing.assert_allclose(A2, K.A)
        assert size == (640, 480)
        r2 = load_leader_reference(png, path)
        np.testing.assert_allclose(r2.points, ref.points, atol=1e-9)
    with pytest.raises(VisionError) as e:
        load_leader_reference(tmp_path / "missing.png", tmp_path / "cam.yaml")
    assert e.value.reason == Reason.FILE
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nimage_width: 640\n")
    with pytest.raises(VisionError) as e:
        load_intrinsics(bad)
    assert e.value.reason == Reason.INTRINSICS
    notimg = tmp_path / "x.png"
    notimg.write_bytes(b"not a png")
    with pytest.raises(VisionError) as e:
        load_leader_reference(notimg, tmp_path / "cam.yaml")
    assert e.value.reason == Reason.NOT_IMAGE
    # a reference of the wrong thing: ground only
    g = cv2.imdecode(np.frombuffer(frame(cam, np.array([200.0, 0, -10]), np.eye(3),
                                         leader_at(0, 0, 0)).jpeg, np.uint8), 0)
    with pytest.raises(VisionError) as e:
        leader_reference(g, K.A)
    assert e.value.reason == Reason.WRONG_THING
