"""Per-frame vision for leader-following: JPEG → R̄, x̄/d*, n* or "vision lost".

    vis = LeaderVision(reference)
    r = vis.process(jpeg_bytes, frame_meta)      # never raises, never returns NaN

Tracking: the pattern is searched in a window around where it was last seen (the
"track" path); when that fails, the whole image (the "detect" path, which is also how
the pattern is re-acquired after a loss).  Labels are fixed by the cue each frame, or
carried by continuity from the last frame when the cue is hidden.
"""

from __future__ import annotations

import time

import numpy as np

from .frames import check_exposure, decode_grey
from .homography import choose_solution, decompose, estimate_collineation, euclidean_homography
from .leader_pattern import detect_pattern
from .reference import Reference
from .result import Reason, VisionError, VisionResult

__all__ = ["LeaderVision"]

_FRAME_FAULTS = (Reason.EMPTY, Reason.DECODE, Reason.TRUNCATED, Reason.SIZE, Reason.CHANNELS)


def _meta_get(meta, k, default=None):
    if meta is None:
        return default
    if isinstance(meta, dict):
        return meta.get(k, default)
    return getattr(meta, k, default)


class LeaderVision:
    def __init__(self, reference: Reference, inner_ratio: float = 0.5, track: bool = True,
                 margin: float = 0.35, max_rms_px: float = 1.5):
        self.ref = reference
        self.m_ref_n = reference.m_n
        self.inner_ratio = inner_ratio
        self.track = track
        self.margin = margin
        self.max_rms = max_rms_px
        self.prev_points = None
        self.prev_bbox = None
        self.prev_R = None

    def reset(self):
        self.prev_points = self.prev_bbox = self.prev_R = None

    def process(self, data: bytes, meta=None) -> VisionResult:
        t_exp = float(_meta_get(meta, "t_exposure_s", 0.0))
        seq = int(_meta_get(meta, "seq", -1))
        timing = {}
        t0 = time.perf_counter()
        try:
            img = decode_grey(data, _meta_get(meta, "width"), _meta_get(meta, "height"),
                              _meta_get(meta, "channels"))
            timing["decode"] = (time.perf_counter() - t0) * 1e3
            r = self.process_image(img, meta, timing)
        except VisionError as e:
            if e.reason not in _FRAME_FAULTS:  # a bad frame says nothing about the pattern
                self.reset()
            r = VisionResult.lost(e.reason, e.detail)
        except Exception as e:  # the pipeline never raises
            self.reset()
            r = VisionResult.lost(Reason.INTERNAL, f"{type(e).__name__}: {e}")
        r.t_exposure_s, r.seq = t_exp, seq
        timing["total"] = (time.perf_counter() - t0) * 1e3
        r.timing_ms = timing
        return r

    def _intrinsics(self, meta):
        fx = _meta_get(meta, "fx")
        if fx is None:
            return self.ref.A
        return np.array([[fx, 0, _meta_get(meta, "cx")], [0, _meta_get(meta, "fy"),
                         _meta_get(meta, "cy")], [0, 0, 1.0]])

    def process_image(self, img: np.ndarray, meta=None, timing=None) -> VisionResult:
        """The same, from a decoded grey image.  Raises VisionError."""
        timing = {} if timing is None else timing
        t = time.perf_counter()
        check_exposure(img)
        det, path = None, "detect"
        if self.track and self.prev_bbox is not None:
            x0, y0, x1, y1 = self.prev_bbox
            m = self.margin * max(x1 - x0, y1 - y0) + 12
            try:
                det = detect_pattern(img, (x0 - m, y0 - m, x1 + m, y1 + m), self.prev_points,
                                     self.inner_ratio)
                path = "track"
            except VisionError:
                det = None
        if det is None:
            det = detect_pattern(img, None, self.prev_points, self.inner_ratio)
        timing["features"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        A = self._intrinsics(meta)
        G, inl, rms, cond = estimate_collineation(self.ref.points, det.points,
                                                  max_rms_px=self.max_rms)
        m_cur_n = np.linalg.solve(A, np.column_stack((det.points, np.ones(8))).T).T
        H = euclidean_homography(G, A, self.ref.A, self.m_ref_n)
        sols = decompose(H, self.m_ref_n, m_cur_n)
        R, xh, n = choose_solution(sols, self.ref.n_star, H)
        timing["geometry"] = (time.perf_counter() - t) * 1e3
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(xh))):
            raise VisionError(Reason.DECOMPOSITION, "non-finite solution")
        self.prev_points, self.prev_bbox, self.prev_R = det.points, det.bbox, R
        return VisionResult(True, R_bar=R, xbar_h=xh, n_star=n, features_used=int(inl.sum()),
                            reproj_rms_px=rms, condition=cond, path=path, points=det.points)
