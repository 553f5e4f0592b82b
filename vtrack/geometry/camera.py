"""Pinhole camera model, seed eq. (18): ``p = A m / z``.

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), u grows to
the right, v grows down.  ``m`` is a point in the camera frame C (x right, y down, z along
the optical axis), in metres.  ``A`` is the upper-triangular intrinsic matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Intrinsics", "project", "camera_pose"]


@dataclass(frozen=True)
class Intrinsics:
    """Camera intrinsics A (eq. (18)) and image size.  No lens distortion is modelled."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def A(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def A_inv(self) -> np.ndarray:
        return np.linalg.inv(self.A)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                   float(d["cx"]), float(d["cy"]))


def camera_pose(x_IF_I: np.ndarray, R_I_F: np.ndarray, R_F_C: np.ndarray):
    """Camera pose in I.  The camera's optical centre is at the body origin (seed §2).

    Returns ``(x_IC_I, R_I_C)``.
    """
    return np.asarray(x_IF_I, dtype=float), R_I_F @ R_F_C


def project(K: Intrinsics, x_IC_I: np.ndarray, R_I_C: np.ndarray, P_I: np.ndarray):
    """Project inertial points ``P_I`` (N×3) into the image.

    Returns ``(uv, z)``: pixel coordinates (N×2) and depths z_i along the optical axis
    (N,), so callers can tell points behind the camera (z ≤ 0) from visible ones.
    """
    m = (np.atleast_2d(P_I) - x_IC_I) @ R_I_C  # rows: m_i^C = R_C_I (P − x)
    z = m[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack((K.fx * m[:, 0] / z + K.cx, K.fy * m[:, 1] / z + K.cy))
    return uv, z
