"""CPU of one simulated vehicle per simulated second, in-process (no zenoh, no camera):
what `sitl vehicle` spends in VehicleSim per lockstep period, with the companion's
traffic replayed (its SET_MESSAGE_INTERVAL requests of ODOMETRY and the gimbal status at
the control rate, then SET_ATTITUDE_TARGET body rates + GIMBAL_MANAGER_SET_ATTITUDE each
control period, as vtrack/companion/commands.py packs them).

    python bench/vehicle_step.py [--duration 20] [--rate 1000] [--profile]

Per control period (--period, default 4 ms = the companion's 250 Hz): the shell's tick
emit(), the setpoints received, then the period's physics steps (step() with its own
emit()), and the 50 Hz truth JSON.  Prints CPU ms per simulated second by part (thread CPU time), and a digest
of the final state (the same digest before and after a change = bit-identical numbers).
"""

import argparse
import cProfile
import dataclasses
import hashlib
import math
import os
import pstats
import struct
import time

# one OpenBLAS thread, as every child of `sitl run` has (run_support._child_env): with
# its pool the printed process CPU counted the pool's threads too, and under --profile a
# 3×3 product took ~1 ms (turn 12)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import _common  # noqa: E402,F401

from vtrack import config as scenario  # noqa: E402
from vtrack.wire.mav import Codec, mavlink as A  # noqa: E402
from vtrack.vehicle.vehicle_sim import VehicleSim  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=None, help="physics_rate_hz (default: the scenario's)")
    ap.add_argument("--period", type=float, default=0.004)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--hold", action="store_true",
                    help="no setpoints: the vehicle holds position (the fleet bench's case)")
    ap.add_argument("--repeat", type=int, default=3, help="runs; the least CPU is printed")
    a = ap.parse_args()
    print(f"command: python bench/vehicle_step.py --duration {a.duration:g} --period {a.period:g}"
          + (f" --rate {a.rate:g}" if a.rate else "") + (" --profile" if a.profile else "") + (" --hold" if a.hold else ""))
    best = None
    for _ in range(a.repeat):
        r = one_run(a)
        if best is None or r[0] < best[0]:
            best = r
    cpu, T, sim, steps, npk, parts, pr = best
    print(f"simulated {T:.2f} s at {1 / sim.dt:g} Hz physics, {steps} steps a period; mode "
          f"{sim.fc.mode_name()}, {npk} packets; CPU {cpu:.2f} s = {1e3 * cpu / T:.1f} ms per "
          f"simulated second (least of {a.repeat} runs)")
    for k, v in parts.items():
        print(f"  {k:12s} {1e3 * v / T:7.1f} ms per simulated s")
    st = sim.q
    blob = struct.pack("<18d4d", *st.x, *st.v, *st.R.ravel(), *st.w, sim.g.pan, sim.g.tilt,
                       sim.fc.battery.charge_mah, sim.u1)
    print("state digest", hashlib.sha1(blob).hexdigest()[:16], "x", st.x.tolist())
    print("packets digest", sim.packets_digest, "(every packet sent, in order)")
    if a.profile:
        pstats.Stats(pr).sort_stats("tottime").print_stats(35)


def one_run(a):
    sc = scenario.load("leader-follow")
    if a.rate:
        sc = dataclasses.replace(sc, vehicle=dataclasses.replace(sc.vehicle,
                                                                 physics_rate_hz=a.rate))
    sim = VehicleSim(sc, start="air", camera=False)
    gcs = Codec(255, 190)
    hover = sim.qp.mass * sim.qp.gravity / sim.qp.thrust_max

    def setpoints(t):
        r = [0.05 * math.sin(2.0 * t), 0.05 * math.cos(1.3 * t), 0.1 * math.sin(0.7 * t)]
        m1 = A.MAVLink_set_attitude_target_message(
            int(t * 1e3), 1, 1, A.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0, 0, 0],
            *r, hover)
        m2 = A.MAVLink_gimbal_manager_set_attitude_message(
            1, 1, 0, 0, [math.nan] * 4, 0.0, 0.2 * math.sin(t), 0.1 * math.cos(t))
        return gcs.pack(m1) + gcs.pack(m2)

    # the companion's SET_MESSAGE_INTERVAL requests (companion/core.py): ODOMETRY and the
    # gimbal's attitude status at its control rate, 1 / period
    for mid in (A.MAVLINK_MSG_ID_ODOMETRY, A.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS):
        sim.receive(gcs.pack(A.MAVLink_command_long_message(
            1, 1, A.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, a.period * 1e6, 0, 0, 0, 0, 0)))
    if not a.hold:
        sim.receive(setpoints(0.0))
        sim.receive(gcs.pack(A.MAVLink_command_long_message(
            1, 1, A.MAV_CMD_DO_SET_MODE, 0, A.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0,
            0)))
    steps = max(1, int(round(a.period / sim.dt)))
    truth_every = int(round(1.0 / (50.0 * sim.dt)))
    n_ticks = int(round(a.duration / a.period))
    parts = {"tick emit": 0.0, "receive": 0.0, "step": 0.0, "truth json": 0.0}
    npk = 0
    digest = hashlib.sha1()  # of every packet the vehicle sent, in order

    def run():
        nonlocal npk
        pc = time.thread_time  # CPU of this thread: the box is shared
        for _ in range(n_ticks):
            t0 = pc()
            tel = sim.emit()
            npk += len(tel)
            digest.update(b"".join(tel))
            t1 = pc()
            if not a.hold:
                sim.receive(setpoints(sim.t))
            t2 = pc()
            tj = 0.0
            for _ in range(steps):
                out, _fr = sim.step()
                npk += len(out)
                digest.update(b"".join(out))
                if sim.k % truth_every == 0:
                    t4 = pc()
                    sim.truth_json()
                    tj += pc() - t4
            t3 = pc()
            parts["tick emit"] += t1 - t0
            parts["receive"] += t2 - t1
            parts["step"] += t3 - t2 - tj
            parts["truth json"] += tj

    c0 = time.process_time()
    pr = None
    if a.profile:
        pr = cProfile.Profile()
        pr.runcall(run)
    else:
        run()
    cpu = time.process_time() - c0
    sim.packets_digest = digest.hexdigest()[:16]
    return cpu, sim.t, sim, steps, npk, parts, pr


if __name__ == "__main__":
    main()
