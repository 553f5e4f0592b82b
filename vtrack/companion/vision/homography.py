"""Collineation G (19), Euclidean homography H (17) and its decomposition into R̄, x̄/d*, n*.

    p_i ~ G p_i*,   G = A H A*⁻¹,   H = R̄ + (x̄/d*) n*ᵀ                      (17), (19)

The seed uses one camera for both images (A* = A); here the reference keeps its own
intrinsics A* (a reference may be a survey image, docs/WORLD.md), so H = A⁻¹ G A*.
H is fixed in scale by its middle singular value (which is 1 for R + t nᵀ) and in sign
by positive depth ratios α_i = z_i*/z_i of (19).

Decomposition is OpenCV's (Malis-Vargas).  Its solutions come in an order that changes
between frames, so they are matched by content, never by index: the two that keep the
reference points in front of both cameras (``filterHomographyDecompByVisibleRefpoints``)
are kept.  Because n* is known (fixed once from the reference), the estimate itself is
the unique known-normal solution (R̄ u = H u for u ⊥ n*), which OpenCV's visible
solutions must confirm when the translation is large enough to determine a normal.
Near the goal (HᵀH ≈ I) OpenCV returns a single solution with n = 0, and its normals
are noise for small x̄/d*; the known-normal solution is well defined there (measured:
at the desired 10 m pose, OpenCV's best normal was more than 35° off n* in 5 of 40
rendered frames).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from vtrack.geometry.so3 import project_to_SO3
from .result import Reason, VisionError

__all__ = ["estimate_collineation", "euclidean_homography", "decompose", "choose_solution",
           "known_normal_solution", "spread", "dlt_condition"]


def spread(pts: np.ndarray) -> float:
    """How far points are from collinear: σ_min/σ_max of their centred coordinates
    (square roots of the 2×2 scatter matrix's eigenvalues, in closed form)."""
    c = pts - pts.mean(axis=0)
    sxx, syy, sxy = float(c[:, 0] @ c[:, 0]), float(c[:, 1] @ c[:, 1]), float(c[:, 0] @ c[:, 1])
    m, d = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    return math.sqrt(max(m - d, 0.0) / (m + d)) if m + d > 0 else 0.0


def _normalizer(pts):
    c = pts.mean(axis=0)
    d = np.mean(np.linalg.norm(pts - c, axis=1))
    s = math.sqrt(2) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def dlt_condition(src: np.ndarray, dst: np.ndarray) -> float:
    """Condition of the Hartley-normalised DLT system: σ_1 / σ_8 of its 2N×9 matrix.
    It grows without bound as the points approach a degenerate (collinear) set."""
    Ts, Td = _normalizer(src), _normalizer(dst)
    s = (Ts @ np.column_stack((src, np.ones(len(src)))).T).T
    d = (Td @ np.column_stack((dst, np.ones(len(dst)))).T).T
    n = len(s)
    M = np.zeros((2 * n, 9))
    M[0::2, 0:3] = -s
    M[1::2, 3:6] = -s
    M[0::2, 6:9] = s * d[:, 0:1]
    M[1::2, 6:9] = s * d[:, 1:2]
    sv = np.linalg.svd(M, compute_uv=False)
    return float(sv[0] / sv[-2]) if sv[-2] > 0 else float("inf")


def estimate_collineation(p_ref: np.ndarray, p_cur: np.ndarray, robust: bool = False,
                          min_spread: float = 0.05, max_condition: float = 1e5,
                          max_rms_px: float = 2.0):
    """G of (19) from correspondences (N×2 each).  Least squares refined by
    Levenberg-Marquardt (OpenCV); MAGSAC++ first when ``robust`` (many points, possible
    outliers).  Returns (G, inlier mask, RMS reprojection error in px, condition)."""
    n = len(p_ref)
    if n < 4:
        raise VisionError(Reason.TOO_FEW_MARKERS, f"{n} correspondences")
    sp = min(spread(p_ref), spread(p_cur))
    if sp < min_spread:
        raise VisionError(Reason.COLLINEAR, f"spread {sp:.3f}")
    src = p_ref.astype(np.float64).reshape(-1, 1, 2)
    dst = p_cur.astype(np.float64).reshape(-1, 1, 2)
    if robust and n > 8:
        G, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 2.0, maxIters=500,
                                     confidence=0.999)
    else:
        G, mask = cv2.findHomography(src, dst, 0)
    if G is None or not np.all(np.isfinite(G)):
        raise VisionError(Reason.HOMOGRAPHY, "no solution")
    inl = mask.ravel().astype(bool) if mask is not None else np.ones(n, bool)
    if inl.sum() < 4:
        raise VisionError(Reason.HOMOGRAPHY, f"{int(inl.sum())} inliers")
    cond = dlt_condition(p_ref[inl], p_cur[inl])
    if not cond < max_condition:
        raise VisionError(Reason.COLLINEAR, f"DLT condition {cond:.3g}")
    proj = cv2.perspectiveTransform(src[inl], G).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((proj - p_cur[inl]) ** 2, axis=1))))
    if not rms < max_rms_px:
        raise VisionError(Reason.REPROJECTION, f"{rms:.2f} px RMS")
    return G, inl, rms, cond


def euclidean_homography(G: np.ndarray, A_cur: np.ndarray, A_ref: np.ndarray,
                         m_ref_n: np.ndarray) -> np.ndarray:
    """H = A⁻¹ G A*, scaled so that its middle singular value is 1 and the depth ratios
    α_i = (H m_i*)_z are positive (``m_ref_n``: normalised reference points, N×3)."""
    H = np.linalg.solve(A_cur, G) @ A_ref
    s = np.linalg.svd(H, compute_uv=False)
    if not s[1] > 0:
        raise VisionError(Reason.HOMOGRAPHY, "rank-deficient homography")
    H = H / s[1]
    z = (H @ m_ref_n.T)[2]
    if np.median(z) < 0:
        H = -H
        z = -z
    if np.any(z <= 0):
        raise VisionError(Reason.HOMOGRAPHY, "points behind the camera")
    return H


