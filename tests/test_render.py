"""Rendered frames: exact geometry, the asymmetric cue, markers, horizon, JPEG + metadata."""

import math

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.geometry.camera import Intrinsics, project
from vtrack.geometry.so3 import rot_x, rot_y, rot_z, rpy_to_R
from vtrack.vehicle.camera.render import Scene, render
from vtrack.vehicle.camera.sensor import CameraSensor, FrameMeta
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.ground import layout_markers, marker_corners_I
from vtrack.vehicle.world.leader import LeaderPattern, LeaderState

K = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
PATTERN = LeaderPattern(4.0, 2.0, 0.4, 0.5)


@pytest.fixture(scope="module")
def leader_scene():
    return Scene(channels=1, pattern=PATTERN, seed=3)


@pytest.fixture(scope="module")
def track_scene():
    sc = scenario.load("track-circle")
    return Scene.from_scenario(sc), layout_markers(sc.ground)


def leader_at(x, y, yaw):
    return LeaderState(0.0, np.array([x, y, -PATTERN.height]), rot_z(yaw), np.zeros(3),
                       np.zeros(3))


def random_view(rng, leader, h_range=(5.0, 15.0), tilt=0.44, margin=15.0):
    """A camera h m above the plate, tilted up to ``tilt`` rad, any yaw, with the whole
    pattern somewhere in view."""
    feats = leader.features_I(PATTERN)
    while True:
        h = rng.uniform(*h_range)
        R = rot_z(rng.uniform(-math.pi, math.pi)) @ rot_x(rng.uniform(-tilt, tilt) / 1.4) \
            @ rot_y(rng.uniform(-tilt, tilt) / 1.4)
        u, v = rng.uniform(100, 540), rng.uniform(100, 380)
        d = R @ (K.A_inv @ np.array([u, v, 1.0]))
        if d[2] <= 0.2:
            continue
        x = leader.x_IL_I - d * (h / d[2])
        uv, z = project(K, x, R, feats)
        if np.all(z > 0) and uv.min() > margin and uv[:, 0].max() < K.width - margin and \
                uv[:, 1].max() < K.height - margin:
            return x, R, uv


def refine(img, uv, rng, win=5):
    seed = (uv + rng.uniform(-1.5, 1.5, uv.shape)).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    return cv2.cornerSubPix(img, seed, (win, win), (-1, -1), crit).reshape(-1, 2)


def test_rendered_features_land_within_half_a_pixel_of_their_projection(leader_scene):
    rng = np.random.default_rng(7)
    errs = []
    for _ in range(60):
        L = leader_at(rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-math.pi, math.pi))
        x, R, uv = random_view(rng, L)
        img = render(leader_scene, K, x, R, L)[..., 0]
        errs.append(np.linalg.norm(refine(img, uv, rng) - uv, axis=1))
    errs = np.concatenate(errs)
    assert np.max(errs) < 0.5, f"max {np.max(errs):.3f} px"
    # cornerSubPix pulls L-corners ~0.1 px into the square, symmetrically (it shrinks with
    # the window size): a detector bias, not a render offset, which would be one-sided.
    assert np.median(errs) < 0.25, f"median {np.median(errs):.3f} px"


