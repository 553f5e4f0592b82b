"""Visibility-aware limits on ω_n and θ̇_c (issue 15; not in the seed; docs/REACQUIRE.md).

The seed's law (50) knows nothing of the field of view: far from the goal it asks for
rates that swing the pattern out of the image.  With ``controller.visibility.enabled``
the rotational commands are scaled by one factor s ∈ [0, 1], the largest for which every
feature, moved by its predicted image motion over ``horizon_s``, stays ``margin_px``
inside the image.

Prediction (the point-feature interaction matrix, e.g. Chaumette & Hutchinson 2006, as
OpenCV/ViSP write it): a feature at normalised image coordinates (x, y) = ((u − c_x)/f,
(v − c_y)/f), depth Z, for the camera's twist (v_C, ω_C) in C moves at

    ẋ = −v_x/Z + x v_z/Z + x y ω_x − (1 + x²) ω_y + y ω_z
    ẏ = −v_y/Z + y v_z/Z + (1 + y²) ω_x − x y ω_y − x ω_z,

u̇ = f ẋ, v̇ = f ẏ.  The camera's angular velocity in C is
ω_C = R_C^F (ω_n + J_c(θ_p) θ̇_c), (8)-(9), and its translation v_C = R_C^F v (the
body's velocity; the leader's is left out).  The rotational part is linear in s, so the
bound is one division per feature and axis (:func:`visibility_scale`).  A feature
already outside the margin, or pushed out by the translation alone, constrains s only
if the rotation moves it further out.
"""

from __future__ import annotations

import numpy as np

from vtrack.geometry.pantilt import J_c, R_F_C

__all__ = ["image_velocity", "visibility_scale", "limit_rates"]


def image_velocity(uv, Z, f, c, v_C, w_C):
    """(translation part, rotation part) of the features' image velocity (px/s, N×2)
    for the camera twist (v_C m/s, ω_C rad/s, in C); module docstring."""
    uv = np.asarray(uv, float)
    x = (uv[:, 0] - c[0]) / f
    y = (uv[:, 1] - c[1]) / f
    iz = 1.0 / np.maximum(np.asarray(Z, float), 1e-3)
    vx, vy, vz = v_C
    wx, wy, wz = w_C
    trans = np.column_stack((-vx * iz + x * vz * iz, -vy * iz + y * vz * iz))
    rot = np.column_stack((x * y * wx - (1 + x * x) * wy + y * wz,
                           (1 + y * y) * wx - x * y * wy - x * wz))
    return f * trans, f * rot


def visibility_scale(uv, Z, f, c, size, v_C, w_C, horizon_s, margin_px) -> float:
    """The largest s ∈ [0, 1] such that uv + h (u̇_trans + s u̇_rot) stays within
    [margin, size − 1 − margin] for every feature and axis (module docstring)."""
    uv = np.asarray(uv, float)
    if uv.size == 0:
        return 1.0
    tr, rot = image_velocity(uv, Z, f, c, v_C, w_C)
    base = uv + horizon_s * tr
    step = horizon_s * rot
    lo = np.full(2, margin_px)
    hi = np.asarray(size, float) - 1.0 - margin_px
    s = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        out_hi = step > 1e-12  # rotation pushes toward the high edge
        room_hi = (hi - base) / step
        out_lo = step < -1e-12
        room_lo = (lo - base) / step
    cand = np.concatenate((room_hi[out_hi], room_lo[out_lo]))
    if cand.size:
        s = float(np.min(cand))
    return float(min(1.0, max(0.0, s)))


def limit_rates(Un, uv, Z, f, c, size, pan, tilt, v_F, horizon_s, margin_px):
    """Ū_n (50) with ω_n and θ̇_c scaled by :func:`visibility_scale`; returns (Ū_n, s).
    ``v_F`` is the body's velocity in F."""
    Un = np.array(Un, float)
    R_FC = R_F_C(pan, tilt)
    w_C = R_FC.T @ (Un[1:4] + J_c(pan) @ Un[4:6])
    v_C = R_FC.T @ np.asarray(v_F, float)
    s = visibility_scale(uv, Z, f, c, size, v_C, w_C, horizon_s, margin_px)
    if s < 1.0:
        Un[1:6] *= s
    return Un, s
