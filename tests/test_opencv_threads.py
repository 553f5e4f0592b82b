"""The vehicle and the companion run OpenCV with one thread (vehicle_process.py,
companion/process.py: its pool only added CPU beside the render thread and the other
process).  That is a speed setting only: rendered pixels, JPEG bytes, the decoded image
and the vision's output are the same with one thread as with two, on both scenarios'
views (the leader, and the marker field's atlas plus high-resolution markers)."""

import math

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.pipeline import LeaderVision
from vtrack.geometry.so3 import rot_x, rot_z
from vtrack.ladder.vision_rung import scenario_leader_reference
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.leader import LeaderState


@pytest.fixture
def restore_threads():
    n = cv2.getNumThreads()
    yield
    cv2.setNumThreads(n)


def _frames(sc, scene, poses):
    cam = CameraSensor.from_scenario(sc, scene)  # the same noise draws each time
    return [cam.capture(0.0, x, R, GimbalState(), L) for x, R, L in poses]


@pytest.mark.parametrize("name", ["leader-follow", "track-circle"])
def test_one_opencv_thread_gives_the_same_frames_and_vision(name, restore_threads):
    sc = scenario.load(name)
    scene = Scene.from_scenario(sc)
    poses = []
    for k, h in enumerate((6.0, 9.0, 13.0) if scene.pattern is not None else (1.5, 6.0, 11.0)):
        L = None
        if scene.pattern is not None:
            L = LeaderState(0.0, np.array([0.0, 0.0, -scene.pattern.height]), rot_z(0.4 * k),
                            np.zeros(3), np.zeros(3))
        c = np.array([0.5, -0.3, -scene.pattern.height]) if L is not None else \
            np.array([25.0 * math.cos(k), 25.0 * math.sin(k), 0.0])
        poses.append((c + np.array([0.0, 0.0, -h]), rot_z(0.2 - 0.3 * k) @ rot_x(0.05 * k), L))
    out = {}
    for n in (2, 1):
        cv2.setNumThreads(n)
        frs = _frames(sc, scene, poses)
        imgs = [cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
                for f in frs]
        vis = None
        if scene.pattern is not None:
            vis = [LeaderVision(scenario_leader_reference(sc, scene)).process_image(im)
                   for im in imgs]
        out[n] = (frs, imgs, vis)
    (f2, i2, v2), (f1, i1, v1) = out[2], out[1]
    assert cv2.getNumThreads() == 1
    assert all(len(f.jpeg) > 1000 for f in f1)
    assert [f.jpeg for f in f1] == [f.jpeg for f in f2]
    for a, b in zip(i1, i2):
        assert a.std() > 3 and np.array_equal(a, b)
    if v1 is not None:
        assert all(r.ok for r in v1)
        for a, b in zip(v1, v2):
            assert np.array_equal(a.points, b.points) and np.array_equal(a.R_bar, b.R_bar)
            assert np.array_equal(a.xbar_h, b.xbar_h)
