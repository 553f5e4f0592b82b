"""The fidelity ladder for leader-following (DESIGN.md), measured from ground truth.

    python bench/ladder_leader_follow.py [--duration 60] [--seeds 5] [--rungs model,vision,sitl]
                                         [--scenario leader-follow|leader-follow-ff]

Rungs: ``model`` (one process, ideal features, (58) exactly at 1 kHz), ``vision``
(the same, R̄ and x̄_h from rendered JPEG frames at 30 Hz through the companion's vision,
20 ms latency, the estimator between frames) and ``sitl`` (``sitl run``: vehicle and
companion as separate processes over zenoh and MAVLink, lockstep, the rate loop in the
vehicle; the follower holds at its start until OFFBOARD is granted, ~1.3 s).  Each seed
perturbs the start (±0.3 m, ±0.02 rad) and the sensor noise.  The SITL rung runs one
seed at a time (its two processes take both cores) and reads ``summary.json``.
Figures after 20 s: RMS and max of ‖x_CL − x_CL*‖ (m) and of the orientation error
‖log(R_L^C R_{L*}^Cᵀ)‖ (rad); a run whose position error exceeds 5 m counts as diverged.
Targets (issue 5): vision within 1.25× of the model rung's position error, orientation
RMS ≤ 0.03 rad, no seed diverging.
"""

import argparse
import dataclasses
import multiprocessing as mp
import time

import _common  # noqa: F401
import numpy as np

from vtrack import config as scenario
from vtrack.geometry.so3 import exp_so3
from vtrack.ladder.model_flight import run_model_flight


def perturbed(sc, seed, body_rate_limit=None):
    if body_rate_limit is not None:
        sc = dataclasses.replace(sc, controller=dataclasses.replace(
            sc.controller, body_rate_limit_rad_s=body_rate_limit))
    rng = np.random.default_rng(seed)
    v = sc.vehicle
    v = dataclasses.replace(v, initial_position_m=list(np.array(v.initial_position_m) +
                                                       rng.uniform(-0.3, 0.3, 3)),
                            initial_rpy_rad=list(np.array(v.initial_rpy_rad) +
                                                 rng.uniform(-0.02, 0.02, 3)))
    return dataclasses.replace(sc, seed=seed, vehicle=v)


