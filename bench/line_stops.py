"""What holds the error on the lines with stops (issue 15, roa10-roa11; docs/REACQUIRE.md).

    python bench/line_stops.py [--duration 24] [--scenario leader-follow-ff]
                               [--paths 'line stops,line stops straight,...'] [--every 1.0]
                               [--roa10] [--observer A,B[,G]] [--recovery N] [--fade-up A]
                               [--observer-drift TAU]
                               [--accel-max A] [--accel-gate C] [--fade-confident A]
                               [--yaw-lever L] [--drift-gate C]
                               [--fade-mismatch FULL,ZERO] [--seed S] [--rung model|vision]
                               [--plain]

The model rung (ideal frames, the companion's loss rules, the ff+ options of the sweep:
``--position-error-limit 0.05 --reacquire --visibility --limit-speed 1.0 --search-after 0.3
--fade-mismatch 0.2,0.6``; ``--roa10`` adds controller.visibility's ``leader_motion =
"estimate"`` and ``leader_speed_max_m_s = 1``; ``--observer``, ``--recovery``,
``--fade-up`` the roa11 feed-forward keys; ``--rung vision`` renders the frames through the
companion's vision), one start (5 m, yaw π, no lateral offset or tilt), per path:
the position error ‖x_CL − x_CL*‖ per ``--every`` s beside the leader's speed, the
feed-forward's weight c and ‖v̂_L − v_L‖, and the window's RMS/max ([0.6 T, T]) split into
"the leader moving at constant velocity for ≥ 3 s" and the rest (the stops and the
re-starts).  The paths are region_of_attraction.PATHS': the step paths (the staircase,
whose leader turns in place by 90° during each stop at 0.6 rad/s since roa11; ``line stops
hold``, the same holding its heading and turning at the re-start in no time; the straight
line: the leader's velocity jumps 0.8 → 0 m/s in no time), and the same as a real ground
vehicle drives them (``... real``): ±``ACCEL`` m/s² ramps into and out of each stop and,
on the staircase, the 90° turn made in place during the stop at ≤ 0.6 rad/s (sampled
every 0.1 s as timed waypoints that creep 0.1 mm/s in the heading while stopped, so the
waypoint model's heading is the turning one).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import region_of_attraction as roa  # noqa: E402

ACCEL, V, real_path = roa.ACCEL, roa.V, roa.real_path  # the "... real" paths: roa.PATHS


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=24.0)
    ap.add_argument("--scenario", default="leader-follow-ff")
    ap.add_argument("--paths", default="line stops,line stops hold,line stops real,"
                    "line stops straight,line stops straight real")
    ap.add_argument("--every", type=float, default=1.0)
    ap.add_argument("--plain", action="store_true", help="without the ff+ options")
    ap.add_argument("--roa10", action="store_true", help="also controller.visibility's "
                    "leader_motion = estimate and leader_speed_max_m_s = 1 (the roa10 keys)")
    ap.add_argument("--observer", default=None, metavar="ALPHA,BETA[,GAMMA]",
                    help="controller.feedforward_velocity_observer (roa11)")
    ap.add_argument("--recovery", type=int, default=None, metavar="N",
                    help="controller.feedforward_recovery_frames (roa11)")
    ap.add_argument("--fade-up", type=float, default=None, metavar="A",
                    help="controller.feedforward_fade_up_m_s2 (roa11)")
    ap.add_argument("--observer-drift", type=float, default=None, metavar="TAU",
                    help="controller.feedforward_observer_drift_s (roa12)")
    ap.add_argument("--accel-max", type=float, default=None, metavar="A",
                    help="controller.leader_accel_max_m_s2 (roa13)")
    ap.add_argument("--accel-gate", type=float, default=None, metavar="C",
                    help="controller.feedforward_accel_gate (roa13)")
    ap.add_argument("--fade-confident", type=float, default=None, metavar="A",
                    help="controller.feedforward_fade_confident_m_s2 (roa13)")
    ap.add_argument("--drift-gate", type=float, default=None, metavar="C",
                    help="controller.feedforward_observer_drift_gate (roa13)")
    ap.add_argument("--yaw-lever", type=float, default=None, metavar="L",
                    help="controller.feedforward_mismatch_yaw_lever_m (roa13)")
    ap.add_argument("--fade-mismatch", default=None, metavar="FULL,ZERO",
                    help="controller.feedforward_fade_mismatch_m_s instead of ff+'s 0.2,0.6")
    ap.add_argument("--seed", type=int, default=0, help="the start's perturbation (0: none)")
    ap.add_argument("--rung", choices=("model", "vision"), default="model",
                    help="vision: rendered frames through the companion's vision (slow)")
    a = ap.parse_args()
    print(f"command: python bench/line_stops.py --duration {a.duration:g} --scenario "
          f"{a.scenario} --paths '{a.paths}' --every {a.every:g}{' --plain' if a.plain else ''}"
          + (" --roa10" if a.roa10 else "")
          + "".join(f" --{k.replace('_', '-')} {v}" for k, v in
                    (("observer", a.observer), ("recovery", a.recovery),
                     ("fade_up", a.fade_up), ("fade_mismatch", a.fade_mismatch),
                     ("observer_drift", a.observer_drift), ("accel_max", a.accel_max),
                     ("accel_gate", a.accel_gate), ("fade_confident", a.fade_confident),
                     ("yaw_lever", a.yaw_lever), ("drift_gate", a.drift_gate))
                    if v is not None)
          + (f" --seed {a.seed}" if a.seed else "")
          + (f" --rung {a.rung}" if a.rung != "model" else ""))
    roa.args_scenario[0] = a.scenario
    roa.args_scenario[1] = None if a.plain else 0.05
    roa.args_scenario[2] = {"loss": True, "reacquire": not a.plain, "visibility": not a.plain,
                            "limit_speed": None if a.plain else 1.0,
                            "search_after": None if a.plain else 0.3,
                            "fade_mismatch": None if a.plain else
                            [float(x) for x in (a.fade_mismatch or "0.2,0.6").split(",")],
                            "settle_law": None, "fade_down": None, "limiter": None,
                            "vis_margin": None,
                            "leader_motion": "estimate" if a.roa10 else None,
                            "leader_speed_max": 1.0 if a.roa10 else None,
                            "fade_up": a.fade_up, "recovery": a.recovery,
                            "observer_drift": a.observer_drift,
                            "accel_max": a.accel_max, "accel_gate": a.accel_gate,
                            "fade_confident": a.fade_confident, "yaw_lever": a.yaw_lever,
                            "drift_gate": a.drift_gate,
                            "observer": None if a.observer is None else
                            [float(x) for x in a.observer.split(",")]}
    for name in a.paths.split(","):
        _args, cls, rms, wall, _r = roa._one((a.rung, name, 5.0, 0.0, math.pi, 0.0,
                                              a.duration, a.seed))
        log, sc = roa.LAST["log"], roa.LAST["sc"]
        d = sc.follow.desired_height_m
        x_s = np.array([0.0, 0.0, d])
        pos = np.array([np.linalg.norm(d * xh + (roa.exp_so3(e) - np.eye(3)) @ x_s)
                        for xh, e in zip(log.xbar_h, log.e_theta)])
        eth = np.linalg.norm(log.e_theta, axis=1)
        t = log.t
        vL = np.gradient(log.x_L[:, :2], t, axis=0)
        spd = np.linalg.norm(vL, axis=1)
        ff = log.feedforward
        c = ff[:, 0] if ff is not None and len(ff) == len(t) else np.full(len(t), np.nan)
        verr = (np.linalg.norm(ff[:, 1:4] - ff[:, 4:7], axis=1)
                if ff is not None and len(ff) == len(t) else np.full(len(t), np.nan))
        print(f"\n{name}: {cls}, window RMS {rms:.3f} m, {wall:.0f} s wall")
        print("   t    |v_L|  pos err  |e_θ|   c    |v̂−v|")
        for tk in np.arange(0.0, a.duration + 1e-9, a.every):
            i = int(np.argmin(np.abs(t - tk)))
            print(f"  {t[i]:5.1f}  {spd[i]:4.2f}  {pos[i]:6.3f}  {eth[i]:6.3f}  "
                  f"{c[i]:4.2f}  {verr[i]:5.3f}")
        win = t >= 0.6 * a.duration
        # steady: the leader's velocity constant (within 0.02 m/s) for the 3 s before
        steady = np.zeros(len(t), bool)
        for i in range(len(t)):
            j = t >= t[i] - 3.0
            j &= t <= t[i]
            steady[i] = t[i] >= 3.0 and np.ptp(vL[j], axis=0).max() < 0.02
        for lab, m in (("steady", win & steady), ("stops/re-starts", win & ~steady)):
            if m.any():
                print(f"  window, {lab}: {m.sum() / win.sum():.0%} of it, RMS "
                      f"{np.sqrt(np.mean(pos[m] ** 2)):.3f} m, max {pos[m].max():.3f} m")


if __name__ == "__main__":
    main()
