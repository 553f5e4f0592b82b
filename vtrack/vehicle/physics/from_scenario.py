"""The vehicle's physical parameters and start state from a scenario
(:class:`vtrack.config.schema.Scenario`): the quadrotor (1)-(7), the pan-tilt unit (8)-(10),
the follower's start in I (NED, m) and its gimbal's start angles (rad)."""

from __future__ import annotations

import numpy as np

from vtrack.geometry.so3 import rpy_to_R
from vtrack.vehicle.world.leader import Leader

from .gimbal import GimbalParams, GimbalState
from .quadrotor import QuadParams, QuadState

__all__ = ["quad_params", "gimbal_params", "initial_state"]


def quad_params(sc) -> QuadParams:
    v = sc.vehicle
    return QuadParams(mass=v.mass_kg, inertia=tuple(v.inertia_kg_m2), gravity=v.gravity_m_s2,
                      thrust_max=v.thrust_max_n, torque_max=v.torque_max_n_m,
                      force_disturbance_gain=v.disturbance.force_gain_n,
                      torque_disturbance_gain=v.disturbance.torque_gain_n_m,
                      rotor_b=v.rotors.thrust_coefficient_b, rotor_d=v.rotors.arm_length_d_m,
                      rotor_k=v.rotors.drag_coefficient_k)


def gimbal_params(sc) -> GimbalParams:
    g = sc.gimbal
    return GimbalParams(g.pan_limit_rad, g.tilt_limit_rad, g.rate_limit_rad_s)


def initial_state(sc, leader: Leader | None = None):
    """Start state of the follower and its gimbal from the scenario."""
    x0 = np.array(sc.vehicle.initial_position_m, dtype=float)
    if sc.vehicle.initial_position_relative_to == "leader":
        leader = leader or Leader.from_scenario(sc)
        x0 = x0 + leader.state(0.0).x_IL_I
    q = QuadState(x=x0, R=rpy_to_R(sc.vehicle.initial_rpy_rad))
    g = GimbalState(sc.gimbal.initial_pan_rad, sc.gimbal.initial_tilt_rad)
    return q, g
