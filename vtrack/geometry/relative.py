"""Relative pose errors of the seed, computed from known poses (ground truth or a model).

Leader-following, eqs. (13)-(15), (23), (30):
    R̄ = R_L^C (R_{L*}^C)ᵀ          (14, docs/ERRATA.md E1)
    x̄ = x_CL^C − R̄ x_{CL*}^C        (15)
    x̄_h = x̄ / d*,  e_θ = μ φ = log(R̄)   (30), (23)
where x_CL^C = R_C^I (x_IL^I − x_IC^I) is the leader (plate centre) in the camera frame.

The vision pipeline measures the same quantities from pixels; these functions are the
truth it is scored against.
"""

from __future__ import annotations

import numpy as np

from .so3 import log_so3

__all__ = ["leader_in_camera", "leader_follow_errors"]


def leader_in_camera(x_IC_I, R_I_C, x_IL_I, R_I_L):
    """(x_CL^C, R_L^C): the leader's pose in the camera frame."""
    return R_I_C.T @ (np.asarray(x_IL_I) - x_IC_I), R_I_C.T @ R_I_L


def leader_follow_errors(x_CL_C, R_L_C, x_CLs_C, R_Ls_C, d_star: float):
    """(R̄, x̄_h, e_θ) of (14), (15)/(30), (23) for the desired pose (x_{CL*}^C, R_{L*}^C)."""
    Rbar = R_L_C @ R_Ls_C.T
    xbar = x_CL_C - Rbar @ x_CLs_C
    return Rbar, xbar / d_star, log_so3(Rbar)
