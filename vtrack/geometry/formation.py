"""The desired view of one follower in a formation: where its camera sits relative to the
leader and where it looks (pure geometry, no scenario).

A follower's desired pose (scenario ``follow.desired_offset_m = [dx, dy]`` and
``follow.desired_height_m = h``): the body at p = [dx, dy, −h] in the leader frame L (FRD
like I: x forward, y right, z down; metres from the plate centre), level and aligned with
the leader (R_L^F = I), the pan-tilt unit aimed at the plate centre.  With the PTCU of
(8) (``R_F_C = Rx(θ_p) Ry(θ_t)``), its optical axis in F is R_F_C e3 = [sin θ_t,
−sin θ_p cos θ_t, cos θ_p cos θ_t]; pointing it along −p/‖p‖ gives

    θ_p = atan2(dy, h),   θ_t = asin(−dx / ‖p‖),

and the desired relative pose of (14)-(15): R_{L*}^C = R_F_Cᵀ, x_{CL*}^C = R_F_Cᵀ (−p),
the plane distance d* = h (n* = R_{L*}^C e3 up to sign).  With dx = dy = 0 this is the
seed's desired pose: level, aligned, x_{CL*}^C = [0, 0, d*], R_{L*}^C = I.
"""

from __future__ import annotations

import math

import numpy as np

from .pantilt import R_F_C

__all__ = ["desired_view"]


def desired_view(offset_xy, height: float):
    """``(p_L, pan, tilt, x_CLs_C, R_Ls_C)`` of the docstring: the body's position in L
    (m), the gimbal angles (rad), the leader's desired position in C (m) and R_{L*}^C."""
    dx, dy = (float(v) for v in offset_xy)
    h = float(height)
    p = np.array([dx, dy, -h])
    pan = math.atan2(dy, h)
    tilt = math.asin(-dx / float(np.linalg.norm(p)))
    R = R_F_C(pan, tilt)
    return p, pan, tilt, R.T @ (-p), R.T
