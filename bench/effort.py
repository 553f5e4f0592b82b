"""Control effort, model rung against SITL rung (issue 12), for the same scenario and seed.

    python bench/effort.py [--duration 60] [--seeds 1,2] [--rungs model,vision,sitl]
                           [--perturb] [--window 20] [--out /tmp/vtrack-effort]

Rungs: ``model`` (one process, ideal features, (58) exactly at 1 kHz; deterministic, so it
runs once per start), ``vision`` (the same with the companion's vision and estimator on
rendered frames, in-process) and ``sitl`` (``sitl run``, lockstep: vehicle and companion
as separate processes, the rate loop in the vehicle; one seed at a time, it takes both
cores).  ``--seed`` sets ``sitl run --seed`` (the sensor noise); ``--perturb`` also moves
the start as bench/ladder_leader_follow.py does (±0.3 m, ±0.02 rad), for every rung.

Figures after ``--window`` s (vtrack.ladder.summary.effort, from the applied u1, τ):
share of samples with any torque at ±torque_max and per input, torque RMS per axis (N·m),
sign changes per second per torque axis, and the tracking figures (position and
orientation RMS); then SITL / model ratios and the issue's targets:
any torque at a limit ≤ 1 %; torque RMS per axis ≤ max(0.2 N·m, 3 × the model's);
position RMS ≤ 1.05 × the model's; orientation RMS ≤ 0.03 rad; none diverged.
Sampling: SITL /truth at 50 Hz, the model and vision logs at the camera rate (30 Hz), so
sign changes per second are only comparable within a rung.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401
import numpy as np

from vtrack import config as scenario
from vtrack.geometry.so3 import exp_so3
from vtrack.ladder.summary import effort, effort_from_series, error_series

TARGET_AT_LIMIT = 0.01
TARGET_RMS_FLOOR, TARGET_RMS_FACTOR = 0.2, 3.0
TARGET_POS_RATIO, TARGET_ORI = 1.05, 0.03


def scenario_for(seed, perturb):
    sc = scenario.load("leader-follow")
    if perturb:
        from ladder_leader_follow import perturbed
        return perturbed(sc, seed)
    import dataclasses
    return dataclasses.replace(sc, seed=seed)


def in_process(rung, sc, duration, window):
    from vtrack.ladder.model_flight import run_model_flight
    t0 = time.perf_counter()
    log = run_model_flight(sc, duration, controller="seed" if rung == "model" else "seed-vision")
    wall = time.perf_counter() - t0
    d = sc.follow.desired_height_m
    x_s = np.array([0.0, 0.0, d])
    late = log.t >= window
    pos = np.array([np.linalg.norm(d * xh + (exp_so3(e) - np.eye(3)) @ x_s)
                    for xh, e in zip(log.xbar_h[late], log.e_theta[late])])
    ori = np.linalg.norm(log.e_theta[late], axis=1)
    eff = effort_from_series(log.t, log.u1, log.tau, sc, t_from=window)
    return {"effort": eff, "pos": pos, "ori": ori, "wall": wall}


def sitl(sc, seed, duration, window, out_root, physics_rate=None):
    from vtrack.logs.reader import load
    table, _ = scenario.load_table("leader-follow")
    table["seed"] = seed
    table["vehicle"]["initial_position_m"] = [float(x) for x in sc.vehicle.initial_position_m]
    table["vehicle"]["initial_rpy_rad"] = [float(x) for x in sc.vehicle.initial_rpy_rad]
    if physics_rate:  # the SITL vehicle's physics step only (the model rung stays 1 kHz)
        table["vehicle"]["physics_rate_hz"] = float(physics_rate)
    out = Path(out_root) / f"seed{seed}"
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(scenario.dumps(table))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", f.name, "--duration",
                        f"{duration:g}", "--seed", str(seed), "--out", str(out),
                        "--no-progress", "--no-report"], check=False, capture_output=True,
                       text=True)
    wall = time.perf_counter() - t0
    truth = [o for _t, o in load(out / "flight.mcap", ["/truth"])["/truth"]]
    t, pos, ori = error_series(truth, sc)
    late = t >= window
    summ = json.loads((out / "summary.json").read_text())
    return {"effort": effort(truth, sc, t_from=window), "pos": pos[late], "ori": ori[late],
            "wall": wall, "exit": p.returncode, "diverged": summ.get("diverged"),
            "rtf": summ.get("real_time_factor"), "out": str(out)}


def rms(x):
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def line(name, r):
    e = r["effort"]
    lim = e["at_limit_fraction"]
    div = bool(r.get("diverged")) or (len(r["pos"]) and r["pos"].max() > 5.0)
    return (f"  {name:<7} any τ at limit {100 * e['any_torque_at_limit_fraction']:6.2f} % "
            f"(u1 {100 * lim['u1']:.1f}, τx {100 * lim['tau_x']:.1f}, τy {100 * lim['tau_y']:.1f},"
            f" τz {100 * lim['tau_z']:.1f}) | τ RMS "
            + " / ".join(f"{v:.4f}" for v in e["torque_rms_n_m"]) + " N·m | sign changes/s "
            + " / ".join(f"{v:.1f}" for v in (e["torque_sign_changes_per_s"] or [])) +
            f" | pos RMS {rms(r['pos']):.3f} m | ori RMS {rms(r['ori']):.4f} rad"
            f" | {'DIVERGED' if div else 'ok'} | wall {r['wall']:.0f} s"
            + (f" (RTF {r['rtf']:.2f}, exit {r['exit']})" if "rtf" in r else ""))


def verdict(model, sitl_r):
    em, es = model["effort"], sitl_r["effort"]
    checks = []
    checks.append(("any torque at a limit ≤ 1 %", es["any_torque_at_limit_fraction"],
                   es["any_torque_at_limit_fraction"] <= TARGET_AT_LIMIT))
    for i, ax in enumerate("xyz"):
        bound = max(TARGET_RMS_FLOOR, TARGET_RMS_FACTOR * em["torque_rms_n_m"][i])
        v = es["torque_rms_n_m"][i]
        checks.append((f"τ{ax} RMS ≤ {bound:.3g} N·m (ratio to model {v / max(em['torque_rms_n_m'][i], 1e-12):.3g}×)",
                       v, v <= bound))
    ratio = rms(sitl_r["pos"]) / rms(model["pos"])
    checks.append(("position RMS ≤ 1.05 × model", ratio, ratio <= TARGET_POS_RATIO))
    o = rms(sitl_r["ori"])
    checks.append(("orientation RMS ≤ 0.03 rad", o, o <= TARGET_ORI))
    div = bool(sitl_r.get("diverged")) or sitl_r["pos"].max() > 5.0
    checks.append(("not diverged", float(div), not div))
    return checks


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seeds", default="1", help="comma-separated seeds (default 1)")
    ap.add_argument("--rungs", default="model,sitl")
    ap.add_argument("--perturb", action="store_true")
    ap.add_argument("--window", type=float, default=20.0, help="figures after this (s)")
    ap.add_argument("--out", default="/tmp/vtrack-effort")
    ap.add_argument("--physics-rate", type=float, default=None,
                    help="sitl rung: vehicle.physics_rate_hz (default: the scenario's)")
    a = ap.parse_args()
    rungs = a.rungs.split(",")
    print(f"command: python bench/effort.py --duration {a.duration:g} --seeds {a.seeds} "
          f"--rungs {a.rungs}{' --perturb' if a.perturb else ''} --window {a.window:g}"
          + (f" --physics-rate {a.physics_rate:g}" if a.physics_rate else ""))
    ok_all = True
    for seed in (int(s) for s in a.seeds.split(",")):
        sc = scenario_for(seed, a.perturb)
        res = {}
        for rung in rungs:
            res[rung] = (sitl(sc, seed, a.duration, a.window, a.out, a.physics_rate)
                         if rung == "sitl" else
                         in_process(rung, sc, a.duration, a.window))
        print(f"\nseed {seed}{' (perturbed start)' if a.perturb else ''}, "
              f"{a.duration:g} s simulated, figures after {a.window:g} s:")
        for rung in rungs:
            print(line(rung, res[rung]))
        if "model" in res and "sitl" in res:
            print("  targets, SITL against the model:")
            for name, v, ok in verdict(res["model"], res["sitl"]):
                ok_all &= ok
                print(f"    {'PASS' if ok else 'FAIL'}  {name}: {v:.4g}")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
