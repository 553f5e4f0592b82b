"""Pan-tilt camera unit kinematics, seed section 2.2, eqs. (8)-(10).

Frames: F is the follower body (FRD: x forward, y right, z down); C is the camera
(OpenCV: x to the image's right, y to the image's bottom, z along the optical axis).
At θ_p = θ_t = 0, C coincides with F, so the optical axis points down along body z,
image-right is body-forward and image-down is body-right.

The unit pans about body x, then tilts about the panned y axis:
``R_F_C = Rx(θ_p) Ry(θ_t)`` — which is exactly the matrix printed as (8).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["R_F_C", "J_c", "omega_FC_F"]


def R_F_C(pan: float, tilt: float) -> np.ndarray:
    """R_C^F of eq. (8): camera → body."""
    cp, sp = math.cos(pan), math.sin(pan)
    ct, st = math.cos(tilt), math.sin(tilt)
    return np.array(
        [
            [ct, 0.0, st],
            [sp * st, cp, -sp * ct],
            [-cp * st, sp, cp * ct],
        ]
    )


def J_c(pan: float) -> np.ndarray:
    """PTCU Jacobian J_c of eq. (9) (3×2): ω_FC^F = J_c [θ̇_p, θ̇_t]ᵀ."""
    cp, sp = math.cos(pan), math.sin(pan)
    return np.array([[1.0, 0.0], [0.0, cp], [0.0, sp]])


def omega_FC_F(pan: float, pan_rate: float, tilt_rate: float) -> np.ndarray:
    """ω_FC^F of eq. (9), the camera's angular velocity relative to the body, in F."""
    return np.array([pan_rate, math.cos(pan) * tilt_rate, math.sin(pan) * tilt_rate])
