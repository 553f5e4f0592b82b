"""The leader: a ground robot carrying eight coplanar features (seed sections 2.3 and 5).

Leader frame L: origin at the centre of the robot's top plate (the feature plane), x
forward, y right, z down; ``R_I_L = Rz(ψ)`` for heading ψ.  The plate is ``height_m``
above the ground, so the origin is at z = −height_m in I.

Features s_i (in L, metres, all with z = 0), the corners of two concentric squares with
half-sides a (outer) and b (inner), in this order:

    0 (+a, −a)  front-left      4 (+b, −b)
    1 (+a, +a)  front-right     5 (+b, +b)
    2 (−a, +a)  back-right      6 (−b, +b)
    3 (−a, −a)  back-left       7 (−b, −b)

Printed on the plate: a white border, a black square of side 2a, a white square of side
2b inside it.  The eight features are the corners of the black square and of the white
one.  The asymmetric cue is a white disc in the black ring on the front side, centred at
(+(a+b)/2, 0) with radius (a−b)/4: the pattern looks different after any turn that is
not a multiple of 360°, so correspondence is unique at any yaw (docs/ERRATA.md E7).

At the desired pose (camera 10 m above the plate, level and aligned, R_{L*}^C = I) the
outer square spans 2a·f/10 px: 200 px for the default a = 2 m, f = 500 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtrack.geometry.so3 import rot_z
from .paths import make_path

__all__ = ["LeaderPattern", "LeaderState", "Leader"]


@dataclass(frozen=True)
class LeaderPattern:
    outer: float = 4.0  # side of the outer (black) square, m
    inner: float = 2.0  # side of the inner (white) square, m
    margin: float = 0.4  # white border around the black square, m
    height: float = 0.5  # plate above ground, m

    @property
    def plate(self) -> float:
        """Side of the square top plate (= the robot's footprint), m."""
        return self.outer + 2.0 * self.margin

    def features_L(self) -> np.ndarray:
        """s_i in L, 8×3, in the order of the module docstring."""
        a, b = self.outer / 2.0, self.inner / 2.0
        sq = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
        xy = np.vstack((sq * a, sq * b))
        return np.column_stack((xy, np.zeros(8)))

    @property
    def cue_center_L(self) -> np.ndarray:
        a, b = self.outer / 2.0, self.inner / 2.0
        return np.array([(a + b) / 2.0, 0.0, 0.0])

    @property
    def cue_radius(self) -> float:
        return (self.outer - self.inner) / 8.0


@dataclass(frozen=True)
class LeaderState:
    t: float
    x_IL_I: np.ndarray  # plate centre in I (m)
    R_I_L: np.ndarray  # R_L^I
    v_IL_I: np.ndarray  # velocity in I (m/s)
    w_IL_L: np.ndarray  # angular velocity in L (rad/s): [0, 0, ψ̇]

    def features_I(self, pattern: LeaderPattern) -> np.ndarray:
        return self.x_IL_I + pattern.features_L() @ self.R_I_L.T


class Leader:
    """A leader robot following a path; :meth:`state` is a pure function of time."""

    def __init__(self, path, pattern: LeaderPattern):
        self.path = path
        self.pattern = pattern

    @classmethod
    def from_scenario(cls, sc) -> "Leader":
        L = sc.leader
        return cls(make_path(L.path), LeaderPattern(L.pattern_outer_m, L.pattern_inner_m,
                                                    L.plate_margin_m, L.height_m))

    def state(self, t: float) -> LeaderState:
        s = self.path(t)
        x = np.array([s.xy[0], s.xy[1], -self.pattern.height])
        v = np.array([s.vxy[0], s.vxy[1], 0.0])
        return LeaderState(t, x, rot_z(s.heading), v, np.array([0.0, 0.0, s.heading_rate]))
