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

Finding the markers: a full ArUco detection of the whole image (:class:`MarkerDetector`)
on the first frame and whenever tracking fails; in between, :class:`GroundVision` tracks
them (:mod:`.marker_track`): the last frame's corners followed by LK predict G (19), every
reference marker is searched only where G puts it, measured by the same edge fit, and
kept only if its bits read as its id.  Both give the same R̄, x̄/d* to the frame's noise
(tests/test_ground_vision.py; bench/ground_vision.py measures time and accuracy).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from .frames import check_exposure, decode_grey
from .homography import choose_solution, decompose, estimate_collineation, euclidean_homography
from .leader_pattern import _NEXT, refine_quads
from .marker_track import (half_size, marker_codes, predict_collineation, project_quads,
                           quads_in_view, verify_codes)
from .reference import planar_pose, read_reference_image
from .result import Reason, VisionError, VisionResult

__all__ = ["MarkerDetector", "MarkerReference", "GroundVision", "marker_reference"]

_FRAME_FAULTS = (Reason.EMPTY, Reason.DECODE, Reason.TRUNCATED, Reason.SIZE, Reason.CHANNELS)


class MarkerDetector:
    """Full ArUco detection of the whole image, corners refined by the markers' edges."""

    def __init__(self, dictionary: str = "DICT_4X4_250", min_side_px: float = 30.0,
                 min_perimeter_rate: float = 0.03):
        self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.minMarkerPerimeterRate = min_perimeter_rate
        self.det = cv2.aruco.ArucoDetector(self.dictionary, p)
        self.min_side = min_side_px

    def detect(self, img: np.ndarray) -> dict:
        """{id: 4×2 corners (px, u right / v down, ArUco order)} of markers at least
        ``min_side_px`` wide."""
        corners, ids, _ = self.det.detectMarkers(img)
        if ids is None:
            return {}
        c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
        side = np.mean(np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2), axis=1)
        keep = side >= self.min_side
        c, ids = c[keep], ids.ravel()[keep]
        # ArUco's SUBPIX refinement was off by 0.66 px on 21 px markers (its window
        # reaches the inner bits); fit the black border's four edges instead (a marker
        # whose edges cannot be fitted keeps ArUco's corners).
        refined, _rms, _why = refine_quads(img, c, dark_inside=True)
        return {int(i): q for i, q in zip(ids, refined)}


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
    """Per-frame R̄, x̄/d* against a marker reference; ``process`` never raises.

    Between full detections the markers are tracked (:mod:`.marker_track`): the last
    frame's corners followed by LK give the predicted collineation G⁻ (19), every
    reference marker it puts wholly in view is measured by its edges where predicted and
    kept if its bits read as its id.  A full detection runs instead on the first frame,
    after any refusal, every ``redetect_every`` frames (0: never while tracking holds),
    and whenever the tracked measurement is doubtful: fewer than ``min_markers``
    markers, less than ``min_verified`` of the predicted ones confirmed by their code, or
    the collineation's reprojection RMS above ``track_max_rms_px``.  ``track=False``:
    full detection in every frame (the path before tracking).  ``track_edge_samples``:
    edge points along each side of a tracked marker (16; a full detection's refinement
    keeps 24): with ~60 markers in view 16 suffice, 8 % less CPU a frame for the same
    accuracy against truth (bench/ground_vision.py, docs/TRACKING.md); 12 was 12 % less
    but its worst frames worse than a full detection's.  ``track_extrapolate`` (default
    off): once two frames in a row are measured, G⁻ is first their collineation carried
    on at constant image motion (:meth:`_extrapolated`, no LK, no pyramid); LK runs only
    when that prediction's measurement is doubtful (the same checks), then a full
    detection.  Off because one frame of the climb in bench/ground_vision.py passed the
    checks 33 mrad / 2 m wrong (docs/TRACKING.md, turn 11); off is the LK path as before.

    The result's ``path`` says which ran: "track" or "detect".  State is kept between
    calls: frames must come in flight order; :meth:`reset` forgets it (e.g. before a
    different sequence)."""

    def __init__(self, reference: MarkerReference, dictionary="DICT_4X4_250",
                 min_side_px: float = 30.0, min_markers: int = 1, max_rms_px: float = 2.0,
                 track: bool = True, redetect_every: int = 60, track_max_rms_px: float = 1.0,
                 min_verified: float = 0.6, track_search_px: float | None = 3.0,
                 track_edge_samples: int = 16, track_extrapolate: bool = False):
        self.ref = reference
        self.det = MarkerDetector(dictionary, min_side_px)
        self.min_side = min_side_px
        self.min_markers = min_markers
        self.max_rms = max_rms_px
        self.track = track
        self.redetect_every = redetect_every
        self.track_max_rms = track_max_rms_px
        self.min_verified = min_verified
        self.track_search = track_search_px
        self.track_samples = int(track_edge_samples)
        self.track_extrapolate = bool(track_extrapolate)
        self._ids = np.array(sorted(reference.markers), dtype=int)
        self._ref_quads = np.array([reference.markers[i] for i in self._ids]).reshape(-1, 4, 2)
        self._codes = marker_codes(self.det.dictionary, self._ids)
        self._m_ref = np.linalg.solve(
            reference.A, np.column_stack((self._ref_quads.reshape(-1, 2),
                                          np.ones(4 * len(self._ids)))).T).T.reshape(-1, 4, 3)
        self.reset()

    def cache_key(self) -> bytes:
        """What this vision's measurements depend on besides the frames and the code
        (vision/sequence.py's measurement cache): its class, parameters and F*."""
        import hashlib

        r = self.ref
        h = hashlib.blake2b(digest_size=16)
        h.update(repr((type(self).__module__, type(self).__qualname__, self.min_side,
                       self.min_markers, self.max_rms, self.track, self.redetect_every,
                       self.track_max_rms, self.min_verified, self.track_search,
                       self.track_samples, self.track_extrapolate,
                       tuple(r.size) if r.size is not None else None, r.d_star)).encode())
        for a in (self.det.dictionary.bytesList, self._ids, self._ref_quads, r.A, r.n_star):
            h.update(np.ascontiguousarray(np.asarray(a, dtype=float)).tobytes())
        return h.digest()

    def reset(self):
        """Forget the last frame: the next one is searched by a full detection."""
        self._prev_img = None  # last grey image (LK's first frame, at half resolution)
        self._prev_pts = None  # its inlier corners, M×2 px
        self._prev_ref = None  # their reference corners p_i*, M×2 px in F*
        self._G = []  # G of (19) of the last two frames measured in a row, oldest first
        self._since_detect = 0

    def process(self, data: bytes, meta=None) -> VisionResult:
        from .pipeline import _meta_get

        t0 = time.perf_counter()
        timing = {}
        try:
            img = decode_grey(data, _meta_get(meta, "width"), _meta_get(meta, "height"),
                              _meta_get(meta, "channels"))
            timing["decode"] = (time.perf_counter() - t0) * 1e3
            A = self.ref.A if _meta_get(meta, "fx") is None else np.array(
                [[_meta_get(meta, "fx"), 0, _meta_get(meta, "cx")],
                 [0, _meta_get(meta, "fy"), _meta_get(meta, "cy")], [0, 0, 1.0]])
            r = self.process_image(img, A, timing)
        except VisionError as e:
            r = VisionResult.lost(e.reason, e.detail)
        except Exception as e:  # never raises
            self.reset()
            r = VisionResult.lost(Reason.INTERNAL, f"{type(e).__name__}: {e}")
        r.t_exposure_s = float(_meta_get(meta, "t_exposure_s", 0.0))
        r.seq = int(_meta_get(meta, "seq", -1))
        timing["total"] = (time.perf_counter() - t0) * 1e3
        r.timing_ms = timing
        return r

    def process_image(self, img: np.ndarray, A: np.ndarray, timing=None) -> VisionResult:
        """R̄, x̄/d* of a grey image (intrinsics ``A``), tracked from the last frame when
        possible.  Raises VisionError (and forgets the last frame) when neither tracking
        nor a full detection gives a measurement; a blank or saturated image is refused
        before anything else and leaves the tracking state alone."""
        timing = {} if timing is None else timing
        check_exposure(img)
        if self.track and self._prev_img is not None and img.shape == self._prev_img.shape \
                and (self.redetect_every <= 0 or self._since_detect < self.redetect_every):
            r = None
            if self.track_extrapolate and len(self._G) == 2:
                try:
                    r = self._tracked(img, self._extrapolated(), A, timing)
                except VisionError:
                    pass  # doubtful: the markers followed by LK decide
            if r is None:
                try:
                    G = predict_collineation(half_size(self._prev_img), half_size(img),
                                             self._prev_pts, self._prev_ref)
                    r = self._tracked(img, G, A, timing)
                except VisionError:
                    pass  # doubtful or lost: a full detection decides
            if r is not None:
                self._since_detect += 1
                return r
        t = time.perf_counter()
        try:
            found = self.det.detect(img)
            timing["features"] = (time.perf_counter() - t) * 1e3
            ids = np.array(sorted(set(found) & set(self.ref.markers)), dtype=int)
            if len(ids) < self.min_markers:
                raise VisionError(Reason.TOO_FEW_MARKERS, f"{len(ids)} shared with the "
                                  f"reference ({len(found)} seen)")
            quads = np.array([found[i] for i in ids]).reshape(-1, 4, 2)
            r = self._measure(img, A, ids, quads, "detect", timing)
        except VisionError:
            self.reset()
            raise
        self._G = []  # a new start: no motion to extrapolate yet
        self._keep()
        self._since_detect = 0
        return r

    def _extrapolated(self) -> np.ndarray:
        """The predicted G⁻ of (19) from the last two measured frames, at constant image
        motion: the collineation from frame k−2 to k−1, G_{k−1} G_{k−2}⁻¹, applied once
        more, G⁻ = G_{k−1} G_{k−2}⁻¹ G_{k−1} (scaled to G_{k−1}'s norm; the sign is
        G_{k−1}'s, whose w is positive in front of the camera)."""
        G2, G1 = self._G
        G = G1 @ np.linalg.solve(G2, G1)
        G *= np.linalg.norm(G1) / np.linalg.norm(G)
        if float(np.median(self._prev_ref @ G[2, :2] + G[2, 2])) < 0:
            G = -G  # w > 0 in front of the camera, as predict_collineation's
        return G

    def _tracked(self, img, G, A, timing) -> VisionResult:
        """The tracked path (module docstring of :mod:`.marker_track`, steps 1-4) from
        the predicted collineation ``G`` (LK's, or :meth:`_extrapolated`)."""
        t = time.perf_counter()
        quads, w = project_quads(G, self._ref_quads)
        cand = np.flatnonzero(quads_in_view(quads, w, (img.shape[1], img.shape[0]),
                                            0.9 * self.min_side))
        refined, _rms, why = refine_quads(img, quads[cand], dark_inside=True,
                                          n_samples=self.track_samples,
                                          half_px=self.track_search, dither=True)
        ok = np.array([y is None for y in why], bool)
        side = np.mean(np.linalg.norm(refined - refined[:, _NEXT], axis=2), axis=1) \
            if len(cand) else np.zeros(0)
        ok &= side >= self.min_side
        ok[ok] = verify_codes(img, refined[ok], self._codes[cand[ok]])
        n_ok = int(ok.sum())
        timing["features"] = (time.perf_counter() - t) * 1e3
        n_pred = int(np.sum(side >= self.min_side))
        if n_ok < max(self.min_markers, 1) or n_ok < self.min_verified * n_pred:
            raise VisionError(Reason.TOO_FEW_MARKERS, f"{n_ok} of {n_pred} predicted markers "
                              "confirmed")
        r = self._measure(img, A, self._ids[cand[ok]], refined[ok], "track", timing,
                          ref_index=cand[ok])
        if not r.reproj_rms_px <= self.track_max_rms:
            raise VisionError(Reason.REPROJECTION, f"tracked: {r.reproj_rms_px:.2f} px RMS")
        self._keep()
        return r

    def _keep(self):
        """The accepted measurement's image, inlier corners (with their p_i*) and G: what
        the next frame is tracked from (nothing when not tracking)."""
        if self.track:
            img, pts, ref, G = self._measured
            self._prev_img, self._prev_pts, self._prev_ref = img, pts, ref
            self._G = (self._G + [G])[-2:]

    def _measure(self, img, A, ids, quads, path, timing, ref_index=None) -> VisionResult:
        """R̄, x̄/d*, n* from the markers ``ids`` seen at ``quads`` (N×4×2 px): G of (19)
        against their reference corners, H = A⁻¹ G A* of (17), its decomposition (82);
        the state the next frame would be tracked from is :meth:`_keep`'s to take."""
        t = time.perf_counter()
        if ref_index is None:
            ref_index = np.searchsorted(self._ids, ids)
        p_ref = self._ref_quads[ref_index].reshape(-1, 2)
        p_cur = quads.reshape(-1, 2)
        G, inl, rms, cond = estimate_collineation(p_ref, p_cur, robust=len(ids) > 2,
                                                  max_rms_px=self.max_rms)
        m_ref = self._m_ref[ref_index].reshape(-1, 3)
        m_cur = np.linalg.solve(A, np.column_stack((p_cur, np.ones(len(p_cur)))).T).T
        H = euclidean_homography(G, A, self.ref.A, m_ref[inl])  # (17)
        sols = decompose(H, m_ref[inl], m_cur[inl])  # (82)
        R, xh, n = choose_solution(sols, self.ref.n_star, H)
        timing["geometry"] = (time.perf_counter() - t) * 1e3
        self._measured = (img, p_cur[inl], p_ref[inl], G)  # kept by _keep once accepted
        return VisionResult(True, R_bar=R, xbar_h=xh, n_star=n, features_used=int(inl.sum()),
                            reproj_rms_px=rms, condition=cond, path=path, points=p_cur[inl])
