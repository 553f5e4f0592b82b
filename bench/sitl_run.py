"""``sitl run leader-follow`` for 60 simulated seconds in lockstep: real-time factor and
where the wall time goes, per process and per stage (the exit summaries' ``stages``).

    python bench/sitl_run.py [--duration 60] [--scenario leader-follow]

Target (issue 12): at least 5x real time, the whole pipeline included.  Pipelined
lockstep overlaps the two processes' work (the vehicle integrates period S while the
companion computes S), so a tick takes about (round trip + vehicle work) / 2, where the
round trip is tick put → companion's zenoh rx thread → its main thread → its compute →
ack put → vehicle's rx thread → its main thread.  Measured on a 2-core box at load 3-8
(branch speed9v, per-tick timestamps): the four hand-offs took 0.15-0.5 ms each at the
median, 0.7-1.2 ms in the mean, more than the two computations together.  Printed: the
real-time factor, the CPU per process per simulated second (summary.json ``cpu_s``, the
figure load moves least), the vehicle's flight-loop CPU per thread and each process's
stage timers (wall).
"""

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="leader-follow")
    ap.add_argument("--lockstep-lag", type=int, choices=(1, 2), default=None,
                    help="the vehicle's --lockstep-lag (as VTRACK_LOCKSTEP_LAG)")
    ap.add_argument("--lockstep-frame-lag", type=int, choices=(1, 2), default=None,
                    help="the vehicle's --lockstep-frame-lag (as VTRACK_LOCKSTEP_FRAME_LAG)")
    a = ap.parse_args()
    import os

    extra = ""
    for flag, env in (("lockstep_lag", "VTRACK_LOCKSTEP_LAG"),
                      ("lockstep_frame_lag", "VTRACK_LOCKSTEP_FRAME_LAG")):
        if getattr(a, flag) is not None:
            os.environ[env] = str(getattr(a, flag))  # sitl run hands it on to its vehicle
            extra += f" --{flag.replace('_', '-')} {getattr(a, flag)}"
    print(f"command: python bench/sitl_run.py --duration {a.duration:g} --scenario {a.scenario}"
          f"{extra}")
    out = Path(tempfile.mkdtemp(prefix="vtrack-bench-")) / "run"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", a.scenario, "--duration",
                        f"{a.duration:g}", "--out", str(out), "--no-progress", "--no-report"],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_all = ru.ru_utime + ru.ru_stime
    if p.returncode != 0:
        print(p.stdout, p.stderr, sep="\n")
        sys.exit(1)
    s = json.loads((out / "summary.json").read_text())
    print(f"\nsimulated {s['sim_time_s']:.1f} s; flight wall time {s['wall_time_s']:.1f} s "
          f"(real-time factor {s['real_time_factor']:.2f}, target >= 5); the whole command "
          f"with start-up and report-less summary {wall:.1f} s")
    tr = s["tracking"]
    print(f"tracking after {tr['window_s'][0]:g} s: position RMS {tr['position_error_rms_m']:.3f} "
          f"m, orientation RMS {tr['orientation_error_rms_rad']:.4f} rad; frames "
          f"{s['frames']}; vision latency ms {s['vision']['latency_ms']}")
    ef = s.get("effort") or {}
    if ef:
        rms = ", ".join(f"{v:.3f}" for v in ef["torque_rms_n_m"])
        sc = ", ".join(f"{v:.1f}" for v in ef["torque_sign_changes_per_s"])
        print(f"effort over {ef['window_s'][0]:g}-{ef['window_s'][1]:g} s: any torque at a limit "
              f"{100 * ef['any_torque_at_limit_fraction']:.1f} % of samples; torque RMS "
              f"{rms} N·m; sign changes {sc} per s")
    print(f"CPU of the whole command, every process (user+sys): {cpu_all:.1f} s = "
          f"{cpu_all / s['sim_time_s'] * 1e3:.0f} ms per simulated second; 2 cores bound the "
          f"real-time factor by {2 * s['sim_time_s'] / cpu_all:.2f}")
    cpu = s.get("cpu_s") or {}
    if cpu:
        sim = s["sim_time_s"]
        per = {k: (1e3 * v / sim if v is not None else None) for k, v in cpu.items()}
        print("CPU per process, ms per simulated second: " + ", ".join(
            f"{k} {v:.0f}" for k, v in per.items() if v is not None)
            + " (sitl_run: in flight; sitl_run_summary: reading flight.mcap after it)")
        st0 = s.get("startup_cpu_s") or {}
        if any(v is not None for v in st0.values()):
            # of those, before the clock left step 0 (scene, imports, the t = 0 commands)
            print(f"start-up (before the clock ran): {s.get('startup_wall_s') or 0:.1f} s wall; "
                  "CPU " + ", ".join(f"{k} {v:.2f} s" for k, v in st0.items() if v is not None)
                  + "; in flight, ms per simulated second: " + ", ".join(
                      f"{k} {1e3 * (cpu[k] - v) / sim:.0f}" for k, v in st0.items()
                      if v is not None and cpu.get(k) is not None))
    for name in ("vehicle", "companion"):
        d = json.loads((out / f"{name}.json").read_text())
        st = d.get("stages", {})
        total = sum(v["s"] for v in st.values())
        print(f"\n{name}: stages (wall s, share of the flight's wall time, per call)")
        for k, v in sorted(st.items(), key=lambda kv: -kv[1]["s"]):
            print(f"  {k:36s} {v['s']:7.2f} s  {100 * v['s'] / s['wall_time_s']:5.1f} %  "
                  f"{1e3 * v['s'] / max(1, v['n']):8.3f} ms x {v['n']}")
        print(f"  {'(sum)':36s} {total:7.2f} s")
        th = d.get("thread_cpu_s")
        if th:
            print("  flight loop CPU per thread, ms per simulated second: " + ", ".join(
                f"{k} {1e3 * v / s['sim_time_s']:.0f}" for k, v in th.items()
                if v >= 0.005 * s["sim_time_s"]))
        if "cpu_s" in d:
            print(f"  process CPU (all threads, user+sys): {d['cpu_s']:.2f} s = "
                  f"{d['cpu_s'] / s['sim_time_s'] * 1e3:.0f} ms per simulated second "
                  "(less sensitive to the machine's load than the wall time)")
    sizes = {f.name: f.stat().st_size for f in out.iterdir() if f.is_file()}
    print(f"\nrun folder {out}: flight.mcap {sizes.get('flight.mcap', 0) / 1e6:.1f} MB, "
          f"flight.tlog {sizes.get('flight.tlog', 0) / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