def test_geometry_survives_noise_and_jpeg(leader_scene):
    sc = scenario.load("leader-follow")
    cam = CameraSensor(leader_scene, K, jpeg_quality=90, noise_std_dn=2.0, seed=1)
    rng = np.random.default_rng(11)
    errs = []
    for _ in range(20):
        L = leader_at(0.0, 0.0, rng.uniform(-math.pi, math.pi))
        x, R, uv = random_view(rng, L, (8.0, 12.0))
        fr = cam.capture(0.0, x, R, GimbalState(), L)
        img = cv2.imdecode(np.frombuffer(fr.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        errs.append(np.linalg.norm(refine(img, uv, rng) - uv, axis=1))
    assert np.max(np.concatenate(errs)) < 0.5
    assert sc.camera.jpeg_quality == 90


def test_a_turn_of_the_leader_by_90_degrees_shows_in_the_image(leader_scene):
    """Sample the ring midway along each side; exactly one side shows the white cue, and
    which one it is follows the leader's turn."""
    L0 = leader_at(3.0, -2.0, 0.4)
    x, R = L0.x_IL_I + np.array([0.5, -0.3, -10.0]), rot_z(1.2) @ rot_x(0.1)
    a, b = PATTERN.outer / 2, PATTERN.inner / 2
    mids_L = np.array([[(a + b) / 2, 0, 0], [0, (a + b) / 2, 0], [-(a + b) / 2, 0, 0],
                       [0, -(a + b) / 2, 0]])
    mids_uv, _ = project(K, x, R, L0.x_IL_I + mids_L @ L0.R_I_L.T)
    fronts = []
    for k in range(4):
        Lk = leader_at(3.0, -2.0, 0.4 + k * math.pi / 2)
        img = render(leader_scene, K, x, R, Lk)[..., 0]
        # the pattern's corners coincide for all four turns...
        uv0, _ = project(K, x, R, L0.features_I(PATTERN))
        uvk, _ = project(K, x, R, Lk.features_I(PATTERN))
        assert np.allclose(np.sort(uv0, axis=0), np.sort(uvk, axis=0), atol=1e-6)
        vals = [float(img[int(round(v)), int(round(u))]) for u, v in mids_uv]
        assert sum(v > 150 for v in vals) == 1 and sum(v < 60 for v in vals) == 3, vals
        fronts.append(int(np.argmax(vals)))
    # ... but the cue moves one side further with each quarter turn
    assert fronts == [0, 1, 2, 3]


def test_aruco_markers_render_where_the_geometry_puts_them(track_scene):
    scene, markers = track_scene
    corners_I = {m.id: marker_corners_I(m) for m in markers}
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_250)
    prm = cv2.aruco.DetectorParameters()
    prm.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(d, prm)
    # 10 m over the path (atlas), 1 m over the launch pad (detail markers), and tilted
    views = [(np.array([0.0, 0.0, -10.0]), rpy_to_R([0.0, 0.0, 0.3])),
             (np.array([-1.0, 1.0, -1.0]), rpy_to_R([0.01, 0.01, 1.57])),
             (np.array([15.0, 5.0, -10.0]), rpy_to_R([0.2, -0.15, 2.0])),
             (np.array([-0.5, 0.5, -3.0]), rpy_to_R([0.0, 0.1, -0.7]))]
    for x, R in views:
        img = render(scene, K, x, R)[..., 0]
        corners, ids, _ = det.detectMarkers(img)
        assert ids is not None and len(ids) >= 2
        errs = []
        for c, i in zip(corners, ids.ravel()):
            assert int(i) in corners_I, f"detected id {i} is not in the layout"
            uv, _ = project(K, x, R, corners_I[int(i)])
            # ArUco's refinement is itself off by up to ~1 px on markers of a few px per
            # module (the same with the atlas bypassed): judge geometry on ≥ 40 px ones.
            if np.linalg.norm(uv[0] - uv[1]) >= 40:
                errs.append(np.linalg.norm(c.reshape(4, 2) - uv, axis=1))
        assert errs, "no marker large enough to measure"
        errs = np.concatenate(errs)
        assert np.max(errs) < 0.5, (x, np.max(errs))


def test_horizon_shows_sky_and_camera_on_the_ground_does_not_break(leader_scene):
    R = rot_y(1.3)  # nose up by 75°: the optical axis is 15° below the horizon
    img = render(leader_scene, K, np.array([0.0, 0.0, -3.0]), R, leader_at(20, 0, 0))[..., 0]
    # camera x is body forward: the horizon crosses the image, sky on the right
    assert abs(float(np.mean(img[:, -20:])) - float(leader_scene.sky[0])) < 2.0
    assert np.std(img[:, :40]) > 3.0  # textured ground on the left
    img = render(leader_scene, K, np.array([0.0, 0.0, 0.0]), np.eye(3))
    assert img.shape == (480, 640, 1)


def test_colour_frames_and_metadata_round_trip():
    scene = Scene(channels=3, pattern=PATTERN)
    cam = CameraSensor(scene, K, jpeg_quality=80, noise_std_dn=1.0, blur_sigma_px=0.6)
    L = leader_at(0, 0, 0)
    g = GimbalState(0.1, -0.2)
    f0 = cam.capture(1.25, np.array([0.0, 0, -10.5]), np.eye(3), g, L)
    f1 = cam.capture(1.2833, np.array([0.0, 0, -10.5]), np.eye(3), g, L)
    assert (f0.meta.seq, f1.meta.seq) == (0, 1)
    m = FrameMeta.from_json(f0.meta.to_json())
    assert m == f0.meta and m.t_exposure_s == 1.25 and m.pan_rad == 0.1 and m.tilt_rad == -0.2
    assert m.intrinsics == K and m.channels == 3 and m.jpeg_quality == 80
    img = cv2.imdecode(np.frombuffer(f0.jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640, 3)


@pytest.mark.parametrize("cells,n", [(16, 2048), (64, 2048), (256, 2048), (6, 40)])
def test_periodic_cubic_equals_the_middle_of_a_3x3_tiling(cells, n):
    """The ground tile's octaves: resizing the tile with two wrapped cells around it gives
    the same bits as resizing a 3×3 tiling and cropping its middle (what it replaced);
    (6, 40) is not a whole number of texels per cell and takes the tiling itself."""
    from vtrack.vehicle.camera.render import _periodic_cubic

    lo = np.random.default_rng(cells).standard_normal((cells, cells)).astype(np.float32)
    want = cv2.resize(np.tile(lo, (3, 3)), (3 * n, 3 * n),
                      interpolation=cv2.INTER_CUBIC)[n:2 * n, n:2 * n]
    got = _periodic_cubic(lo, n)
    assert got.shape == (n, n) and float(np.abs(got).max()) > 0.1
    assert np.array_equal(got, want)
