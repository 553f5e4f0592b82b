"""Rotations in SO(3): skew matrices, exponential map, Euler angles.

Conventions (the project's, stated once in docs/CONVENTIONS.md):
- ``R_a_b`` (written R_b^a in the seed) maps coordinates in frame ``b`` to frame ``a``:
  ``x_a = R_a_b @ x_b``.  The seed's R_F^I (body→inertial) is ``R_I_F`` here.
- ``skew(w) @ v == cross(w, v)``; the seed's S(·) of eq. (3).
- Euler angles are roll, pitch, yaw (φ, θ, ψ), Z-Y-X intrinsic (aerospace):
  ``R_I_F = Rz(ψ) @ Ry(θ) @ Rx(φ)``.  The seed's initial attitude [0.01, 0.01, 1.57] is
  [roll, pitch, yaw] in this convention.

Everything here is a pure function on NumPy arrays; nothing allocates more than it returns.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew",
    "vee",
    "exp_so3",
    "log_so3",
    "rot_x",
    "rot_y",
    "rot_z",
    "rpy_to_R",
    "R_to_rpy",
    "orthonormalize",
    "project_to_SO3",
    "orthonormality_error",
    "vnorm",
]


def vnorm(v: np.ndarray) -> float:
    """‖v‖ of a 1-D array, bit for bit as ``np.linalg.norm`` computes it (the same ddot),
    but through ``v @ v``, which keeps the GIL: ``np.linalg.norm`` and ``ndarray.dot``
    release it, and a thread beside a vision or render thread then waits up to the
    switch interval to get it back (0.28 ms a call on the companion's control thread,
    28 µs in the world's physics loop; issue 12, turn 9)."""
    return math.sqrt(float(v @ v))


def skew(w: np.ndarray) -> np.ndarray:
    """S(w): the 3×3 skew-symmetric matrix with ``S(w) @ v = w × v`` (seed eq. (2)-(4))."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` for the skew part of ``S``: ``vee(skew(w)) == w``."""
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) * 0.5


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: ``exp(S(w))`` for a rotation vector ``w`` (rad).

    Uses the series form below 1e-6 rad so it never divides by a vanishing angle.
    """
    th2 = float(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    K = skew(w)
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``μ φ`` of ``R`` (the seed's axis-angle of eq. (23)-(24)), φ in [0, π].

    Well-behaved near φ = 0 (series) and near φ = π: within 0.3 rad of π the axis comes
    from the symmetric part, since the skew part of (24), sin φ μ, vanishes there and is
    swamped by any error in R; the skew part then only gives the axis' sign.
    """
    c = (np.trace(R) - 1.0) * 0.5
    c = min(1.0, max(-1.0, c))
    phi = math.acos(c)
    w = vee(R)  # = sin(phi) * mu
    if phi < 1e-6:
        return w * (1.0 + phi * phi / 6.0)
    if math.pi - phi > 0.3:
        return w * (phi / math.sin(phi))
    # Near π the skew part carries little information; use the symmetric part instead:
    # (R + Rᵀ)/2 = cos φ I + (1 − cos φ) μ μᵀ, and its best-conditioned column.
    B = (0.5 * (R + R.T) - c * np.eye(3)) / (1.0 - c)
    k = int(np.argmax(np.diag(B)))
    mu = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
    mu /= np.linalg.norm(mu)
    if float(mu @ w) < 0.0:
        mu = -mu
    return mu * phi


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_R(rpy) -> np.ndarray:
    """R_I_F from roll, pitch, yaw (rad), Z-Y-X: ``Rz(ψ) Ry(θ) Rx(φ)``."""
    return rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])


def R_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_R` (pitch clamped to ±π/2)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return np.array([roll, pitch, yaw])


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """One Newton step of the polar decomposition, ``R (3I − RᵀR) / 2``.

    For a matrix within ε of SO(3) the result is within O(ε²): the integrator calls it
    every step, which keeps R orthonormal to round-off indefinitely.
    """
    return R @ (3.0 * np.eye(3) - R.T @ R) * 0.5


def project_to_SO3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest ``M`` in the Frobenius norm (SVD, with det = +1)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt


def orthonormality_error(R: np.ndarray) -> float:
    """max |RᵀR − I| (elementwise)."""
    return float(np.max(np.abs(R.T @ R - np.eye(3))))
