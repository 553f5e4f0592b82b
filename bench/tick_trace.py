"""Where a lockstep tick goes: ``sitl run`` with ``$VTRACK_TICK_TRACE`` (per-tick
timestamps in the vehicle and the companion, vtrack/wire/ticktrace.py), then the
critical cycle's hand-offs (h1: tick put → the companion's main thread has it; h2: ack
put → the vehicle's), the companion's compute C and the vehicle's V, per tick, median /
mean / p90 in ms.  The period is ≈ (h1 + C + h2 + V) / 2 when the round trip dominates.

    python bench/tick_trace.py [--duration 30] [--scenario leader-follow]
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401
import numpy as np

from vtrack.wire.ticktrace import breakdown, load


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--scenario", default="leader-follow")
    a = ap.parse_args()
    print(f"command: python bench/tick_trace.py --duration {a.duration:g} --scenario "
          f"{a.scenario}; load {os.getloadavg()[0]:.1f}")
    d = Path(tempfile.mkdtemp(prefix="vtrack-trace-"))
    env = dict(os.environ, VTRACK_TICK_TRACE=str(d / "trace"))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", a.scenario, "--duration",
                        f"{a.duration:g}", "--out", str(d / "run"), "--no-progress",
                        "--no-report"], env=env, capture_output=True, text=True)
    if p.returncode != 0:
        print(p.stdout, p.stderr, sep="\n")
        sys.exit(1)
    print(f"wall {time.perf_counter() - t0:.1f} s; load after {os.getloadavg()[0]:.1f}")
    V, C = load(str(d / "trace"))
    rows = breakdown(V, C)
    print(f"{len(rows[0][1])} ticks, ms per tick:  median    mean     p90")
    for name, xs in rows:
        x = np.asarray(xs, dtype=float) / 1e6
        if len(x):
            print(f"  {name:44s} {np.median(x):7.3f} {x.mean():7.3f} "
                  f"{np.percentile(x, 90):7.3f}")
    busy_c = np.mean([C[s]["wait0"] > V[s]["put0"] for s in C if s > 25 and s in V])
    print(f"ticks at which the companion was still busy when the tick was put: {busy_c:.2f}")


if __name__ == "__main__":
    main()
