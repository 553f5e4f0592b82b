"""``sitl run --realtime`` against lockstep, the same perturbed starts (issue 12).

    python bench/realtime.py [--starts 5] [--duration 20] [--arms lockstep,realtime,nice]
                             [--repeat 1]

Arms: ``lockstep`` (the default ``sitl run``), ``realtime`` (``--realtime``), ``nice``
(``--realtime --nice -10``: the vehicle's and companion's session groups weighted as
``nice -10``, which needs root or CAP_SYS_NICE), ``rt`` (``--realtime --rt-priority 10``:
both in the kernel's SCHED_RR class, as ``chrt -r 10``), ``standard`` (``--companion-link
standard``, real time over UDP MAVLink + RTP video).  Start k perturbs the seed's start
pose as bench/ladder_leader_follow.py does (bench/standard_link.py ``perturbed_table``).

Per flight: converged (not diverged), position RMS over the scoring window of
summary.json, the real-time block of summary.json (exposure → command in wall ms
p50/p99, control-period lateness p99/max, periods skipped).  Per arm: converged starts,
the median over starts of the RMS ratio to lockstep of the same start, and the medians
of the latency figures.  Targets (issue 12): all converge, RMS ≤ 1.1× lockstep,
exposure → command p50/p99 ≤ 10/25 ms.  The load (``uptime``) is printed before and
after each flight: real time on a shared machine depends on it.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401
import numpy as np

from standard_link import perturbed_table, uptime
from vtrack import config as scenario

ARMS = {"lockstep": [], "realtime": ["--realtime"], "nice": ["--realtime", "--nice", "-10"],
        "rt": ["--realtime", "--rt-priority", "10"],
        "standard": ["--companion-link", "standard"],
        "standard-rt": ["--companion-link", "standard", "--rt-priority", "10"]}


def load1() -> float:
    return os.getloadavg()[0]


def overridden(table: dict, sets: list) -> dict:
    """``--set section.key=VALUE`` (VALUE as TOML: 0.05, true, "x") on a scenario table."""
    import tomllib

    for item in sets:
        path, _, val = item.partition("=")
        *secs, key = path.split(".")
        d = table
        for sec in secs:
            d = d.setdefault(sec, {})
        d[key] = tomllib.loads(f"v = {val}")["v"]
    return table


def fly(arm: str, seed: int, duration: float, root: Path, rep: int, sets=(),
        rt_priority: int = 10) -> dict:
    out = root / f"{arm}-{seed}-{rep}"
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(scenario.dumps(overridden(perturbed_table(seed), list(sets))))
    cmd = [sys.executable, "-m", "vtrack.cli", "run", f.name, "--duration", f"{duration:g}",
           "--out", str(out), "--no-progress", "--no-report"] + [
               str(rt_priority) if x == "10" and ARMS[arm][i - 1] == "--rt-priority" else x
               for i, x in enumerate(ARMS[arm])]
    la0 = load1()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    os.unlink(f.name)
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return {"arm": arm, "seed": seed, "ok": False, "why": p.stderr[-300:]}
    rt = s.get("realtime") or {}
    e2c = rt.get("exposure_to_command_wall_ms") or {}
    late = rt.get("control_late_ms") or {}
    return {"arm": arm, "seed": seed, "rep": rep, "ok": not s["diverged"], "rc": p.returncode,
            "wall_s": round(wall, 1), "load": [round(la0, 1), round(load1(), 1)],
            "pos_rms": s["tracking"].get("position_error_rms_m"),
            "e2c_p50": e2c.get("p50"), "e2c_p99": e2c.get("p99"),
            "e2c_sim_p50": (s["vision"]["exposure_to_command_ms"] or {}).get("p50"),
            "late_p99": late.get("p99"), "late_max": late.get("max"),
            "skipped": rt.get("control_periods_skipped"),
            "stalls50": rt.get("control_stalls_over_50ms"),
            "frames_dropped": s["frames"]["dropped"]}


def med(xs):
    xs = [x for x in xs if x is not None]
    return None if not xs else float(np.median(xs))


def fmt(x, f="{:.1f}"):
    return "-" if x is None else f.format(x)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--starts", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--arms", default="lockstep,realtime,rt")
    ap.add_argument("--repeat", type=int, default=1, help="flights per start and arm")
    ap.add_argument("--seeds", help="comma-separated starts to fly (default 0..starts-1)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override for every flight, e.g. "
                    "controller.reacquire.enabled=true (repeatable)")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="the SCHED_RR priority of the rt arms (default 10)")
    a = ap.parse_args()
    arms = a.arms.split(",")
    bad = [x for x in arms if x not in ARMS]
    if bad:
        sys.exit(f"bench/realtime.py: unknown arm(s) {bad}; choose from {sorted(ARMS)}")
    print("command: python bench/realtime.py " + " ".join(sys.argv[1:]))
    print(f"load before: {uptime()}")
    root = Path(tempfile.mkdtemp(prefix="vtrack-realtime-"))
    rows = []
    seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else range(a.starts)
    for seed in seeds:
        for rep in range(a.repeat):
            for arm in arms:
                r = fly(arm, seed, a.duration, root, rep, a.set, a.rt_priority)
                rows.append(r)
                print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                  for k, v in r.items()}), flush=True)
    print(f"load after: {uptime()}")
    print(f"run folders: {root}\n")
    lock = {r["seed"]: r["pos_rms"] for r in rows if r["arm"] == "lockstep" and r["ok"]}
    print(f"{'arm':9} {'conv':>6} {'RMS/lockstep':>13} {'e→c wall p50/p99 ms':>20} "
          f"{'late p99/max ms':>16} {'skipped':>8} {'load1':>6}")
    for arm in arms:
        rs = [r for r in rows if r["arm"] == arm]
        ok = [r for r in rs if r["ok"]]
        ratio = [r["pos_rms"] / lock[r["seed"]] for r in ok
                 if r.get("pos_rms") is not None and lock.get(r["seed"])]
        print(f"{arm:9} {len(ok):>2}/{len(rs):<3} {fmt(med(ratio), '{:.3f}'):>13} "
              f"{fmt(med(r.get('e2c_p50') for r in rs)) + ' / ' + fmt(med(r.get('e2c_p99') for r in rs)):>20} "
              f"{fmt(med(r.get('late_p99') for r in rs)) + ' / ' + fmt(med(r.get('late_max') for r in rs)):>16} "
              f"{fmt(med(r.get('skipped') for r in rs), '{:.0f}'):>8} "
              f"{fmt(med(np.mean(r['load']) for r in rs if 'load' in r)):>6}")
    print("(medians over starts; RMS ratio per start against that start's lockstep flight; "
          "targets: all converge, ≤ 1.1, ≤ 10 / 25 ms)")


if __name__ == "__main__":
    main()