def decompose(H: np.ndarray, m_ref_n: np.ndarray, m_cur_n: np.ndarray):
    """OpenCV's decomposition of the Euclidean H into physically possible solutions
    [(R, t = x̄/d*, n)], filtered by visibility of the reference points."""
    n_sol, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    sols = [(np.asarray(R), np.asarray(t).ravel(), np.asarray(n).ravel())
            for R, t, n in zip(Rs, ts, ns)]
    if n_sol == 1 or all(np.linalg.norm(s[2]) < 1e-9 for s in sols):
        return sols[:1]
    before = m_ref_n[:, :2].reshape(-1, 1, 2).astype(np.float32)
    after = m_cur_n[:, :2].reshape(-1, 1, 2).astype(np.float32)
    keep = cv2.filterHomographyDecompByVisibleRefpoints(list(Rs), list(ns), before, after)
    if keep is None or len(keep) == 0:
        return sols  # nothing passed: let the normal decide
    return [sols[int(i)] for i in np.asarray(keep).ravel()]


def known_normal_solution(H: np.ndarray, n_star: np.ndarray):
    """R̄ and x̄/d* from H = R̄ + (x̄/d*) n*ᵀ when n* is known (fixed from the reference):
    for any u ⊥ n*, H u = R̄ u, so R̄ = [Hu, Hv, Hu × Hv] [u, v, n*]ᵀ (projected onto
    SO(3)) and x̄/d* = H n* − R̄ n*.  Unique, and well defined even at the goal, where
    the plane normal cannot be recovered from H itself."""
    u, v, n, B = _normal_basis(n_star)
    a, b = H @ u, H @ v
    R = project_to_SO3(np.column_stack((a, b, np.cross(a, b))) @ B)
    return R, H @ n - R @ n


_BASES: dict = {}


def _normal_basis(n_star: np.ndarray):
    """(u, v, n, [u, v, n]ᵀ) for n* (fixed once per reference, so worked out once: the
    same arithmetic, the same bits)."""
    key = np.asarray(n_star, dtype=float).tobytes()
    hit = _BASES.get(key)
    if hit is None:
        n = n_star / np.linalg.norm(n_star)
        u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        hit = (u, v, n, np.column_stack((u, v, n)).T)
        for x in hit:
            x.flags.writeable = False
        if len(_BASES) > 64:  # a process measures against a handful of references
            _BASES.clear()
        _BASES[key] = hit
    return hit


def choose_solution(sols, n_star: np.ndarray, H: np.ndarray | None = None,
                    R_prev: np.ndarray | None = None, max_normal_angle: float = math.radians(35),
                    t_observable: float = 0.05, max_disagreement: float = 0.2):
    """The physical solution, by content (never by OpenCV's index).

    With ``H`` (the pipeline's way): the known-normal solution of
    :func:`known_normal_solution`, confirmed by OpenCV's visible solutions when the
    translation is large enough (‖x̄/d*‖ ≥ ``t_observable``) for them to determine a
    normal: one of them must have its normal within ``max_normal_angle`` of n* and its
    rotation within ``max_disagreement`` rad of the known-normal one.  Closer to the goal
    the normal is unobservable from H and the known-normal solution stands alone.
    Without ``H``: the OpenCV solution whose normal is nearest n* (then nearest R_prev).
    """
    if not sols:
        raise VisionError(Reason.DECOMPOSITION, "no solution")

    def angle(n):
        nn = np.linalg.norm(n)
        return math.acos(max(-1.0, min(1.0, float(n @ n_star) / nn))) if nn > 0 else math.pi

    if H is not None:
        R, t = known_normal_solution(H, n_star)
        if np.linalg.norm(t) >= t_observable:
            # any one agreeing is enough: the rest are not projected (an SVD each)
            agree = any(np.linalg.norm(s[2]) > 0 and angle(s[2]) <= max_normal_angle and
                        np.linalg.norm(project_to_SO3(s[0]) - R) < max_disagreement
                        for s in sols)
            if not agree:
                raise VisionError(Reason.DECOMPOSITION, "no visible solution agrees with n*")
        return R, t, n_star / np.linalg.norm(n_star)
    # OpenCV's rotations are not exactly orthonormal (for HᵀH ≈ I it returns H itself):
    # the chosen one is projected onto SO(3) so that e_θ = log(R̄) is well defined.
    if len(sols) == 1 and np.linalg.norm(sols[0][2]) < 1e-9:
        R, _, _ = sols[0]
        return project_to_SO3(R), np.zeros(3), n_star.copy()  # HᵀH ≈ I: goal or pure rotation
    scored = sorted(sols, key=lambda s: angle(s[2]))
    best = scored[0]
    if len(scored) > 1 and R_prev is not None and \
            abs(angle(scored[1][2]) - angle(best[2])) < math.radians(5):
        best = min(scored[:2], key=lambda s: np.linalg.norm(s[0] - R_prev))
    if angle(best[2]) > max_normal_angle:
        raise VisionError(Reason.DECOMPOSITION, f"no solution within "
                          f"{math.degrees(max_normal_angle):.0f}° of n* "
                          f"(best {math.degrees(angle(best[2])):.0f}°)")
    return project_to_SO3(best[0]), best[1], best[2]
