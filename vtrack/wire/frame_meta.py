"""Camera frame metadata, the record that travels with every JPEG (zenoh attachment):
sim time of exposure, sequence number, intrinsics A and the pan/tilt angles at exposure."""

from __future__ import annotations

import json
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
        return cls(**d)