def sitl_one(seed, duration, limit, out_root, name="leader-follow", physics_rate=None):
    """One ``sitl run`` of the perturbed scenario; (pos, ori) series after 20 s from its log."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from vtrack.logs.reader import load
    from vtrack.ladder.summary import error_series

    table, _ = scenario.load_table(name)
    base = perturbed(scenario.load(name), seed, limit)
    table["seed"] = seed
    table["vehicle"]["initial_position_m"] = [float(x) for x in base.vehicle.initial_position_m]
    table["vehicle"]["initial_rpy_rad"] = [float(x) for x in base.vehicle.initial_rpy_rad]
    if limit is not None:
        table["controller"]["body_rate_limit_rad_s"] = float(limit)
    if physics_rate:  # the SITL vehicle's physics step only (the model rung stays 1 kHz)
        table["vehicle"]["physics_rate_hz"] = float(physics_rate)
    out = Path(out_root) / f"seed{seed}"
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(scenario.dumps(table))
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "vtrack.cli", "run", f.name, "--duration",
                    f"{duration:g}", "--out", str(out), "--no-progress", "--no-report"],
                   check=False, capture_output=True)
    wall = time.perf_counter() - t0
    truth = [o for _t, o in load(out / "flight.mcap", ["/truth"])["/truth"]]
    t, pos, ori = error_series(truth, base)
    late = t >= 20.0
    summ = __import__("json").loads((out / "summary.json").read_text())
    n = summ["frames"]["processed"]
    vis = summ["vision"]["ok"] / n if n else 0.0
    ef = summ.get("effort") or {}
    lim = ef.get("any_torque_at_limit_fraction")
    return "sitl", seed, pos[late], ori[late], vis, wall, lim


def one(args):
    rung, seed, duration, limit, dscale, name, prate = args
    if rung == "sitl":
        lag = __import__("os").environ.get("VTRACK_LOCKSTEP_LAG", "1")
        return sitl_one(seed, duration, limit,
                        f"/tmp/vtrack-ladder-{name}-{prate or 0:g}-lag{lag}",
                        name, prate)
    sc = perturbed(scenario.load(name), seed, limit)
    t0 = time.perf_counter()
    if rung == "vision" and dscale != 1.0:
        from vtrack.ladder.model_flight import _run_seed
        log = _run_seed(sc, duration, vision=True, d_star_scale=dscale)
    else:
        log = run_model_flight(sc, duration,
                               controller="seed" if rung == "model" else "seed-vision")
    wall = time.perf_counter() - t0
    d = sc.follow.desired_height_m
    x_s = np.array([0.0, 0.0, d])
    late = log.t >= 20.0
    pos = np.array([np.linalg.norm(d * xh + (exp_so3(e) - np.eye(3)) @ x_s)
                    for xh, e in zip(log.xbar_h[late], log.e_theta[late])])
    ori = np.linalg.norm(log.e_theta[late], axis=1)
    vis = float(log.vision_ok.mean()) if log.vision_ok is not None and len(log.vision_ok) else 1.0
    return rung, seed, pos, ori, vis, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--rungs", default="model,vision")
    ap.add_argument("--body-rate-limit", type=float, default=None,
                    help="override controller.body_rate_limit_rad_s (0: the seed's law as "
                         "printed, no clipping of ω_n)")
    ap.add_argument("--d-star-scale", type=float, default=1.0,
                    help="vision rung: the estimator's d* is the reference's times this")
    ap.add_argument("--scenario", default="leader-follow",
                    help="leader-follow (the seed's law) or leader-follow-ff (issue 15)")
    ap.add_argument("--physics-rate", type=float, default=None,
                    help="sitl rung: vehicle.physics_rate_hz (default: the scenario's)")
    ap.add_argument("--lockstep-lag", type=int, choices=(1, 2), default=None,
                    help="sitl rung: the vehicle's --lockstep-lag (handed on as "
                         "VTRACK_LOCKSTEP_LAG; default: the vehicle's, 1)")
    a = ap.parse_args()
    if a.lockstep_lag is not None:
        __import__("os").environ["VTRACK_LOCKSTEP_LAG"] = str(a.lockstep_lag)
    lim = "" if a.d_star_scale == 1.0 else f" --d-star-scale {a.d_star_scale:g}"
    lim += "" if a.scenario == "leader-follow" else f" --scenario {a.scenario}"
    lim += "" if a.body_rate_limit is None else f" --body-rate-limit {a.body_rate_limit:g}"
    lim += "" if a.physics_rate is None else f" --physics-rate {a.physics_rate:g}"
    lim += "" if a.lockstep_lag is None else f" --lockstep-lag {a.lockstep_lag}"
    print(f"command: python bench/ladder_leader_follow.py --duration {a.duration:g} "
          f"--seeds {a.seeds} --rungs {a.rungs}{lim}")
    jobs = [(r, s, a.duration, a.body_rate_limit, a.d_star_scale, a.scenario, None)
            for r in a.rungs.split(",") for s in range(a.seeds) if r != "sitl"]
    with mp.Pool(2) as pool:
        res = pool.map(one, jobs) if jobs else []
    res += [one(("sitl", s, a.duration, a.body_rate_limit, 1.0, a.scenario, a.physics_rate))
            for s in range(a.seeds) if "sitl" in a.rungs.split(",")]
    summary = {}
    for rung in a.rungs.split(","):
        rows = [r for r in res if r[0] == rung]
        print(f"\n{rung} rung ({a.duration:g} s simulated, figures after 20 s):")
        for _, seed, pos, ori, vis, wall, *more in rows:
            div = pos.max() > 5.0
            eff = (f" | torque at a limit {100 * more[0]:.1f} % (summary.json's effort "
                   f"window)" if more and more[0] is not None else "")
            print(f"  seed {seed}: position RMS {np.sqrt(np.mean(pos ** 2)):.3f} m max "
                  f"{pos.max():.3f} m | orientation RMS {np.sqrt(np.mean(ori ** 2)):.4f} rad "
                  f"max {ori.max():.4f} | vision ok {100 * vis:.0f}% | "
                  f"{'DIVERGED' if div else 'ok'} | wall {wall:.0f} s{eff}")
        allpos = np.concatenate([r[2] for r in rows])
        allori = np.concatenate([r[3] for r in rows])
        summary[rung] = (np.sqrt(np.mean(allpos ** 2)), allpos.max(),
                         np.sqrt(np.mean(allori ** 2)), sum(r[2].max() > 5 for r in rows))
        print(f"  all seeds: position RMS {summary[rung][0]:.3f} m, max {summary[rung][1]:.3f}"
              f" m; orientation RMS {summary[rung][2]:.4f} rad; diverged {summary[rung][3]}")
    for rung in ("vision", "sitl"):
        if "model" in summary and rung in summary:
            print(f"\n{rung} / model position RMS = "
                  f"{summary[rung][0] / summary['model'][0]:.2f} (target <= 1.25); {rung} "
                  f"orientation RMS {summary[rung][2]:.4f} rad (target <= 0.03)")


if __name__ == "__main__":
    main()
