"""What the vision pipeline returns for every frame: a measurement or a reason.

Measured signals are the seed's Assumption 5 (sections 2.3, 3.1-3.2):
    R̄ = R_L^C (R_{L*}^C)ᵀ  (14)      x̄_h = x̄ / d*  (15), (30)      n*  (16)
from the Euclidean homography H = R̄ + x̄ n*ᵀ / d* of (17).  Nothing NaN ever leaves the
pipeline: a frame that does not give a trustworthy measurement gives ``ok = False`` and
one of the reasons below.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Reason", "VisionResult", "VisionError"]


class Reason:
    """Why a frame gave no measurement (stable strings, for logs and the ground station)."""

    EMPTY = "empty-frame"
    DECODE = "jpeg-decode-failed"
    TRUNCATED = "jpeg-truncated"
    SIZE = "wrong-image-size"
    CHANNELS = "wrong-channel-count"
    BLANK = "blank-image"
    SATURATED = "saturated-image"
    NOT_FOUND = "pattern-not-found"
    OUT_OF_VIEW = "pattern-partly-out-of-view"
    OCCLUDED = "features-occluded-or-merged"
    NO_CUE = "orientation-cue-not-found"
    TOO_SMALL = "pattern-too-small"
    COLLINEAR = "features-nearly-collinear"
    HOMOGRAPHY = "homography-failed"
    REPROJECTION = "reprojection-error-too-large"
    DECOMPOSITION = "decomposition-failed"
    TOO_FEW_MARKERS = "too-few-shared-markers"
    INTERNAL = "internal-error"
    # reference and intrinsics files
    FILE = "file-not-found"
    NOT_IMAGE = "not-an-image"
    INTRINSICS = "intrinsics-invalid"
    WRONG_THING = "reference-is-not-the-pattern"


class VisionError(Exception):
    """Raised inside the pipeline's steps; the pipeline turns it into a result."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass
class VisionResult:
    ok: bool
    reason: str | None = None  # set when not ok
    detail: str = ""
    t_exposure_s: float = 0.0
    seq: int = -1
    R_bar: np.ndarray | None = None  # R̄ (14)
    xbar_h: np.ndarray | None = None  # x̄ / d* (30)
    n_star: np.ndarray | None = None  # n* in C* (16)
    features_used: int = 0
    reproj_rms_px: float = float("inf")
    condition: float = float("inf")
    path: str = ""  # "track" (searched near the last pattern) or "detect" (whole image)
    points: np.ndarray | None = None  # the features used, current image (px)
    timing_ms: dict = field(default_factory=dict)

    @classmethod
    def lost(cls, reason: str, detail: str = "", **kw) -> "VisionResult":
        return cls(False, reason, detail, **kw)
