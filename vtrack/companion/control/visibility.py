"""Visibility-aware limits on ω_n and θ̇_c (issue 15; not in the seed; docs/REACQUIRE.md).

The seed's law (50) knows nothing of the field of view: far from the goal it asks for
rates that swing the pattern out of the image.  With ``controller.visibility.enabled``
the rotational commands u = (ω_n, θ̇_c) ∈ R⁵ of Ū_n are limited so that no feature,
moved by its predicted image motion over ``horizon_s``, crosses the line ``margin_px``
inside the image edge because of the rotation.  Two limiters
(``controller.visibility.limiter``):

* ``"project"`` (the default, :func:`project_rates`): u is the point closest to the
  law's ask u₀ (Euclidean in R⁵) subject to one linear constraint per feature and edge,

      n·(h u̇_rot,i(u)) ≤ max(room_i − n·(h u̇_trans,i), 0),

  with n = ±1 the outward direction of that edge, room_i the pixels between the feature
  and the margin line: the rotation may use what the translation leaves of the room,
  and a feature already in the margin band (or pushed there by the translation) may not
  be moved further out by the rotation — but every rotation that moves it back in, or
  moves it along the edge, passes.  u = 0 satisfies every constraint, so the set is never
  empty.  A least-distance programme solved by NNLS (Lawson & Hanson 1974, ch. 23;
  scipy.optimize.nnls); the unconstrained case (u₀ feasible) returns u₀ itself.  Since
  ω_C = R_C^F (ω_n + J_c θ̇_c) has a 2-D null space in u, the body's roll/pitch rates
  (which the law needs to translate) can stay while the gimbal takes the correction.
* ``"scale"`` (roa8, :func:`visibility_scale`): one factor s ∈ [0, 1] on all of u, the
  largest for which no feature is moved out; it freezes every rotation as soon as one
  feature in the band would move outward (docs/REACQUIRE.md, the yaw-π turn from 5 m).

Prediction (the point-feature interaction matrix, e.g. Chaumette & Hutchinson 2006, as
OpenCV/ViSP write it): a feature at normalised image coordinates (x, y) = ((u − c_x)/f,
(v − c_y)/f), depth Z, for the camera's twist (v_C, ω_C) in C moves at

    ẋ = −v_x/Z + x v_z/Z + x y ω_x − (1 + x²) ω_y + y ω_z
    ẏ = −v_y/Z + y v_z/Z + (1 + y²) ω_x − x y ω_y − x ω_z,

u̇ = f ẋ, v̇ = f ẏ.  The camera's angular velocity in C is
ω_C = R_C^F (ω_n + J_c(θ_p) θ̇_c), (8)-(9), and its translation v_C = R_C^F v (the
body's velocity).  With ``controller.visibility.leader_motion`` (roa10) the leader's own
velocity v̂_L^C (the feed-forward's estimate, in C) is taken out of it: the features sit
on the leader, so what moves them is the camera's velocity relative to the leader,
v_C − v̂_L^C (the leader's rotation ω_IL, ≈ 0.1 rad/s on the bench's paths, is left out:
it moves the corners 0.5 m off its centre by < 0.05 m/s).  What the estimate does not
know yet (the leader starting off before v̂_L is learnt: ≈ 1 s of frames) is budgeted as
a reserve: with ``leader_speed_max_m_s`` = V > 0 the margin line moves inward by
f h V (1 − c)/Z px, c ∈ [0, 1] the feed-forward's confidence in v̂_L (0 without one), the
most a leader at speed ≤ V can move a feature over the horizon beyond its estimate.  The rotational part is linear in s, so the
bound is one division per feature and axis (:func:`visibility_scale`).  A feature
already outside the margin, or pushed out by the translation alone, constrains s only
if the rotation moves it further out.  For :func:`project_rates` it is linear in u,
u̇_rot,i = f L_ω(x_i, y_i) R_C^F [I₃  J_c(θ_p)] u.
"""

from __future__ import annotations

import numpy as np

from vtrack.geometry.pantilt import J_c, R_F_C

__all__ = ["image_velocity", "visibility_scale", "rotation_jacobian", "project_rates",
           "limit_rates", "LIMITERS"]

LIMITERS = ("project", "scale")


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


def rotation_jacobian(uv, f, c):
    """The rotational block of the interaction matrix, f L_ω (N×2×3, px/s per rad/s of
    ω_C in C) at the features ``uv`` (px); module docstring."""
    uv = np.asarray(uv, float)
    x = (uv[:, 0] - c[0]) / f
    y = (uv[:, 1] - c[1]) / f
    Lu = np.column_stack((x * y, -(1 + x * x), y))
    Lv = np.column_stack((1 + y * y, -x * y, -x))
    return f * np.stack((Lu, Lv), axis=1)


