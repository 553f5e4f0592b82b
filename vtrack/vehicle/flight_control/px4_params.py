"""PX4 parameter store and mode table of :mod:`.px4` (names, ranges, defaults), the
component ids, and the finiteness check shared by the flight controller's mixins."""

from __future__ import annotations

import math

from vtrack.config.schema import OFFBOARD_MAX_BODY_RATE_RAD_S
from vtrack.wire.mav import PX4, mavlink

__all__ = ["Params", "scenario_params", "PARAM_SPEC", "COMP_AUTOPILOT", "COMP_GIMBAL", "Mode"]

COMP_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMP_GIMBAL = mavlink.MAV_COMP_ID_GIMBAL  # 154

A = mavlink  # short alias for constants


class Mode:
    LOITER = (PX4.MAIN_AUTO, PX4.AUTO_LOITER)
    TAKEOFF = (PX4.MAIN_AUTO, PX4.AUTO_TAKEOFF)
    LAND = (PX4.MAIN_AUTO, PX4.AUTO_LAND)
    OFFBOARD = (PX4.MAIN_OFFBOARD, 0)
    MISSION = (PX4.MAIN_AUTO, PX4.AUTO_MISSION)
    RTL = (PX4.MAIN_AUTO, PX4.AUTO_RTL)
    POSCTL = (PX4.MAIN_POSCTL, 0)
    NAMES = {LOITER: "AUTO.LOITER", TAKEOFF: "AUTO.TAKEOFF", LAND: "AUTO.LAND",
             OFFBOARD: "OFFBOARD"}
    NAMES.update({MISSION: "AUTO.MISSION", RTL: "AUTO.RTL", POSCTL: "POSCTL"})


# name: (default, min, max, description) — the parameters the controller really uses.
PARAM_SPEC = {
    "MIS_TAKEOFF_ALT": (2.5, 0.5, 100.0, "take-off altitude above home (m)"),
    "COM_OF_LOSS_T": (1.0, 0.1, 60.0, "offboard setpoint timeout before hold (s)"),
    "VT_OBL_LAND_T": (5.0, 0.0, 600.0, "time in offboard-loss hold before landing (s)"),
    "COM_DISARM_LAND": (2.0, 0.0, 20.0, "auto-disarm delay after landing (s)"),
    "MPC_LAND_SPEED": (0.7, 0.1, 3.0, "landing descent speed (m/s)"),
    "MPC_XY_VEL_MAX": (5.0, 0.5, 20.0, "horizontal speed limit (m/s)"),
    "MPC_Z_VEL_MAX_UP": (2.0, 0.2, 8.0, "climb speed limit (m/s)"),
    "MPC_TILTMAX_AIR": (35.0, 5.0, 60.0, "tilt limit in position modes (deg)"),
    "VT_RATE_K_ETA": (100.0, 1.0, 1000.0, "rate loop gain k_eta of (58) (N·m·s/rad)"),
    "VT_RATE_ZETA2_V": (0.1, 0.0, 10.0, "zeta2 velocity gain of (76)"),
    "VT_RATE_ZETA2_W": (0.1, 0.0, 10.0, "zeta2 rate gain of (76)"),
    "VT_RATE_EPS2": (0.1, 1e-3, 100.0, "epsilon2 of (58)"),
    "VT_RATE_SP_CUTOFF": (30.0, 0.0, 500.0, "rate loop: cutoff of the setpoint's reference "
                          "filter, whose derivative is the feed-forward of (58) (Hz; 0 = no "
                          "filter and no feed-forward)"),
    "VT_OF_MAX_RATE": (OFFBOARD_MAX_BODY_RATE_RAD_S, 0.1, 20.0,
                       "largest accepted offboard body rate (rad/s)"),
    "SIM_CAM_FAIL": (0.0, 0.0, 2.0, "camera fault injection: 0 none, 1 no frames, 2 corrupt "
                     "JPEG (as PX4 SITL's SIM_* parameters)"),
}

# Parameters of missions, RTL, geofence, battery, thrust (PX4's names and defaults unless noted).
PARAM_SPEC.update({
    "MPC_THR_HOVER": (0.0, 0.05, 0.95, "offboard thrust that hovers; default this airframe's "
                      "m g / thrust_max (the linear map)"),
    "MPC_XY_CRUISE": (5.0, 0.5, 20.0, "horizontal speed in missions, RTL (m/s)"),
    "NAV_ACC_RAD": (2.0, 0.05, 200.0, "waypoint acceptance radius (m)"),
    "RTL_RETURN_ALT": (60.0, 0.0, 500.0, "RTL: climb to this altitude above home (m)"),
    "GF_ACTION": (2.0, 0.0, 5.0, "geofence breach: 0 none, 1 warning, 2 hold, 3 return, "
                  "4 terminate (lands here), 5 land"),
    "GF_MAX_VER_DIST": (0.0, 0.0, 10000.0, "geofence ceiling above home (m), 0 = none"),
    "BAT1_N_CELLS": (3.0, 1.0, 14.0, "battery cells in series"),
    "BAT1_CAPACITY": (1500.0, 1.0, 100000.0, "battery capacity (mAh)"),
    "BAT1_V_CHARGED": (4.05, 3.0, 5.0, "cell voltage when full (V)"),
    "BAT1_V_EMPTY": (3.5, 2.5, 4.0, "cell voltage when empty (V)"),
    "BAT1_R_INTERNAL": (0.03, 0.0, 0.5, "pack internal resistance (ohm)"),
    "BAT_LOW_THR": (0.15, 0.12, 0.5, "low battery warning, fraction remaining"),
    "BAT_CRIT_THR": (0.07, 0.05, 0.5, "critical battery, fraction remaining"),
    "BAT_EMERGEN_THR": (0.05, 0.03, 0.5, "emergency battery, fraction remaining"),
    "COM_LOW_BAT_ACT": (0.0, 0.0, 3.0, "low battery action: 0 warning, 2 land at critical, "
                        "3 return at critical and land at emergency"),
})


class Params:
    """Parameter store with PX4-style names, ranges checked on set."""

    def __init__(self, overrides: dict | None = None):
        """``overrides``: {name: value}, e.g. :func:`scenario_params` then ``--param``."""
        self.values = {k: float(v[0]) for k, v in PARAM_SPEC.items()}
        for k, v in (overrides or {}).items():
            if not self.set(k, v):
                raise ValueError(f"parameter {k}: unknown or out of range: {v}")

    def names(self):
        return list(self.values)

    def get(self, name):
        return self.values[name]

    def set(self, name, value) -> bool:
        if name not in PARAM_SPEC or not math.isfinite(float(value)):
            return False
        _, lo, hi, _ = PARAM_SPEC[name]
        if not lo <= float(value) <= hi:
            return False
        self.values[name] = float(value)
        return True


def scenario_params(sc) -> dict:
    """The rate loop's parameters from a scenario's ``[controller]``: the k_η, ε2 and ζ2
    gains of (58), (76) that the model rung flies, so the SITL vehicle's rate loop runs the
    scenario's law (track-circle: k_η = 20) unless a ``--param`` says otherwise."""
    c = sc.controller
    return {"VT_RATE_K_ETA": float(c.k_eta), "VT_RATE_EPS2": float(c.eps2),
            "VT_RATE_ZETA2_V": float(c.zeta2_v_gain), "VT_RATE_ZETA2_W": float(c.zeta2_w_gain)}


def _finite(*vals) -> bool:
    return all(math.isfinite(float(v)) for v in vals)
