"""The desired camera's motion from a recorded desired sequence (issue 15; for the
tracker's feed-forward, vtrack/companion/control/feedforward.py).

R̄_d = R_I^{C_d} R_{C*}^I and x̄_dh = R_I^{C_d} (x_IF* − x_IF_d) / d* (79), (81), (86)
(docs/ERRATA.md E3), so with ω_d = ω_IC_d^{C_d}:

    dR̄_d/dt = −S(ω_d) R̄_d                       →  ω_d = −(d/dt) log(R̄_d(t) R̄_d(t_k)ᵀ)
    dx̄_dh/dt = −S(ω_d) x̄_dh − R_I^{C_d} ẋ_IF_d / d*  →  R_I^{C_d} ẋ_IF_d = −d* (dx̄_dh/dt + S(ω_d) x̄_dh)

The derivatives are the slopes of a local least-squares line over ±``half_window_s``
around each frame (a recorded sequence is noisy frame to frame: 4 cm on 60 m is 7e-4
in x̄_dh, which a 33 ms difference turns into 1.2 m/s; a ±0.5 s line takes it to a
few cm/s).  The rotation is unwrapped by summing the frame-to-frame rotation vectors
(a continuous flight turns a few degrees per frame at most).  At the tracker's time t:
ω_IC_d^C = R_e ω_d and R_I^F ẋ_IF_d = R_C^F R_e (R_I^{C_d} ẋ_IF_d), R_e = R̄ R̄_dᵀ (85),
both with the live R̄ and pan-tilt: vectors fixed in I seen from the moving frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtrack.geometry.so3 import log_so3, skew

__all__ = ["desired_rates", "DesiredRates"]


def _slopes(t: np.ndarray, Y: np.ndarray, hw: float) -> np.ndarray:
    """Per sample k, the slope of the least-squares line through (t_j, Y_j), |t_j − t_k| ≤ hw."""
    N = len(t)
    out = np.zeros_like(Y)
    lo = np.searchsorted(t, t - hw, side="left")
    hi = np.searchsorted(t, t + hw, side="right")
    for k in range(N):
        tt, yy = t[lo[k]:hi[k]], Y[lo[k]:hi[k]]
        if len(tt) < 3:
            continue
        dt = tt - tt.mean()
        den = float(dt @ dt)
        if den > 0:
            out[k] = dt @ (yy - yy.mean(axis=0)) / den
    return out


def desired_rates(t_s, R_bar_d, xbar_dh, d_star: float, half_window_s: float = 0.5):
    """(v_d (N,3): R_I^{C_d} ẋ_IF_d in m/s, w_d (N,3): ω_IC_d^{C_d} in rad/s) per frame."""
    t = np.asarray(t_s, dtype=float)
    R = np.asarray(R_bar_d, dtype=float)
    x = np.asarray(xbar_dh, dtype=float)
    phi = np.zeros((len(t), 3))
    for k in range(1, len(t)):  # unwrapped: Φ_k = Σ log(R_j R_{j−1}ᵀ)
        phi[k] = phi[k - 1] + log_so3(R[k] @ R[k - 1].T)
    w_d = -_slopes(t, phi, half_window_s)  # dR̄_d/dt R̄_dᵀ = −S(ω_d)
    x_dot = _slopes(t, x, half_window_s)
    v_d = np.array([-d_star * (xd + skew(w) @ xk) for xd, w, xk in zip(x_dot, w_d, x)])
    return v_d.reshape(-1, 3), w_d


@dataclass
class DesiredRates:
    """:func:`desired_rates` of a desired track, read at the tracker's time like
    DesiredTrack.at (linear between the bracketing frames).  ``at(t)`` returns
    (v_d, w_d, weight): weight 0 before the first frame and after the last (the tracker
    then holds an end pose: its velocity is zero), ramping down over the last
    ``half_window_s`` (a path that ends is a velocity that stops)."""

    t_s: np.ndarray
    v_d: np.ndarray
    w_d: np.ndarray
    half_window_s: float = 0.5

    @classmethod
    def of(cls, desired, d_star: float, half_window_s: float = 0.5) -> "DesiredRates":
        v, w = desired_rates(desired.t_s, desired.R_bar_d, desired.xbar_dh, d_star,
                             half_window_s)
        return cls(np.asarray(desired.t_s, float), v, w, half_window_s)

    def at(self, t: float):
        ts = self.t_s
        if not (ts[0] <= t <= ts[-1]):
            return np.zeros(3), np.zeros(3), 0.0
        k = min(len(ts) - 2, int(np.searchsorted(ts, t, side="right") - 1))
        a = (t - ts[k]) / (ts[k + 1] - ts[k])
        v = (1 - a) * self.v_d[k] + a * self.v_d[k + 1]
        w = (1 - a) * self.w_d[k] + a * self.w_d[k + 1]
        weight = float(min(1.0, max(0.0, (ts[-1] - t) / self.half_window_s)))
        return v, w, weight
