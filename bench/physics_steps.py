"""Physics steps per second for one vehicle (target: at least 10,000 steps/s).

    python bench/physics_steps.py [--seconds 20]

Prints steps/s for the rigid-body step alone (RK4 of (1)-(4) with renormalisation) and
for step + gimbal + the vehicle's position and rate loops, as the model flight runs it.
"""

import argparse
import time

import _common  # noqa: F401  (sets sys.path)
import numpy as np

from vtrack import config as scenario
from vtrack.vehicle.flight_control.control import RateController, position_control
from vtrack.vehicle.physics.from_scenario import gimbal_params, initial_state, quad_params
from vtrack.vehicle.physics.gimbal import gimbal_step
from vtrack.vehicle.physics.quadrotor import step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    args = ap.parse_args()
    sc = scenario.load("leader-follow")
    p, gp = quad_params(sc), gimbal_params(sc)
    dt = 1.0 / sc.vehicle.physics_rate_hz
    n = int(args.seconds / dt)
    q, g = initial_state(sc)
    u1, tau = -p.mass * p.gravity, np.array([0.01, -0.02, 0.005])
    t0 = time.perf_counter()
    for _ in range(n):
        q = step(q, u1, tau, dt, p)
    physics = n / (time.perf_counter() - t0)

    q, g = initial_state(sc)
    rate = RateController(p.inertia)
    x_sp = q.x + np.array([0.0, 0.0, -5.0])
    t0 = time.perf_counter()
    for _ in range(n):
        u1, w_n = position_control(q.x, q.R @ q.v, q.R, x_sp, np.zeros(3), 0.0, p.mass,
                                   p.gravity, p.thrust_max)
        tau = rate.torque(w_n, q.w, q.v, dt)
        q = step(q, u1, tau, dt, p)
        g = gimbal_step(g, 0.1, -0.1, dt, gp)
    loop = n / (time.perf_counter() - t0)
    print("command: python bench/physics_steps.py --seconds", args.seconds)
    print(f"physics step alone          {physics:10,.0f} steps/s  ({physics * dt:6.1f}x real time at "
          f"{sc.vehicle.physics_rate_hz:g} Hz)   target >= 10,000")
    print(f"step + gimbal + pos/rate FC {loop:10,.0f} steps/s  ({loop * dt:6.1f}x real time)")


if __name__ == "__main__":
    main()