def _ldp(E, g):
    """min ‖z‖ s.t. E z ≥ g (least-distance programming via NNLS, Lawson & Hanson
    1974, ch. 23, alg. LDP).  None if NNLS calls it infeasible (a vanishing residual),
    which cannot happen here (u = 0 is feasible) but for round-off."""
    from scipy.optimize import nnls  # only when a constraint binds (import time)

    m, n = E.shape
    A = np.vstack((E.T, g[None, :]))  # (n+1) × m
    b = np.zeros(n + 1)
    b[n] = 1.0
    lam, _ = nnls(A, b, maxiter=50 * m)
    r = A @ lam - b
    if abs(r[n]) < 1e-12:
        return None
    return -r[:n] / r[n]


def project_rates(u0, uv, Z, f, c, size, M, v_C, horizon_s, margin_px):
    """The rates u ∈ R^k closest to the ask ``u0`` for which no feature's rotational
    image motion over ``horizon_s`` (ω_C = M u, rad/s in C) goes past the room the
    translation ``v_C`` leaves it to the margin line (module docstring, "project").
    Returns (u, active) with ``active`` the number of constraints that bind."""
    u0 = np.asarray(u0, float)
    uv = np.asarray(uv, float)
    if uv.size == 0:
        return u0.copy(), 0
    tr, _ = image_velocity(uv, Z, f, c, v_C, np.zeros(3))
    Jr = rotation_jacobian(uv, f, c)  # N×2×3
    lo = margin_px
    hi = np.asarray(size, float) - 1.0 - margin_px  # (u_max, v_max)
    # rows: outward (+) and inward-edge (−) for each feature and axis
    room_hi = hi[None, :] - uv - horizon_s * tr  # ≥ 0: pixels left toward the high edge
    room_lo = uv - lo + horizon_s * tr           # toward the low edge
    G = horizon_s * np.concatenate((Jr.reshape(-1, 3), -Jr.reshape(-1, 3))) @ M
    b = np.maximum(np.concatenate((room_hi.ravel(), room_lo.ravel())), 0.0)
    viol = G @ u0 - b
    if np.all(viol <= 1e-9):
        return u0.copy(), 0  # the unconstrained case: the ask itself
    # G (u0 + z) ≤ b  ⇔  (−G) z ≥ G u0 − b
    z = _ldp(-G, viol)
    u = np.zeros_like(u0) if z is None else u0 + z  # round-off: no rotation is safe
    return u, int(np.sum(G @ u - b > -1e-6 * (1.0 + np.abs(b))))


def limit_rates(Un, uv, Z, f, c, size, pan, tilt, v_F, horizon_s, margin_px,
                limiter="project", v_L_C=None, reserve_m_s=0.0):
    """Ū_n (50) with ω_n and θ̇_c limited (module docstring): ``limiter`` "project"
    (:func:`project_rates`) or "scale" (:func:`visibility_scale`).  Returns (Ū_n, s),
    s = 1 − ‖u − u₀‖/‖u₀‖ ∈ [0, 1] (how much of the ask passed; for "scale" the factor
    itself).  ``v_F`` is the body's velocity in F (m/s); ``v_L_C`` the leader's predicted
    velocity in C (m/s, None: left out), subtracted from the camera's: the translation
    part of the prediction is the relative motion; ``reserve_m_s`` the leader speed not
    covered by it (m/s), which moves the margin line inward by f h reserve/Z (px; module
    docstring)."""
    Un = np.array(Un, float)
    R_FC = R_F_C(pan, tilt)
    v_C = R_FC.T @ np.asarray(v_F, float)
    if v_L_C is not None:
        v_C = v_C - np.asarray(v_L_C, float)
    if reserve_m_s > 0.0 and np.size(Z):
        margin_px = margin_px + f * horizon_s * reserve_m_s / max(float(np.mean(Z)), 1e-3)
        margin_px = min(margin_px, 0.45 * min(size))  # never past the image's middle
    if limiter == "project":
        M = R_FC.T @ np.hstack((np.eye(3), J_c(pan)))  # ω_C = M u, (8)-(9)
        u0 = Un[1:6].copy()
        u, _n = project_rates(u0, uv, Z, f, c, size, M, v_C, horizon_s, margin_px)
        Un[1:6] = u
        n0 = float(np.linalg.norm(u0))
        s = 1.0 if n0 == 0.0 else float(np.clip(1.0 - np.linalg.norm(u - u0) / n0, 0.0, 1.0))
        return Un, s
    if limiter != "scale":
        raise ValueError(f"controller.visibility.limiter: {limiter!r} not in {LIMITERS}")
    w_C = R_FC.T @ (Un[1:4] + J_c(pan) @ Un[4:6])
    s = visibility_scale(uv, Z, f, c, size, v_C, w_C, horizon_s, margin_px)
    if s < 1.0:
        Un[1:6] *= s
    return Un, s
