"""Ground-marker vision (Appendix I): R̄ and x̄/d* against the survey reference F*."""

import math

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
