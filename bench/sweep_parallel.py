"""``sitl sweep leader-follow --seeds 8 --jobs 2`` against the same 8 runs one after
another (``--jobs 1``), in the same invocation (issue 16 target: ≤ 0.6×).

    python bench/sweep_parallel.py [--seeds 8] [--duration 60]
    python bench/sweep_parallel.py --startup [--delays 0.5,1,1.5,2]   what the start-up of
        each run waits for zenoh: a session that connects to a peer not listening yet (sitl
        run and the companion connect while the vehicle still imports) reaches it only at
        its next retry (vtrack.wire.session.CONNECT_RETRY), every process of the run idle
        meanwhile; printed for each delay of the listener, with the retry's period capped
        at 100 ms (vtrack's) and at 1 s (until turn 10)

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


def startup(delays) -> None:
    import socket
    import time

    import vtrack.wire.session as ses

    for cap in (ses.CONNECT_RETRY["period_max_ms"], 1000):
        retry = dict(ses.CONNECT_RETRY, period_max_ms=cap)
        late = []
        for delay in delays:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
            old, ses.CONNECT_RETRY = ses.CONNECT_RETRY, retry
            try:
                t0 = time.perf_counter()
                c = ses.open_session(connect=[ep])
                time.sleep(max(0.0, delay - (time.perf_counter() - t0)))
                t_listen = time.perf_counter()
                v = ses.open_session([ep])
                while not list(c.info.peers_zid()):
                    time.sleep(0.002)
                late.append(time.perf_counter() - t_listen)
                c.close()
                v.close()
            finally:
                ses.CONNECT_RETRY = old
        print(f"connect retry capped at {cap} ms: the peer reached "
              + ", ".join(f"{x:.3f}" for x in late) + " s after it listened (listening "
              + ", ".join(f"{d:g}" for d in delays) + " s after the connect)", flush=True)


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--startup", action="store_true", help="the connect retry's wait only")
    ap.add_argument("--delays", default="0.5,1,1.5,2", help="--startup: listener delays, s")
    a = ap.parse_args()
    if a.startup:
        print(f"command: python bench/sweep_parallel.py --startup --delays {a.delays}   "
              f"[{uptime()}]")
        startup([float(x) for x in a.delays.split(",")])
        return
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
