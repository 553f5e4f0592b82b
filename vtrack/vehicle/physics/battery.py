"""A simulated LiPo battery, pure (no I/O, no clock): its voltage sags with the thrust the
physics actually applies and its charge drains with the current drawn.

Model, per step of ``dt`` s with the applied collective thrust ``F`` (N, ≥ 0):

- electrical power P = P_idle + F^1.5 / (√(2 ρ A) η): momentum theory's ideal induced
  power F^1.5/√(2ρA) for a total rotor disc area A, over an overall efficiency η
  (figure of merit × motor × ESC); P_idle = the avionics (and idling motors when armed);
- open-circuit voltage per cell linear in the state of charge between PX4's
  BAT1_V_EMPTY and BAT1_V_CHARGED (what PX4's voltage-based estimate assumes);
- terminal voltage V = n (v_ocv) − I R (R the pack's internal resistance, PX4's
  BAT1_R_INTERNAL), the current I = P / V solved from P = V I (the smaller root
  of R I² − V_ocv I + P = 0);
- the charge drains by I dt (coulomb counting); remaining = charge / capacity.

For the default 0.6 kg, 20 N vehicle (3 cells, 1500 mAh, 30 mΩ) hover draws ≈ 4.8 A and
the pack lasts ≈ 19 min; full thrust (20 N) draws ≈ 29 A and sags the voltage by ≈ 0.9 V;
disarmed, 0.25 A.  PX4's thresholds
(BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR) are applied by :func:`warning_level`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["BatteryParams", "Battery", "warning_level", "LEVELS"]

RHO = 1.225  # kg/m³, sea-level air
LEVELS = ("ok", "low", "critical", "emergency")


@dataclass(frozen=True)
class BatteryParams:
    n_cells: int = 3  # BAT1_N_CELLS
    capacity_mah: float = 1500.0  # BAT1_CAPACITY
    v_charged: float = 4.05  # BAT1_V_CHARGED, per cell (V)
    v_empty: float = 3.5  # BAT1_V_EMPTY, per cell (V)
    r_internal: float = 0.03  # BAT1_R_INTERNAL, pack (Ω)
    disc_area_m2: float = 4 * math.pi * 0.1 ** 2  # four 8-inch rotors
    efficiency: float = 0.5
    p_idle_w: float = 3.0


class Battery:
    """State of one pack: ``step(dt, thrust_n, armed)`` then read ``voltage``,
    ``current``, ``remaining`` (0..1), ``consumed_mah``."""

    def __init__(self, p: BatteryParams = BatteryParams(), remaining: float = 1.0):
        self.p = p
        self.charge_mah = p.capacity_mah * max(0.0, min(1.0, remaining))
        self.current = 0.0
        self.consumed_mah = 0.0
        self.energy_j = 0.0
        self.voltage = self.ocv()

    @property
    def remaining(self) -> float:
        return max(0.0, min(1.0, self.charge_mah / self.p.capacity_mah))

    def ocv(self) -> float:
        """Open-circuit pack voltage at the present charge."""
        p = self.p
        return p.n_cells * (p.v_empty + (p.v_charged - p.v_empty) * self.remaining)

    def power(self, thrust_n: float, armed: bool) -> float:
        p = self.p
        f = max(0.0, float(thrust_n))
        induced = f ** 1.5 / math.sqrt(2.0 * RHO * p.disc_area_m2) / p.efficiency
        return p.p_idle_w * (2.0 if armed else 1.0) + (induced if armed else 0.0)

    def step(self, dt: float, thrust_n: float, armed: bool = True):
        P = self.power(thrust_n, armed)
        v0, R = self.ocv(), self.p.r_internal
        disc = v0 * v0 - 4.0 * R * P
        if R > 0 and disc > 0:
            i = (v0 - math.sqrt(disc)) / (2.0 * R)
        elif R > 0:
            i = v0 / (2.0 * R)  # beyond the pack's maximum power: the voltage halves
        else:
            i = P / v0 if v0 > 0 else 0.0
        if self.charge_mah <= 0.0:
            i = 0.0  # flat: nothing more to give (the vehicle has long been warned)
        self.current = i
        self.voltage = max(0.0, v0 - i * R)
        d_mah = min(i * dt / 3.6, self.charge_mah)
        self.charge_mah -= d_mah
        self.consumed_mah += d_mah
        self.energy_j += self.voltage * i * dt

    def time_remaining_s(self) -> float:
        return self.charge_mah * 3.6 / self.current if self.current > 1e-6 else 0.0


def warning_level(remaining: float, low: float, critical: float, emergency: float) -> int:
    """0 ok, 1 low, 2 critical, 3 emergency, by PX4's thresholds (fractions 0..1)."""
    if remaining <= emergency:
        return 3
    if remaining <= critical:
        return 2
    if remaining <= low:
        return 1
    return 0
