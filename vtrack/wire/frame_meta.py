"""Camera frame metadata, the record that travels with every JPEG (zenoh attachment):
sim time of exposure, sequence number, intrinsics A and the pan/tilt angles at exposure."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

from vtrack.geometry.camera import Intrinsics

__all__ = ["FrameMeta"]


@dataclass(frozen=True)
class FrameMeta:
    seq: int  # 0, 1, 2, ... per camera
    t_exposure_s: float  # sim time at which the image was exposed
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    pan_rad: float  # θ_p at exposure
    tilt_rad: float  # θ_t at exposure
    encoding: str = "jpeg"
    channels: int = 1  # 1 = mono8, 3 = bgr8
    jpeg_quality: int = 90

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()

    @classmethod
    def from_json(cls, data: bytes | str) -> "FrameMeta":
        try:
            d = json.loads(data)
        except RecursionError:  # "[[[[..." nested deeper than the parser's stack
            raise ValueError("frame metadata: JSON nested too deeply") from None
        if not isinstance(d, dict):
            raise ValueError(f"frame metadata: a JSON {type(d).__name__}, not an object")
        try:
            m = cls(**d)
        except TypeError as e:  # a key missing or unknown
            raise ValueError(f"frame metadata: {e}") from None
        m.check()
        return m

    def check(self) -> None:
        """ValueError unless every field has its type and a finite value, the exposure
        time is a sim time a log can store (0 ≤ t < 9.2e9 s: MCAP's uint64 ns) and the
        image has a size: a stranger's sample must not reach the recorder or the vision
        with ``t_exposure_s`` 2**63 or a string for ``fx``."""
        for name in ("seq", "width", "height", "channels", "jpeg_quality"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"frame metadata: {name} must be an integer, got {v!r:.40}")
        for name in ("t_exposure_s", "fx", "fy", "cx", "cy", "pan_rad", "tilt_rad"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"frame metadata: {name} must be a finite number, got "
                                 f"{v!r:.40}")
        if not 0.0 <= self.t_exposure_s < 9.2e9:
            raise ValueError(f"frame metadata: t_exposure_s {self.t_exposure_s!r} s out of range")
        if self.width < 1 or self.height < 1 or not isinstance(self.encoding, str):
            raise ValueError("frame metadata: width and height must be positive, encoding "
                             "a string")
