"""Ground markers for trajectory tracking (seed Appendix I): R̄ and x̄/d* of (77)-(82)
from the ArUco markers a frame shares with the reference image F*.

    m_i = x̄ + R̄ m_i*,   p_i ~ A (R̄ + x̄ n*ᵀ / d*) A*⁻¹ p_i*                    (77), (82)

Correspondence is by marker id (four corners each), so it is unique at any yaw.  Markers
seen smaller than ``min_side_px`` are left out: ArUco's corner refinement is off by up to
~1 px on markers of a few pixels per module (docs/WORLD.md).  With more than two
markers the collineation is estimated robustly (MAGSAC++), so a misdetected marker is an
outlier, not an error.  The same applies to each image of a desired sequence, giving
R̄_d and x̄_d/d* of (79), (81) against the same reference.

The reference's plane normal n* comes from the markers' own square shape (each marker's
planar pose, averaged), so no map of the field is needed; d* (metric) is known only if
all markers share a given side, otherwise it comes from the scenario.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from .frames import check_exposure, decode_grey
from .homography import choose_solution, decompose, estimate_collineation, euclidean_homography
from .leader_pattern import refine_quad
from .reference import planar_pose, read_reference_image
from .result import Reason, VisionError, VisionResult

__all__ = ["MarkerDetector", "MarkerReference", "GroundVision", "marker_reference"]

_FRAME_FAULTS = (Reason.EMPTY, Reason.DECODE, Reason.TRUNCATED, Reason.SIZE, Reason.CHANNELS)


class MarkerDetector:
    def __init__(self, dictionary: str = "DICT_4X4_250", min_side_px: float = 30.0,
                 min_perimeter_rate: float = 0.03):
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.minMarkerPerimeterRate = min_perimeter_rate
        self.det = cv2.aruco.ArucoDetector(d, p)
        self.min_side = min_side_px

    def detect(self, img: np.ndarray) -> dict:
        """{id: 4×2 corners (px, ArUco order)} of markers at least ``min_side_px`` wide."""
        corners, ids, _ = self.det.detectMarkers(img)
        out = {}
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel()):
            c = c.reshape(4, 2).astype(np.float64)
            side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
            if side < self.min_side:
                continue
            # ArUco's SUBPIX refinement was off by 0.66 px on 21 px markers (its window
            # reaches the inner bits); fit the black border's four edges instead.
            try:
                c, _ = refine_quad(img, c, dark_inside=True)
            except VisionError:
                pass
            out[int(i)] = c
        return out


class MarkerReference:
    def __init__(self, A, size, markers: dict, n_star, d_star, source=""):
        self.A = np.asarray(A, float)
        self.size = size
        self.markers = markers  # id → 4×2 p_i* (px)
        self.n_star = n_star
        self.d_star = d_star  # metres if one marker side was given, else None (unknown)
        self.source = source


def marker_reference(img: np.ndarray, A, dictionary="DICT_4X4_250", marker_side_m=None,
                     min_markers: int = 4, source="") -> MarkerReference:
    """Validate a reference image of the ground field and extract its markers and n*."""
    if img is None or img.ndim != 2:
        raise VisionError(Reason.NOT_IMAGE, "expected a grey image")
    det = MarkerDetector(dictionary, min_side_px=12.0, min_perimeter_rate=0.004)
    ms = det.detect(img)
    if len(ms) < min_markers:
        raise VisionError(Reason.WRONG_THING, f"{len(ms)} markers found, at least "
                                              f"{min_markers} needed")
    side = 1.0 if marker_side_m is None else float(marker_side_m)
    sq = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * side  # ArUco order
    normals, dists, weights = [], [], []
    for c in ms.values():
        R, t = planar_pose(sq, c, A)
        n = R[:, 2] if float(R[:, 2] @ t) > 0 else -R[:, 2]
        w = float(np.linalg.norm(c[0] - c[2]))  # larger markers fit better
        normals.append(n * w)
        dists.append(float(n @ t))
        weights.append(w)
    n = np.sum(normals, axis=0)
    n /= np.linalg.norm(n)
    # d* is metric only when every marker has the given side; otherwise unknown (None):
    # x̄/d* needs no d*, and the estimator takes d* from the scenario.
    d = float(np.average(dists, weights=weights)) if marker_side_m is not None else None
    return MarkerReference(A, (img.shape[1], img.shape[0]), ms, n, d, source)


def load_marker_reference(image_path, intrinsics_path, **kw) -> MarkerReference:
    """A survey reference image file with its intrinsics, validated."""
    img, A, dist = read_reference_image(image_path, intrinsics_path)
    return marker_reference(img, A, source=str(image_path), **kw)


class GroundVision:
    """Per-frame R̄, x̄/d* against a marker reference; never raises."""

    def __init__(self, reference: MarkerReference, dictionary="DICT_4X4_250",
                 min_side_px: float = 30.0, min_markers: int = 1, max_rms_px: float = 2.0):
        self.ref = reference
        self.det = MarkerDetector(dictionary, min_side_px)
        self.min_markers = min_markers
        self.max_rms = max_rms_px

    def process(self, data: bytes, meta=None) -> VisionResult:
        from .pipeline import _meta_get

        t0 = time.perf_counter()
        try:
            img = decode_grey(data, _meta_get(meta, "width"), _meta_get(meta, "height"),
                              _meta_get(meta, "channels"))
            A = self.ref.A if _meta_get(meta, "fx") is None else np.array(
                [[_meta_get(meta, "fx"), 0, _meta_get(meta, "cx")],
                 [0, _meta_get(meta, "fy"), _meta_get(meta, "cy")], [0, 0, 1.0]])
            r = self.process_image(img, A)
        except VisionError as e:
            r = VisionResult.lost(e.reason, e.detail)
        except Exception as e:  # never raises
            r = VisionResult.lost(Reason.INTERNAL, f"{type(e).__name__}: {e}")
        r.t_exposure_s = float(_meta_get(meta, "t_exposure_s", 0.0))
        r.seq = int(_meta_get(meta, "seq", -1))
        r.timing_ms = {"total": (time.perf_counter() - t0) * 1e3}
        return r

    def process_image(self, img: np.ndarray, A: np.ndarray) -> VisionResult:
        check_exposure(img)
        found = self.det.detect(img)
        shared = sorted(set(found) & set(self.ref.markers))
        if len(shared) < self.min_markers:
            raise VisionError(Reason.TOO_FEW_MARKERS, f"{len(shared)} shared with the reference "
                              f"({len(found)} seen)")
        p_ref = np.vstack([self.ref.markers[i] for i in shared])
        p_cur = np.vstack([found[i] for i in shared])
        G, inl, rms, cond = estimate_collineation(p_ref, p_cur, robust=len(shared) > 2,
                                                  max_rms_px=self.max_rms)
        m_ref = np.linalg.solve(self.ref.A, np.column_stack((p_ref, np.ones(len(p_ref)))).T).T
        m_cur = np.linalg.solve(A, np.column_stack((p_cur, np.ones(len(p_cur)))).T).T
        H = euclidean_homography(G, A, self.ref.A, m_ref[inl])
        sols = decompose(H, m_ref[inl], m_cur[inl])
        R, xh, n = choose_solution(sols, self.ref.n_star, H)
        return VisionResult(True, R_bar=R, xbar_h=xh, n_star=n, features_used=int(inl.sum()),
                            reproj_rms_px=rms, condition=cond, path="detect", points=p_cur[inl])
