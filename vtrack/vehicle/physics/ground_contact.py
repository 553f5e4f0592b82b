"""Ground contact: the ground plane z = 0 of I (NED) holds the vehicle up.

A vehicle at or below the ground whose thrust does not exceed its weight rests on it:
its position is clamped to z = 0, its velocity and body rates are zeroed and its
attitude is levelled (keeping its heading).  This is the minimum a SITL needs for
take-off, landing and landing detection; it is not a contact dynamics model.
"""

from __future__ import annotations

import math

import numpy as np

from vtrack.geometry.so3 import rot_z
from .quadrotor import QuadParams, QuadState

__all__ = ["apply_ground_contact"]


def apply_ground_contact(s: QuadState, u1: float, p: QuadParams, z_ground: float = 0.0):
    """Returns ``(state, on_ground)``.  ``u1`` is the thrust (N, ≤ 0) over the last step."""
    if s.x[2] < z_ground:
        return s, False
    lifting = -u1 * s.R[2, 2] > p.mass * p.gravity  # thrust's upward part beats gravity
    v_I = s.R @ s.v
    if lifting and v_I[2] < 0.0:
        return s, False  # taking off
    yaw = math.atan2(s.R[1, 0], s.R[0, 0])
    R = rot_z(yaw)
    x = s.x.copy()
    x[2] = z_ground
    return QuadState(x, np.zeros(3), R, np.zeros(3)), True
