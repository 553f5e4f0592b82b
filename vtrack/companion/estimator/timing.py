"""A frame's exposure time is uncertain: how much of its correction to keep (issue 17).

On the standard link the exposure time of a frame is mapped from the stream's RTP clock
to the autopilot's through TIMESYNC (vtrack/companion/standard.py); the map's
uncertainty σ_t (s: the TIMESYNC bound plus the arrival jitter) is measured per frame.
The estimator (vtrack/companion/estimator/relative_pose.py) compares a frame with its
own estimate *at the exposure time*; an exposure time off by δt compares it with the
estimate at the wrong time, which differs by the estimate's rate times δt: an extra
measurement error of size ‖ṡ‖ σ_t on top of the vision's own σ_m.

:func:`timing_weight` treats the two as independent errors, as a Kalman gain would: the
share of the correction kept is ``σ_m² / (σ_m² + (‖ṡ‖ σ_t)²)``, per channel — rotation
(rate ‖ω_CL^C‖ of (25), rad/s, against σ_R rad) and x̄_h (rate ‖ẋ̄_h‖ of (34), 1/s,
against σ_x).  It is 1 for an exact timestamp or a still view, and falls as the view
moves fast while the timestamps are poor, so a badly timed frame nudges the estimate
instead of kicking it.  The defaults σ_R = σ_x = 5 mrad are the vision's accuracy at
the desired pose (bench/vision_accuracy.py, target median ≤ 5 mrad).

:func:`estimate_rates` gives ‖ω_CL^C‖ and ‖ẋ̄_h‖ from a telemetry sample and the
estimate, with the leader's terms zero as in the propagation.
"""

from __future__ import annotations

import math

import numpy as np

from vtrack.geometry.pantilt import J_c, R_F_C

__all__ = ["timing_weight", "estimate_rates", "SIGMA_R_RAD", "SIGMA_X"]

SIGMA_R_RAD = 0.005  # the vision's rotation accuracy (rad)
SIGMA_X = 0.005  # and x̄_h's (x / d*, dimensionless)


def timing_weight(rate_R: float, rate_x: float, sigma_t_s: float,
                  sigma_R: float = SIGMA_R_RAD, sigma_x: float = SIGMA_X
                  ) -> tuple[float, float]:
    """(w_R, w_x) in (0, 1]: the share of a frame's rotation and x̄_h corrections to keep
    when its exposure time is uncertain by ``sigma_t_s`` (s) and the estimate moves at
    ``rate_R`` (rad/s) and ``rate_x`` (1/s).  A non-finite or negative uncertainty is
    treated as none."""
    if not (math.isfinite(sigma_t_s) and sigma_t_s > 0):
        return 1.0, 1.0
    eR, ex = abs(rate_R) * sigma_t_s, abs(rate_x) * sigma_t_s
    return (sigma_R ** 2 / (sigma_R ** 2 + eR ** 2), sigma_x ** 2 / (sigma_x ** 2 + ex ** 2))


def estimate_rates(tel, xbar_h, d_star: float) -> tuple[float, float]:
    """(‖ω_CL^C‖ rad/s, ‖ẋ̄_h‖ 1/s) of the propagation at a telemetry sample ``tel``
    (v_IF^F, ω_IF^F, pan, tilt and their rates): (25) and (34) with the leader's terms
    zero, ω_CL^C = −R_F^C (ω + J_c θ̇_c), ẋ̄_h = −R_F^C v / d* − S(ω_IC^C) x̄_h."""
    R_FC = R_F_C(tel.pan, tel.tilt).T  # body → camera
    w = R_FC @ (np.asarray(tel.w, float) + J_c(tel.pan) @ np.array([tel.pan_rate,
                                                                     tel.tilt_rate]))
    xd = -R_FC @ np.asarray(tel.v, float) / d_star - np.cross(w, np.asarray(xbar_h, float))
    return float(np.linalg.norm(w)), float(np.linalg.norm(xd))
