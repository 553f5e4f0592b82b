"""Pan-tilt camera unit (PTCU) actuator model, seed section 2.2 and Remark 2.

The seed ignores PTCU dynamics: the commanded rates θ̇_c = [θ̇_p, θ̇_t] are the angle
rates (Assumption 3).  Here they are additionally limited to ``rate_limit`` (rad/s) and
the angles to ``|θ_p| ≤ pan_limit < π/2`` (Assumption 4) and ``|θ_t| ≤ tilt_limit``.
A rate that would push an angle past its limit is cut to zero at the limit, so the
reported rate is always the true derivative of the angle.

Kinematics (8)-(10) live in :mod:`vtrack.geometry.pantilt`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtrack.geometry.pantilt import R_F_C, J_c

__all__ = ["GimbalParams", "GimbalState", "gimbal_step"]


@dataclass(frozen=True)
class GimbalParams:
    pan_limit: float = 1.45  # rad; Assumption 4 needs < π/2
    tilt_limit: float = 1.45  # rad
    rate_limit: float = 3.0  # rad/s, each axis

    def __post_init__(self):
        if not 0.0 < self.pan_limit < math.pi / 2:
            raise ValueError("pan_limit must be in (0, π/2) (seed Assumption 4)")


@dataclass
class GimbalState:
    pan: float = 0.0  # θ_p (rad)
    tilt: float = 0.0  # θ_t (rad)
    pan_rate: float = 0.0  # θ̇_p actually applied over the last step (rad/s)
    tilt_rate: float = 0.0  # θ̇_t (rad/s)

    @property
    def R_F_C(self) -> np.ndarray:
        """R_C^F, eq. (8)."""
        return R_F_C(self.pan, self.tilt)

    @property
    def J_c(self) -> np.ndarray:
        return J_c(self.pan)

    @property
    def omega_FC_F(self) -> np.ndarray:
        """ω_FC^F, eq. (9), for the rates applied over the last step."""
        return J_c(self.pan) @ np.array([self.pan_rate, self.tilt_rate])

    def omega_FC_F3(self) -> tuple:
        """:attr:`omega_FC_F` as 3 floats, the same bits (the vehicle's 250 Hz gimbal
        status; tests/test_float_paths.py): J_c = [[1, 0], [0, cos θ_p], [0, sin θ_p]]
        times [θ̇_p, θ̇_t] as OpenBLAS's product sums it, from a zero accumulator, the
        terms in order (a −0.0 comes out as NumPy gives it; one rounded product each)."""
        pr, tr = float(self.pan_rate), float(self.tilt_rate)
        cp, sp = math.cos(self.pan), math.sin(self.pan)
        z = 0.0 * pr
        return ((0.0 + 1.0 * pr) + 0.0 * tr, (0.0 + z) + cp * tr, (0.0 + z) + sp * tr)

    def copy(self) -> "GimbalState":
        return GimbalState(self.pan, self.tilt, self.pan_rate, self.tilt_rate)


def _limited(angle: float, rate: float, dt: float, limit: float, rate_limit: float):
    rate = max(-rate_limit, min(rate_limit, rate))
    new = angle + rate * dt
    if new > limit:
        new = limit
    elif new < -limit:
        new = -limit
    return new, (new - angle) / dt


def gimbal_step(s: GimbalState, pan_rate_cmd: float, tilt_rate_cmd: float, dt: float,
                p: GimbalParams) -> GimbalState:
    """Integrate commanded rates over ``dt`` (exact for rates held constant), with limits.

    Non-finite commands are treated as zero (hold): a NaN must never reach the state.
    """
    if not math.isfinite(pan_rate_cmd):
        pan_rate_cmd = 0.0
    if not math.isfinite(tilt_rate_cmd):
        tilt_rate_cmd = 0.0
    pan, pr = _limited(s.pan, pan_rate_cmd, dt, p.pan_limit, p.rate_limit)
    tilt, tr = _limited(s.tilt, tilt_rate_cmd, dt, p.tilt_limit, p.rate_limit)
    return GimbalState(pan, tilt, pr, tr)
