"""The camera sensor: exposure → rendered image → noise/blur → JPEG with metadata.

A frame is what a real onboard camera hands its computer: JPEG bytes plus a small
metadata record (``FrameMeta``): sim time of exposure, sequence number, intrinsics A and
the pan/tilt angles at exposure (the companion needs R_C^F of eq. (8) for the frame).
The metadata serialises to JSON so any transport can carry it next to the bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vtrack.geometry.camera import Intrinsics, camera_pose
from vtrack.wire.frame_meta import FrameMeta
from .render import NoiseBank, Scene, render

__all__ = ["FrameMeta", "Frame", "CameraSensor", "encode_jpeg", "intrinsics_from_scenario"]


@dataclass(frozen=True)
class Frame:
    meta: FrameMeta
    jpeg: bytes
    published: bool = False  # put on the wire already (by the render thread, vehicle_sim)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def intrinsics_from_scenario(cam) -> Intrinsics:
    """A from a :class:`vtrack.config.schema.Camera` section (square pixels, no skew)."""
    cx = cam.cx_px if cam.cx_px >= 0 else (cam.width_px - 1) / 2.0
    cy = cam.cy_px if cam.cy_px >= 0 else (cam.height_px - 1) / 2.0
    return Intrinsics(cam.width_px, cam.height_px, cam.focal_px, cam.focal_px, cx, cy)


class CameraSensor:
    """Renders and encodes frames; owns the sequence counter and the noise generator."""

    def __init__(self, scene: Scene, K: Intrinsics, *, jpeg_quality: int = 90,
                 noise_std_dn: float = 0.0, blur_sigma_px: float = 0.0, seed: int = 0):
        self.scene = scene
        self.K = K
        self.quality = jpeg_quality
        self.blur = blur_sigma_px
        self.noise = NoiseBank((K.height, K.width, scene.channels), noise_std_dn,
                               np.random.default_rng(seed))
        self.seq = 0
        self._buf = np.empty((K.height, K.width, scene.channels), dtype=np.uint8)

    @classmethod
    def from_scenario(cls, sc, scene: Scene | None = None) -> "CameraSensor":
        c = sc.camera
        return cls(scene or Scene.from_scenario(sc), intrinsics_from_scenario(c),
                   jpeg_quality=c.jpeg_quality, noise_std_dn=c.noise_std_dn,
                   blur_sigma_px=c.blur_sigma_px, seed=sc.seed)

    def image(self, x_IF_I, R_I_F, gimbal, leader=None) -> np.ndarray:
        """The processed (blurred, noisy) image for a body pose and gimbal state."""
        x_IC, R_I_C = camera_pose(x_IF_I, R_I_F, gimbal.R_F_C)
        img = render(self.scene, self.K, x_IC, R_I_C, leader, out=self._buf)
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur).reshape(img.shape)
        img = self.noise.apply(img)
        return img.reshape(self.K.height, self.K.width, -1)

    def capture(self, t: float, x_IF_I, R_I_F, gimbal, leader=None) -> Frame:
        img = self.image(x_IF_I, R_I_F, gimbal, leader)
        K = self.K
        meta = FrameMeta(self.seq, float(t), K.width, K.height, K.fx, K.fy, K.cx, K.cy,
                         float(gimbal.pan), float(gimbal.tilt), "jpeg", self.scene.channels,
                         self.quality)
        self.seq += 1
        return Frame(meta, encode_jpeg(img if img.shape[2] == 3 else img[..., 0], self.quality))
