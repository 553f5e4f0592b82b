"""Helpers shared by the bench scripts (run from the repository root)."""

import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def percentile(xs, q):
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(q / 100.0 * (len(xs) - 1)))))
    return xs[k]


def timed(fn, n, warmup=5):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def report(name, seconds, unit_scale=1e3, unit="ms"):
    med = statistics.median(seconds) * unit_scale
    p99 = percentile(seconds, 99) * unit_scale
    print(f"{name:<44} median {med:7.3f} {unit}   p99 {p99:7.3f} {unit}   (n={len(seconds)})")
    return med
