"""``sitl sweep leader-follow --seeds 8 --jobs 2`` against the same 8 runs one after
another (``--jobs 1``), in the same invocation (issue 16 target: ≤ 0.6×).

    python bench/sweep_parallel.py [--seeds 8] [--duration 60]

Both sweeps run the same grid (same perturbed starts); the figure is the ratio of their
wall times, printed with each sweep's median position RMS (the runs are lockstep, so the
two sweeps' figures must agree exactly)."""

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import _common  # noqa: F401


def sweep(out: Path, seeds: int, duration: float, jobs: int) -> dict:
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "vtrack.cli", "sweep", "leader-follow", "--seeds",
                    str(seeds), "--duration", f"{duration:g}", "--jobs", str(jobs), "--out",
                    str(out)], check=True, capture_output=True)
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    s = json.loads((out / "sweep.json").read_text())
    # every process of the sweep (pool workers, their sitl runs' vehicles and companions):
    # what the grid cost, whatever else the machine ran meanwhile
    s["cpu_s"] = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return s


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--duration", type=float, default=60.0)
    a = ap.parse_args()
    print(f"command: python bench/sweep_parallel.py --seeds {a.seeds} --duration {a.duration:g}")
    print(f"load before: {uptime()}", flush=True)
    with tempfile.TemporaryDirectory() as d:
        one = sweep(Path(d) / "j1", a.seeds, a.duration, 1)
        print(f"load after --jobs 1: {uptime()}", flush=True)
        two = sweep(Path(d) / "j2", a.seeds, a.duration, 2)
        print(f"load after --jobs 2: {uptime()}", flush=True)
    for name, s in (("--jobs 1", one), ("--jobs 2", two)):
        pos = sorted(r["position_rms_m"] for r in s["runs"] if r.get("position_rms_m") is not None)
        print(f"{name}: {len(s['runs'])} runs in {s['wall_time_s']:.1f} s wall, "
              f"{s['cpu_s']:.1f} CPU s ({s['cpu_s'] / s['wall_time_s']:.2f} cores busy); "
              f"position RMS "
              f"per run {', '.join(f'{p:.3f}' for p in pos)} m")
    print(f"wall time --jobs 2 / --jobs 1 = {two['wall_time_s'] / one['wall_time_s']:.2f} "
          "(target <= 0.6)")


if __name__ == "__main__":
    main()
