"""Reference images rendered by the simulator (the ground station can load any other).

``leader_reference_view(sc)``: the seed's desired pose for leader-following — the camera
``follow.desired_height_m`` above the leader's plate at t = 0, level, yaw aligned with
the leader, pan and tilt zero, so R_{L*}^{C*} = I and x_{CL*}^{C*} = [0, 0, d*]; with a
``follow.desired_offset_m`` (a follower of a formation) the body is offset in the
leader's frame and the camera aimed at the plate (vtrack/geometry/formation.py).
Rendered without noise; save it as PNG (lossless) with its intrinsics.
"""

from __future__ import annotations

import numpy as np

from vtrack.geometry.camera import camera_pose
from vtrack.geometry.formation import desired_view
from vtrack.geometry.pantilt import R_F_C
from vtrack.vehicle.world.leader import Leader
from .render import Scene, render
from .sensor import intrinsics_from_scenario

__all__ = ["leader_reference_view", "survey_reference_view"]


def leader_reference_view(sc, scene: Scene | None = None):
    """(grey image, intrinsics) of the desired view of the leader."""
    scene = scene or Scene.from_scenario(sc, with_leader=True)
    leader = Leader.from_scenario(sc)
    L0 = leader.state(0.0)
    K = intrinsics_from_scenario(sc.camera)
    p_L, pan, tilt, _x, _R = desired_view(sc.follow.desired_offset_m,
                                          sc.follow.desired_height_m)
    x = L0.x_IL_I + L0.R_I_L @ p_L
    x_IC, R_I_C = camera_pose(x, L0.R_I_L, R_F_C(pan, tilt))
    img = render(scene, K, x_IC, R_I_C, L0)
    return img[..., 0] if img.shape[2] == 1 else img.mean(axis=2).astype(np.uint8), K


def survey_reference_view(sc, scene: Scene | None = None):
    """(grey image, intrinsics, x_IC*, R_I_C*) of the trajectory-tracking reference F*:
    the scenario's ``[reference]`` nadir survey camera (docs/WORLD.md)."""
    from vtrack.geometry.camera import Intrinsics
    from vtrack.geometry.so3 import rot_z

    scene = scene or Scene.from_scenario(sc, with_leader=False)
    r = sc.reference
    K = Intrinsics(r.width_px, r.height_px, r.focal_px, r.focal_px, (r.width_px - 1) / 2,
                   (r.height_px - 1) / 2)
    x, R = np.array(r.position_m, dtype=float), rot_z(r.yaw_rad)
    img = render(scene, K, x, R)
    return (img[..., 0] if img.shape[2] == 1 else img.mean(axis=2).astype(np.uint8)), K, x, R
