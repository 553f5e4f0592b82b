"""The companion on standard interfaces only (MAVLink over UDP + RTP/H.264 video, real
time) against the lockstep zenoh path: position error, effort, exposure → command latency.

    python bench/standard_link.py [--starts 5] [--duration 30] [--paths standard,zenoh]

``--paths`` may also name ``zenoh-rt``: the zenoh path in real time (``sitl run
--realtime``), to tell what real time on this machine costs from what the link does.

Each start k perturbs the seed's start pose as bench/ladder_leader_follow.py does (±0.3 m,
±0.02 rad, seed k: sensor noise too) and flies ``sitl run`` twice: ``--companion-link
standard`` (real time: vehicle and companion joined only by UDP MAVLink and RTP video) and
the default lockstep zenoh path.  Figures over the scoring window of ``summary.json``
(the second half of the flight): position error RMS ‖x_CL − x_CL*‖, orientation RMS, the
effort block (torque RMS, share of samples at a torque limit), and exposure → command
latency p50/p99.

Latency on the standard link is measured by the companion in the autopilot's clock
(TIMESYNC) against exposure times it mapped from the RTP clock; that map is late by the
pipeline's least delay (it cannot be seen from arrivals: docs/REAL_DRONE.md), so the
bench also prints the *true* figure: the companion listens before the vehicle starts, so
pts 0 is the vehicle's first frame, whose exposure (``video.t_first``) the vehicle
reports; the bias is the companion's ``pts0_ap_s`` minus it.  On the lockstep path the
figure is in sim time (the configured vision latency plus the wait for the next tick).

Targets (issue 17): all starts converge; standard position RMS ≤ 1.2× the zenoh path's;
exposure → command p50 / p99 ≤ 40 / 80 ms.  Real time on a shared 2-core machine: the
load (``uptime``) is printed before and after, as the figures depend on it.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import _common  # noqa: F401
import numpy as np

from vtrack import config as scenario


def perturbed_table(seed: int, sets=()):
    """The leader-follow table with bench/ladder_leader_follow.py's perturbed start, and
    ``sets`` ("controller.visibility.enabled=true", ...) applied to every arm alike."""
    rng = np.random.default_rng(seed)
    table, _ = scenario.load_table("leader-follow")
    for kv in sets:
        key, _, val = kv.partition("=")
        *parents, leaf = key.split(".")
        node = table
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = tomllib.loads(f"v = {val}")["v"]
    v = table["vehicle"]
    table["seed"] = seed
    v["initial_position_m"] = [float(x) for x in np.array(v["initial_position_m"]) +
                               rng.uniform(-0.3, 0.3, 3)]
    v["initial_rpy_rad"] = [float(x) for x in np.array(v["initial_rpy_rad"]) +
                            rng.uniform(-0.02, 0.02, 3)]
    return table


def fly(path: str, seed: int, duration: float, root: Path, extra=(), sets=(),
        common=()) -> dict:
    out = root / f"{path}-{seed}"
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(scenario.dumps(perturbed_table(seed, sets)))
    cmd = [sys.executable, "-m", "vtrack.cli", "run", f.name, "--duration", f"{duration:g}",
           "--out", str(out), "--no-progress", "--no-report", *common]
    if path == "standard":
        cmd += ["--companion-link", "standard", *extra]
    elif path == "standard-clock":  # the standard link on a wall-clock grid (as before)
        cmd += ["--companion-link", "standard", "--companion-args", "--pace clock", *extra]
    elif path == "zenoh-rt":  # the zenoh path in real time: what real time alone costs
        cmd += ["--realtime", *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    os.unlink(f.name)
    try:
        s = json.loads((out / "summary.json").read_text())
        c = json.loads((out / "companion.json").read_text())
        v = json.loads((out / "vehicle.json").read_text())
    except (OSError, ValueError):  # (a run that wrote no summary)
        return {"path": path, "seed": seed, "ok": False, "why": p.stderr[-300:]}
    tr, ef = s["tracking"], s["effort"]
    e2c = c.get("exposure_to_command_ms") or {}
    r = {"path": path, "seed": seed, "ok": p.returncode == 0 and not s["diverged"],
         "rc": p.returncode, "wall_s": wall,
         "pos_rms": tr.get("position_error_rms_m"), "ori_rms": tr.get("orientation_error_rms_rad"),
         "torque_rms": ef.get("torque_rms_n_m"),
         "at_limit": ef.get("any_torque_at_limit_fraction"),
         "e2c_p50": e2c.get("p50"), "e2c_p99": e2c.get("p99"), "vision_ok": c.get("vision_ok"),
         "frames": c.get("frames"), "vehicle_rtf": v.get("real_time_factor")}
    sl = c.get("standard_link")
    if sl:
        clk = sl["clock"]
        r["pace"] = sl.get("pace")
        t_first = (v.get("video") or {}).get("t_first")
        pts0 = clk["stream"].get("pts0_ap_s")
        bias_ms = None if t_first is None or pts0 is None else 1e3 * (pts0 - t_first)
        r.update(bias_ms=bias_ms, unc_p50=(clk["uncertainty_ms"] or {}).get("p50"),
                 unc_p99=(clk["uncertainty_ms"] or {}).get("p99"),
                 rtt_p50=(clk["timesync"]["rtt_ms"] or {}).get("p50"),
                 ts_outliers=clk["timesync"].get("outliers"),
                 true_p50=None if bias_ms is None or r["e2c_p50"] is None else r["e2c_p50"] + bias_ms,
                 true_p99=None if bias_ms is None or r["e2c_p99"] is None else r["e2c_p99"] + bias_ms,
                 decode_p50=(sl["video_in"]["decode_ms"] or {}).get("p50"))
    return r


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def fmt(x, f="{:.3f}"):
    return "-" if x is None else f.format(x)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--starts", type=int, default=5)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--paths", default="standard,zenoh")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="real-time paths: sitl run --rt-priority N (SCHED_RR children)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a scenario key for every arm alike (TOML value), e.g. "
                         "controller.visibility.enabled=true; repeatable")
    ap.add_argument("--truth-rate", type=float, default=0.0, metavar="HZ",
                    help="ground truth at this rate on every arm (sitl vehicle --truth-rate; "
                         "default its 50 Hz).  The effort block is computed from it: at 50 Hz "
                         "lockstep samples the torque always 0 ms after a setpoint lands, at "
                         "the bottom of its 250 Hz sawtooth (0.15 N·m where the step-by-step "
                         "RMS is 0.21), real time at random phases; 1000 compares them fairly")
    ap.add_argument("--seeds", help="the starts to fly, e.g. 3 or 1,3 (default "
                                    "0..starts-1)")
    a = ap.parse_args()
    extra = ["--rt-priority", str(a.rt_priority)] if a.rt_priority else []
    common = ["--vehicle-args", f"--truth-rate {a.truth_rate:g}"] if a.truth_rate else []
    print(f"command: python bench/standard_link.py --starts {a.starts} --duration "
          f"{a.duration:g} --paths {a.paths}"
          + (f" --rt-priority {a.rt_priority}" if a.rt_priority else "")
          + "".join(f" --set {kv}" for kv in a.set)
          + (f" --seeds {a.seeds}" if a.seeds else "")
          + (f" --truth-rate {a.truth_rate:g}" if a.truth_rate else "")
          + f" (scheduler: {os.sched_getscheduler(0)}, 0 = normal, 2 = SCHED_RR)")
    print(f"load before: {uptime()}")
    root = Path(tempfile.mkdtemp(prefix="vtrack-standard-"))
    rows = []
    seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else range(a.starts)
    for seed in seeds:
        for path in a.paths.split(","):
            r = fly(path, seed, a.duration, root, extra, a.set, common)
            rows.append(r)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                              for k, v in r.items()}), flush=True)
    print(f"load after: {uptime()}")
    print(f"\nrun folders: {root}")
    print(f"\n{'path':14} {'conv':>5} {'pos RMS m':>10} {'ori RMS':>8} {'τ RMS N·m':>20} "
          f"{'at lim':>7} {'e→c p50/p99 ms (measured)':>26} {'true p50/p99':>14} "
          f"{'vehicle RTF':>11}")
    summ = {}
    for path in a.paths.split(","):
        rs = [r for r in rows if r["path"] == path]
        ok = [r for r in rs if r["ok"]]
        pos = [r["pos_rms"] for r in ok if r["pos_rms"] is not None]
        summ[path] = float(np.mean(pos)) if pos else None
        for r in rs:
            tq = r.get("torque_rms")
            print(f"{path:14} {('yes' if r['ok'] else 'NO'):>5} {fmt(r.get('pos_rms')):>10} "
                  f"{fmt(r.get('ori_rms'), '{:.4f}'):>8} "
                  f"{('-' if not tq else ' '.join(f'{x:.2f}' for x in tq)):>20} "
                  f"{fmt(r.get('at_limit'), '{:.3f}'):>7} "
                  f"{fmt(r.get('e2c_p50'), '{:.1f}') + ' / ' + fmt(r.get('e2c_p99'), '{:.1f}'):>26} "
                  f"{fmt(r.get('true_p50'), '{:.1f}') + ' / ' + fmt(r.get('true_p99'), '{:.1f}'):>14} "
                  f"{fmt(r.get('vehicle_rtf'), '{:.2f}'):>11}")
        print(f"{path:14} {len(ok)}/{len(rs)} converged; mean position RMS {fmt(summ[path])} m")
    if summ.get("standard") and summ.get("zenoh"):
        print(f"\nstandard / zenoh position RMS: {summ['standard'] / summ['zenoh']:.3f} "
              "(target ≤ 1.2)")
    zen = {r["seed"]: r for r in rows if r["path"] == "zenoh" and r.get("torque_rms")}
    for path in a.paths.split(","):
        pair = [(r["torque_rms"], zen[r["seed"]]["torque_rms"]) for r in rows
                if r["path"] == path and path != "zenoh" and r.get("torque_rms")
                and r["seed"] in zen]
        if pair:  # the same start's lockstep flight: τ differs from start to start
            q = np.array([[x[0] / y[0], x[1] / y[1]] for x, y in pair])
            print(f"{path} / zenoh τ RMS, same start, roll / pitch: mean "
                  f"{q[:, 0].mean():.2f} / {q[:, 1].mean():.2f} (range "
                  f"{q.min():.2f}-{q.max():.2f}, {len(pair)} starts)")
    std = [r for r in rows if r["path"] == "standard" and r.get("true_p50") is not None]
    if std:
        print("standard link exposure → command, true (bias-corrected), pooled medians: p50 "
              f"{np.median([r['true_p50'] for r in std]):.1f} ms, p99 "
              f"{np.median([r['true_p99'] for r in std]):.1f} ms (target ≤ 40 / 80); the map's "
              f"bias {np.median([r['bias_ms'] for r in std]):.1f} ms, its measured "
              f"uncertainty p50 {np.median([r['unc_p50'] for r in std]):.1f} ms")


if __name__ == "__main__":
    main()
