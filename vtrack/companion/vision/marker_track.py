"""Tracking ground markers between frames instead of detecting them in every frame.

ArUco's detection searches the whole image (thresholds at several window sizes, every
contour, every candidate's bits): 20-27 ms for the ~60 markers of a track-circle view
(bench/ground_vision.py).  Between consecutive frames of a continuous flight the markers barely move,
and the reference F* already holds every marker's corners p_i*, so the search can be
restricted to where each marker is predicted:

1. **Motion** (:func:`predict_collineation`): the previous frame's marker corners are
   followed into this frame by pyramidal Lucas-Kanade; the collineation they give with
   their reference corners is the predicted G⁻ of (19),

       p_i ~ G⁻ p_i*                                                                 (19)

   (LK gives the motion only: the corners used below are measured afresh).
   ``GroundVision(track_extrapolate=True)`` (off by default) first tries the cheaper
   prediction of the last two measured frames at constant image motion,
   G⁻ = G_{k−1} G_{k−2}⁻¹ G_{k−1}, and runs LK only when that one's measurement is
   doubtful (markers/GroundVision._extrapolated).
2. **Prediction** (:func:`project_quads`, :func:`quads_in_view`): G⁻ maps every
   reference marker into this frame, so markers entering the view are found as well
   as those already tracked; only those wholly inside the image and at least
   ``min_side_px`` wide are searched.
3. **Measurement**: each predicted quad's four edges are located by the same sub-pixel
   edge fit as after a full detection (``leader_pattern.refine_quads``); that fit only
   needs its starting quad within a couple of pixels, so the corners equal a full
   detection's to a small fraction of a pixel.
4. **Identity** (:func:`verify_codes`): the marker's bits are read at the centres of its
   modules from the measured corners and compared with its id's code, so a wrong
   prediction is refused rather than measured.

All coordinates are image pixels, u right, v down; quads are N×4×2 in ArUco corner order
(top-left, top-right, bottom-right, bottom-left of the marker as printed), which is
positive orientation seen from above.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from .leader_pattern import _NEXT
from .result import Reason, VisionError

__all__ = ["marker_codes", "project_quads", "quads_in_view", "predict_collineation",
           "read_codes", "verify_codes", "half_size", "LK_PARAMS"]

LK_PARAMS = dict(winSize=(15, 15), maxLevel=2,  # at half resolution: ≈50 px of motion
                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03))


def marker_codes(dictionary, ids) -> np.ndarray:
    """Expected bits of each marker id (N×n×n bool, True = white module), row by row as
    printed, from ``cv2.aruco`` (``dictionary`` an ``aruco.Dictionary``)."""
    n = dictionary.markerSize
    out = np.zeros((len(ids), n, n), bool)
    for k, i in enumerate(ids):
        img = cv2.aruco.generateImageMarker(dictionary, int(i), n + 2, borderBits=1)
        out[k] = img[1:-1, 1:-1] > 127
    return out


def project_quads(G: np.ndarray, quads_ref: np.ndarray):
    """Reference quads (N×4×2, px in F*) through the collineation G (19): (quads N×4×2 px
    in this image, w N×4 the homogeneous scale, positive in front of the camera when G
    is signed so that tracked points have w > 0)."""
    q = quads_ref.reshape(-1, 2) @ G[:, :2].T + G[:, 2]
    w = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = q[:, :2] / w[:, None]
    return uv.reshape(-1, 4, 2), w.reshape(-1, 4)


def quads_in_view(quads: np.ndarray, w: np.ndarray, size, min_side_px: float,
                  margin_px: float = 4.0) -> np.ndarray:
    """Mask of predicted quads worth searching: in front (w > 0), every corner at least
    ``margin_px`` inside the image (``size`` = (width, height)), positive orientation
    (shoelace area > 0, u right / v down) and mean side ≥ ``min_side_px``."""
    W, H = size
    ok = np.all(w > 0, axis=1) & np.all(np.isfinite(quads), axis=(1, 2))
    qs = np.where(ok[:, None, None], quads, 0.0)
    ok &= np.all((qs[..., 0] >= margin_px) & (qs[..., 0] <= W - 1 - margin_px) &
                 (qs[..., 1] >= margin_px) & (qs[..., 1] <= H - 1 - margin_px), axis=1)
    x, y = qs[..., 0], qs[..., 1]
    nxt = qs[:, _NEXT]  # np.roll(qs, -1, axis=1): each corner's next, without np.roll's Python
    area = 0.5 * np.sum(x * nxt[..., 1] - y * nxt[..., 0], axis=1)
    side = np.mean(np.linalg.norm(qs - nxt, axis=2), axis=1)
    return ok & (area > 0) & (side >= min_side_px)


def half_size(img: np.ndarray) -> np.ndarray:
    """The image at half resolution (one Gaussian pyramid level): pixel (u, v) here is
    pixel (2u, 2v) of the full-resolution image."""
    return cv2.pyrDown(img)


def predict_collineation(prev_small, small, prev_pts: np.ndarray, ref_pts: np.ndarray,
                         max_points: int = 24, ransac_px: float = 3.0):
    """G⁻ of (19) for this frame: the previous frame's corners ``prev_pts`` (M×2 px)
    followed by pyramidal LK into this frame, against their reference corners
    ``ref_pts`` (M×2 px in F*), by RANSAC.  LK runs on the half-resolution images
    (:func:`half_size`; u_half = u / 2): a quarter of the pixels, and G⁻ needs to be
    good to a pixel or two only, the corners themselves being measured afterwards at
    full resolution.  At most ``max_points`` evenly spaced corners are followed (LK's
    cost is per point).  Raises VisionError when the motion cannot be followed."""
    m = len(prev_pts)
    if m > max_points:
        sel = np.linspace(0, m - 1, max_points).round().astype(int)
        prev_pts, ref_pts = prev_pts[sel], ref_pts[sel]
    p0 = (0.5 * prev_pts).astype(np.float32).reshape(-1, 1, 2)
    p1, st, _err = cv2.calcOpticalFlowPyrLK(prev_small, small, p0, None, **LK_PARAMS)
    good = st.ravel() == 1
    if good.sum() < 8:
        raise VisionError(Reason.TOO_FEW_MARKERS, f"{int(good.sum())} corners followed")
    G, mask = cv2.findHomography(ref_pts[good].astype(np.float64).reshape(-1, 1, 2),
                                 2.0 * p1[good].astype(np.float64).reshape(-1, 1, 2),
                                 cv2.RANSAC, ransac_px)
    if G is None or mask is None or int(mask.sum()) < 8 or not np.all(np.isfinite(G)):
        raise VisionError(Reason.HOMOGRAPHY, "the followed corners fit no collineation")
    src = ref_pts[good][mask.ravel().astype(bool)]
    if float(np.median(src @ G[2, :2] + G[2, 2])) < 0:
        G = -G  # sign: w > 0 in front of the camera
    return G


# Module centres of an n×n-bit marker with its black border and white quiet zone, in
# marker units (0..1 across the black square, corner 0 at (0, 0), u along its top edge):
@lru_cache(maxsize=4)
def _grid(n: int):
    m = n + 2  # modules across the black square
    c = (np.arange(m) + 0.5) / m
    uu, vv = np.meshgrid(c, c)  # row-major: vv is the row
    inner = np.zeros((m, m), bool)
    inner[1:-1, 1:-1] = True
    bits = np.column_stack((uu[inner], vv[inner]))  # n² bit cells, row by row
    border = np.column_stack((uu[~inner], vv[~inner]))  # black ring
    q = -0.5 / m
    e = np.linspace(c[0], c[-1], m)
    quiet = np.vstack([np.column_stack((e, np.full(m, q))), np.column_stack((e, np.full(m, 1 - q))),
                       np.column_stack((np.full(m, q), e)), np.column_stack((np.full(m, 1 - q), e))])
    return bits, border, quiet


def read_codes(img: np.ndarray, quads: np.ndarray, n: int):
    """Bits of each quad's marker (N×n×n bool, True = white) sampled at the module
    centres, with each marker's contrast (N,) in grey levels (median of its white quiet
    zone minus median of its black border).  Module centres are interpolated bilinearly
    between the four corners; the projective distortion across one marker is far below a
    module."""
    bits_uv, border_uv, quiet_uv = _grid(n)
    uv = np.vstack((bits_uv, border_uv, quiet_uv))  # P×2
    s, t = uv[:, 0], uv[:, 1]
    wts = np.column_stack(((1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t))  # P×4
    pts = np.einsum("pk,nkd->npd", wts, quads)  # N×P×2
    val = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    nb, nr = len(bits_uv), len(border_uv)
    black = np.median(val[:, nb:nb + nr], axis=1)
    white = np.median(val[:, nb + nr:], axis=1)
    thr = 0.5 * (black + white)
    return (val[:, :nb] > thr[:, None]).reshape(-1, n, n), white - black


def verify_codes(img: np.ndarray, quads: np.ndarray, codes: np.ndarray, max_errors: int = 1,
                 min_contrast: float = 20.0) -> np.ndarray:
    """Mask of quads whose marker reads as its expected code (``codes`` N×n×n) with at
    most ``max_errors`` wrong bits and at least ``min_contrast`` grey levels between its
    quiet zone and its border."""
    if len(quads) == 0:
        return np.zeros(0, bool)
    bits, contrast = read_codes(img, quads, codes.shape[1])
    wrong = np.sum(bits != codes, axis=(1, 2))
    return (wrong <= max_errors) & (contrast >= min_contrast)
