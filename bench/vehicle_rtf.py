"""Real-time factor of `sitl vehicle` free-running, camera on and off.

    python bench/vehicle_rtf.py [--duration 20]

Each run is a real `sitl vehicle --clock free` process (zenoh session open, no UDP), in
the air over the leader (`--start air`) so every frame renders the pattern; the figure
is the process's own sim-time / wall-time over the run.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import _common

ROOT = _common.ROOT


def run(extra, duration):
    with tempfile.TemporaryDirectory() as d:
        stats = os.path.join(d, "s.json")
        port = 17700 + os.getpid() % 200
        cmd = [sys.executable, "-m", "vtrack.cli", "vehicle", "--clock", "free", "--no-udp",
               "--start", "air", "--duration", str(duration), "--listen",
               f"tcp/127.0.0.1:{port}", "--stats-out", stats, *extra]
        subprocess.run(cmd, check=True, capture_output=True, env=dict(os.environ,
                       PYTHONPATH=str(ROOT)), timeout=600)
        with open(stats) as f:
            return json.load(f)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    a = ap.parse_args()
    print(f"command: python bench/vehicle_rtf.py --duration {a.duration:g}")
    off = run(["--no-camera"], a.duration)
    on = run([], a.duration)
    for name, s in (("camera off", off), ("camera on (30 Hz, 640x480 mono JPEG)", on)):
        print(f"{name:<40} real-time factor {s['real_time_factor']:6.2f}x   "
              f"({s['sim_time_s']:.0f} s sim in {s['wall_time_s']:.2f} s; "
              f"{s['mavlink_out']} MAVLink packets, {s['frames']} frames); CPU "
              f"{1e3 * s['cpu_s'] / s['sim_time_s']:.0f} ms per simulated s (all threads)")
    print(f"camera cost: {(on['wall_time_s'] - off['wall_time_s']) / max(on['frames'], 1) * 1e3:.2f} "
          "ms per frame (render + encode + publish)")


if __name__ == "__main__":
    main()
