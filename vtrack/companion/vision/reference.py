"""The reference image F*: load, validate, and extract p_i*, n*, d* from it.

Intrinsics use OpenCV's calibration file layout (``cv::FileStorage``, YAML or JSON):
``camera_matrix`` (3×3), optional ``distortion_coefficients``, ``image_width``,
``image_height`` — what ``opencv_interactive-calibration`` and the calibration samples
write.  Reference points are undistorted with those coefficients.

The leader reference must show the whole pattern: all eight features, the cue, and a
shape consistent with the pattern's model (two concentric squares with the given side
ratio) — otherwise it is refused with a reason.  n* and d* of (16) follow from the
pattern's model by a planar pose fit (:func:`planar_pose`): n* is the plane's normal in
C*, d* its distance (metres when the model's size is known).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from vtrack.geometry.so3 import project_to_SO3

from .homography import spread
from .leader_pattern import detect_pattern
from .result import Reason, VisionError

__all__ = ["Reference", "load_intrinsics", "save_intrinsics", "leader_reference",
           "load_leader_reference", "read_reference_image", "pattern_model", "planar_pose"]


def pattern_model(outer: float = 4.0, inner: float = 2.0) -> np.ndarray:
    """The eight features in the leader frame L (m), feature order (z = 0)."""
    sq = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
    return np.column_stack((np.vstack((sq * outer / 2, sq * inner / 2)), np.zeros(8)))


@dataclass
class Reference:
    A: np.ndarray  # intrinsics of the reference image (3×3)
    size: tuple  # (width, height)
    points: np.ndarray  # p_i*, N×2 px (undistorted), feature order
    n_star: np.ndarray  # plane normal in C*
    d_star: float  # plane distance from C* (m if the model's scale is metric)
    R_Ls_Cs: np.ndarray  # R_{L*}^{C*}: pattern → reference camera
    x_CLs: np.ndarray  # x_{CL*}^{C*}: pattern origin in the reference camera (m)
    source: str = ""

    @property
    def m_n(self) -> np.ndarray:
        """Normalised reference points A*⁻¹ p_i* (N×3)."""
        return (np.linalg.solve(self.A, np.column_stack((self.points, np.ones(len(self.points)))).T)).T


def load_intrinsics(path):
    """(A, dist, (width, height)) from an OpenCV calibration file (YAML or JSON)."""
    if not os.path.isfile(path):
        raise VisionError(Reason.FILE, str(path))
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise VisionError(Reason.INTRINSICS, f"{path}: not an OpenCV FileStorage file "
                          f"({str(e).splitlines()[-1][:80]})") from None
    try:
        if not fs.isOpened():
            raise VisionError(Reason.INTRINSICS, f"{path}: cannot be read")
        A = fs.getNode("camera_matrix").mat()
        if A is None or A.shape != (3, 3) or not np.all(np.isfinite(A)):
            raise VisionError(Reason.INTRINSICS, f"{path}: no 3×3 camera_matrix")
        if A[0, 0] <= 0 or A[1, 1] <= 0 or A[2, 2] != 1 or A[1, 0] or A[2, 0] or A[2, 1]:
            raise VisionError(Reason.INTRINSICS, f"{path}: camera_matrix is not an upper "
                              "triangular intrinsic matrix")
        dn = fs.getNode("distortion_coefficients")
        dist = None if dn.empty() else dn.mat()
        w, h = int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())
        if w <= 0 or h <= 0:
            raise VisionError(Reason.INTRINSICS, f"{path}: image_width/image_height missing")
        return A.astype(np.float64), dist, (w, h)
    finally:
        fs.release()


def save_intrinsics(path, A, size, dist=None):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", int(size[0]))
    fs.write("image_height", int(size[1]))
    fs.write("camera_matrix", np.asarray(A, dtype=np.float64))
    fs.write("distortion_coefficients",
             np.zeros((1, 5)) if dist is None else np.asarray(dist, dtype=np.float64))
    fs.release()


def planar_pose(XY: np.ndarray, pts: np.ndarray, A: np.ndarray):
    """Pose (R, t) of the plane z = 0 carrying points ``XY`` seen at pixels ``pts``, from
    their homography (Zhang's closed form: A⁻¹G = λ[r1 r2 t]).  Unlike SOLVEPNP_IPPE it
    has no singularity for a square seen exactly face-on."""
    G, _ = cv2.findHomography(XY.astype(np.float64), pts.astype(np.float64), 0)
    if G is None:
        raise VisionError(Reason.WRONG_THING, "no plane fits the features")
    M = np.linalg.solve(A, G)
    lam = 2.0 / (np.linalg.norm(M[:, 0]) + np.linalg.norm(M[:, 1]))
    if M[2, 2] * lam < 0:
        lam = -lam  # the plane is in front of the camera
    r1, r2, t = lam * M[:, 0], lam * M[:, 1], lam * M[:, 2]
    R = project_to_SO3(np.column_stack((r1, r2, np.cross(r1, r2))))
    return R, t


def leader_reference(img: np.ndarray, A: np.ndarray, dist=None, outer: float = 4.0,
                     inner: float = 2.0, source: str = "") -> Reference:
    """Validate a grey reference image of the leader's pattern and extract p*, n*, d*."""
    if img is None or img.ndim != 2:
        raise VisionError(Reason.NOT_IMAGE, "expected a grey image")
    try:
        det = detect_pattern(img, inner_ratio=inner / outer)
    except VisionError as e:
        raise VisionError(Reason.WRONG_THING, f"{e.reason}: {e.detail}".rstrip(": ")) from None
    pts = det.points
    if dist is not None and np.any(np.asarray(dist) != 0):
        pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), A, dist, P=A).reshape(-1, 2)
    model = pattern_model(outer, inner)
    if spread(pts) < 0.2:
        raise VisionError(Reason.WRONG_THING, "the pattern is seen nearly edge-on")
    R, t = planar_pose(model[:, :2], pts, A)
    proj = (A @ (model @ R.T + t).T).T
    proj = proj[:, :2] / proj[:, 2:]
    rms = float(np.sqrt(np.mean(np.sum((proj - pts) ** 2, axis=1))))
    if not rms <= 1.5:
        raise VisionError(Reason.WRONG_THING, f"features do not match the pattern's shape "
                          f"({rms:.2f} px RMS)")
    n = R[:, 2].copy()  # the plane z_L = 0's normal in C*
    if float(n @ t) < 0:
        n = -n
    return Reference(np.asarray(A, float), (img.shape[1], img.shape[0]), pts, n,
                     float(n @ t), R, t, source)


def read_reference_image(image_path, intrinsics_path):
    """(grey image, A, dist) of a reference image file (PNG or JPEG) and its intrinsics,
    checked against each other.  Raises VisionError with the reason."""
    if not os.path.isfile(image_path):
        raise VisionError(Reason.FILE, str(image_path))
    A, dist, size = load_intrinsics(intrinsics_path)
    img = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise VisionError(Reason.NOT_IMAGE, f"{image_path}: not a readable PNG or JPEG")
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise VisionError(Reason.SIZE, f"{image_path} is {img.shape[1]}×{img.shape[0]}, its "
                          f"intrinsics say {size[0]}×{size[1]}")
    return img, A, dist


def load_leader_reference(image_path, intrinsics_path, outer: float = 4.0,
                          inner: float = 2.0) -> Reference:
    """A reference image (PNG or JPEG) with its intrinsics file, validated."""
    img, A, dist = read_reference_image(image_path, intrinsics_path)
    return leader_reference(img, A, dist, outer, inner, str(image_path))
