"""The per-frame fast paths give exactly what the straightforward versions give:
the leader's two squares refined in one batch (mixed polarity and sample counts) as one
square at a time, and the sensor noise in uint8 parts as the saturating int16 add."""

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.leader_pattern import detect_pattern, refine_quad, refine_quads
from vtrack.geometry.so3 import rot_z
from vtrack.vehicle.camera.render import NoiseBank, Scene
from vtrack.vehicle.camera.sensor import CameraSensor
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.world.leader import LeaderState


@pytest.fixture(scope="module")
def leader_frames():
    sc = scenario.load("leader-follow")
    scene = Scene.from_scenario(sc)
    cam = CameraSensor.from_scenario(sc, scene)
    out = []
    for k, h in enumerate((6.0, 9.0, 13.0)):
        L = LeaderState(0.0, np.array([0.0, 0.0, -scene.pattern.height]), rot_z(0.4 * k),
                        np.zeros(3), np.zeros(3))
        x = L.x_IL_I + np.array([0.5, -0.3, -h])
        fr = cam.capture(0.0, x, rot_z(0.2 - 0.3 * k), GimbalState(), L)
        out.append(cv2.imdecode(np.frombuffer(fr.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE))
    return out


def test_mixed_batch_equals_one_quad_at_a_time(leader_frames):
    seen_k = set()
    for img in leader_frames:
        det = detect_pattern(img)
        outer, inner = det.points[:4], det.points[4:]
        quads = np.stack((outer, inner, outer + 0.7, inner[::-1] * 0.01 + 5))  # + a tiny one
        dark = np.array([True, False, True, False])
        c, rms, why = refine_quads(img, quads, dark)
        side = np.hypot(*(np.roll(quads, -1, axis=1) - quads).transpose(2, 0, 1)).min(axis=1)
        seen_k.update(np.ceil(2 * np.clip(0.05 * side[:3], 2.5, 10.0) / 0.5 + 1e-9).astype(int))
        for q, d, ci, ei, wi in zip(quads, dark, c, rms, why):
            try:
                c1, e1 = refine_quad(img, q, dark_inside=bool(d))
            except Exception as exc:  # refused alone: refused in the batch, same reason
                assert wi is not None and wi[0] == exc.reason
                assert np.array_equal(ci, q)
                continue
            assert wi is None and np.array_equal(ci, c1) and ei == e1
        assert why[3] is not None  # the tiny quad
        # refined again from the detection's corners: where the detection put them
        assert np.abs(c[0] - outer).max() < 0.2 and np.abs(c[1] - inner).max() < 0.2
    assert len(seen_k) >= 2  # the batch really mixed sample counts


@pytest.mark.parametrize("shape", [(48, 64, 1), (48, 64, 3), (48, 64)])
def test_noise_parts_equal_saturating_add(shape):
    sigma = 40.0  # large, so that many pixels saturate at both ends
    nb = NoiseBank(shape, sigma, np.random.default_rng(3), count=2, pad=8)
    ref_rng = np.random.default_rng(3)
    c = shape[2] if len(shape) > 2 else 1
    fields = [np.round(ref_rng.standard_normal((shape[0] + 8, shape[1] + 8, c)) * sigma)
              .astype(np.int16) for _ in range(2)]
    img_rng = np.random.default_rng(9)
    for _ in range(5):
        img = img_rng.integers(0, 256, shape, dtype=np.uint8)
        i = int(ref_rng.integers(2))
        dy, dx = (int(v) for v in ref_rng.integers(0, 8, size=2))
        n = fields[i][dy:dy + shape[0], dx:dx + shape[1]].reshape(img.shape)
        want = np.clip(img.astype(np.int32) + n, 0, 255).astype(np.uint8)
        got = nb.apply(img.copy())
        assert got.shape == img.shape and got.dtype == np.uint8
        assert np.array_equal(got, want)
        assert (want == 0).any() and (want == 255).any()
