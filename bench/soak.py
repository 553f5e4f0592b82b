"""Soak (issue 13): ``sitl run leader-follow --realtime`` for a long time; RSS of every
process, real-time factor and vision latency sampled over time, first vs last window.

    python bench/soak.py --duration 1800              # 30 min, windows of 10 min
    python bench/soak.py --duration 3600 --window 600 # the issue's hour
    python bench/soak.py --duration 120 --window 30   # a quick look

Starts ``sitl run SCENARIO --realtime --duration D --port P --no-progress --no-report``
and, every ``--sample`` wall seconds, records:

- RSS (``/proc``, via psutil) of ``sitl run`` and each of its descendants (vehicle,
  companion), by command name;
- the vehicle's sim time, from its ``truth`` samples on zenoh (its clock); the real-time
  factor of a window is Δsim / Δwall;
- the companion's ``companion/state`` (10 Hz): ``estimator_age_s`` — sim time since the
  exposure of the last frame whose vision result the estimator took — is the vision
  latency as the controller sees it (exposure → result in use; it includes transport and
  the phase of the 30 Hz camera, ~17 ms on average), and ``frames``/``vision_ok``, the
  frames the companion processed (a vision that slowed down would process fewer);
- the size of the run folder's ``flight.mcap`` (the recorder writes it; it lives on disk,
  not in RSS, unless the recorder buffers) and the machine's load average.

Prints a line per sample, then, for the first and the last ``--window`` wall seconds:
RTF, vision age median / p90, frames processed per second, load; RSS of each process at
the end of the first window (after warm-up) and at the end, and growth; and the run's own
summary.json (vision latency_ms p50/p90/p99 of the whole run).  Targets: RSS growth
≤ 5 %, RTF and vision latency first vs last window within 10 %.  Exit status 1 if the run
failed or a target was missed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # (puts the repository on sys.path)
import psutil

from vtrack.wire import keys
from vtrack.wire.session import open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_name(p: psutil.Process) -> str:
    """``run``, ``vehicle``, ``companion`` (the vtrack.cli sub-command) or the exe name."""
    try:
        cmd = p.cmdline()
    except psutil.Error:
        return "?"
    for i, a in enumerate(cmd):
        if a == "vtrack.cli" and i + 1 < len(cmd):
            return cmd[i + 1]
        if a.endswith("/sitl") and i + 1 < len(cmd):
            return cmd[i + 1]
    return os.path.basename(cmd[0]) if cmd else "?"


def rss_tree(root: psutil.Process) -> dict:
    """{name: RSS kB} of ``root`` and its descendants (same names summed)."""
    out: dict = {}
    try:
        procs = [root] + root.children(recursive=True)
    except psutil.Error:
        return out
    for p in procs:
        try:
            n = proc_name(p)
            out[n] = out.get(n, 0) + p.memory_info().rss // 1024
        except psutil.Error:
            pass
    return out


class Watch:
    """What the zenoh subscribers saw (callbacks append under a lock)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.sim_t = None          # latest truth t (s)
        self.ages: list = []       # (wall, estimator_age_s) of each state
        self.state = None          # latest companion state

    def on_truth(self, s):
        try:
            t = float(json.loads(s.payload.to_bytes())["t"])
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            self.sim_t = t

    def on_state(self, s):
        try:
            st = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        now = time.monotonic()
        with self.lock:
            self.state = st
            a = st.get("estimator_age_s")
            if isinstance(a, (int, float)) and math.isfinite(a):
                self.ages.append((now, float(a)))


def pct(xs, q):
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def window(samples, ages, t0, t1):
    """Figures of the samples with wall in [t0, t1]."""
    ss = [s for s in samples if t0 - 1.0 <= s["wall"] <= t1 + 1.0 and s["sim_t"] is not None
          and s["rss"]]
    ag = [a for w, a in ages if t0 <= w <= t1]
    out = {"from_s": t0, "to_s": t1, "n": len(ss)}
    if len(ss) >= 2:
        a, b = ss[0], ss[-1]
        dw = b["wall"] - a["wall"]
        out["rtf"] = (b["sim_t"] - a["sim_t"]) / dw if dw > 0 else None
        out["frames_per_s"] = ((b["frames"] - a["frames"]) / dw
                               if dw > 0 and None not in (a["frames"], b["frames"]) else None)
        out["vision_ok_per_s"] = ((b["vision_ok"] - a["vision_ok"]) / dw
                                  if dw > 0 and None not in (a["vision_ok"], b["vision_ok"])
                                  else None)
        out["load1"] = statistics.mean(s["load1"] for s in ss)
        out["rss_end_kB"] = b["rss"]
    out["vision_age_ms_p50"] = None if not ag else 1e3 * statistics.median(ag)
    out["vision_age_ms_p90"] = None if not ag else 1e3 * pct(ag, 90)
    out["vision_age_n"] = len(ag)
    return out


def rel(a, b):
    return None if a in (None, 0) or b is None else (b - a) / a


def fmt(x, f="{:.3f}"):
    return "—" if x is None else f.format(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=1800.0, help="sim seconds (= wall at 1x)")
    ap.add_argument("--window", type=float, default=600.0, help="first/last window, wall s")
    ap.add_argument("--sample", type=float, default=10.0, help="wall seconds between samples")
    ap.add_argument("--scenario", default="leader-follow")
    ap.add_argument("--out", help="run folder (default: a fresh temporary one)")
    ap.add_argument("--json", help="write every sample and the figures here")
    ap.add_argument("--run-args", default="",
                    help="extra `sitl run` options, e.g. \"--companion-args '--vehicle-timeout "
                    "30'\" (a loaded box stalls real-time processes for seconds)")
    a = ap.parse_args(argv)
    cmd_line = "python bench/soak.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    print(f"command: {cmd_line}")
    print(f"load at start: {os.getloadavg()}; uptime: "
          f"{subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="vtrack-soak-")) / "run"
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(_common.ROOT)}
    log = open(out.parent / "sitl_run.log" if not a.out else Path(str(out) + ".log"), "w")
    run = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "run", a.scenario, "--realtime",
                            "--duration", f"{a.duration:g}", "--port", str(port), "--out",
                            str(out), "--no-progress", "--no-report",
                            *shlex.split(a.run_args)],
                           env=env, stdout=log, stderr=subprocess.STDOUT)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # still stop the run (finally)
    root = psutil.Process(run.pid)
    w = Watch()
    samples: list = []
    status = 0
    session = None
    try:
        for _ in range(600):  # the vehicle's zenoh session comes up within seconds
            try:
                session = open_session(connect=[f"tcp/127.0.0.1:{port}"])
                break
            except Exception:  # noqa: BLE001  (not listening yet)
                if run.poll() is not None:
                    break
                time.sleep(0.5)
        if session is None:
            print("soak: could not connect to the vehicle's zenoh session", file=sys.stderr)
            return 1
        subs = [session.declare_subscriber(keys.key("truth", 1), w.on_truth),  # noqa: F841
                session.declare_subscriber(keys.key("companion/state", 1), w.on_state)]
        wall0 = time.monotonic()
        next_t = wall0
        print(f"{'wall s':>7} {'sim s':>8} {'RTF':>6} {'age ms':>7} {'mode':>10} {'load':>5} "
              f"{'mcap MB':>8}  RSS MB")
        last = None
        while run.poll() is None:
            next_t += a.sample
            time.sleep(max(0.0, next_t - time.monotonic()))
            now = time.monotonic()
            with w.lock:
                sim_t, st = w.sim_t, w.state
                recent = [x for t, x in w.ages if t > now - a.sample]
            mcap = out / "flight.mcap"
            rss = rss_tree(root)
            if run.poll() is not None:
                break  # the run ended while sampling: its RSS is gone
            s = {"wall": now - wall0, "sim_t": sim_t, "rss": rss,
                 "load1": os.getloadavg()[0],
                 "mcap_MB": mcap.stat().st_size / 1e6 if mcap.exists() else 0.0,
                 "mode": (st or {}).get("mode"), "frames": (st or {}).get("frames"),
                 "vision_ok": (st or {}).get("vision_ok")}
            samples.append(s)
            rtf = None
            if last is not None and None not in (last["sim_t"], sim_t):
                rtf = (sim_t - last["sim_t"]) / (s["wall"] - last["wall"])
            last = s
            age = 1e3 * statistics.median(recent) if recent else None
            print(f"{s['wall']:7.0f} {fmt(sim_t, '{:8.1f}'):>8} {fmt(rtf):>6} "
                  f"{fmt(age, '{:.1f}'):>7} {str(s['mode']):>10} {s['load1']:5.2f} "
                  f"{s['mcap_MB']:8.1f}  " + ", ".join(
                      f"{n} {v / 1024:.1f}" for n, v in sorted(s["rss"].items())), flush=True)
        rc = run.wait()
        # the flight: the samples while the vehicle ran (not sitl run's summary after it)
        flight = [x for x in samples if "vehicle" in x["rss"]]
        print(f"flight sampled {len(flight)} of {len(samples)} samples (the rest: sitl run "
              "writing its summary)")
        samples = flight
        total = samples[-1]["wall"] if samples else 0.0
        with w.lock:
            ages = [(t - wall0, x) for t, x in w.ages]
        win = min(a.window, total / 2)
        first = window(samples, ages, 0.0, win)
        lastw = window(samples, ages, total - win, total)
        print(f"\nsitl run exit status {rc}; sampled {total:.0f} wall s "
              f"({total / 60:.1f} min), {len(samples)} samples, {len(ages)} companion states; "
              f"windows of {win:.0f} s; load at end: {os.getloadavg()}")
        ok = rc == 0
        for name, f in (("first", first), ("last", lastw)):
            print(f"{name:5s} window {f['from_s']:6.0f}-{f['to_s']:6.0f} s: RTF "
                  f"{fmt(f.get('rtf'), '{:.4f}')}, vision age p50 "
                  f"{fmt(f['vision_age_ms_p50'], '{:.1f}')} ms p90 "
                  f"{fmt(f['vision_age_ms_p90'], '{:.1f}')} ms (n={f['vision_age_n']}), "
                  f"frames processed {fmt(f.get('frames_per_s'), '{:.2f}')}/s "
                  f"(vision ok {fmt(f.get('vision_ok_per_s'), '{:.2f}')}/s), "
                  f"load1 {fmt(f.get('load1'), '{:.2f}')}")
        d_rtf = rel(first.get("rtf"), lastw.get("rtf"))
        d_age = rel(first["vision_age_ms_p50"], lastw["vision_age_ms_p50"])
        print(f"RTF change last vs first {fmt(d_rtf and 100 * d_rtf, '{:+.2f}')} %, vision age "
              f"p50 change {fmt(d_age and 100 * d_age, '{:+.1f}')} % (target: within ±10 %)")
        ok &= d_rtf is not None and abs(d_rtf) <= 0.10
        ok &= d_age is not None and abs(d_age) <= 0.10
        # the follow held: the companion "following" in every sample after the take-over
        # (the first 10 simulated s: reference, follow, OFFBOARD; by sim time, since the
        # start-up before the clock runs can itself take 10 wall s on a loaded box)
        later = [x for x in samples if x.get("sim_t") is not None and x["sim_t"] > 10.0]
        modes: dict = {}
        for x in later:
            modes[str(x["mode"])] = modes.get(str(x["mode"]), 0) + 1
        held = bool(later) and all(x["mode"] == "following" for x in later)
        print(f"follow held: {'yes' if held else 'NO'} (companion mode in the {len(later)} "
              f"samples after 10 simulated s: {modes})")
        ok &= held
        r0, r1 = first.get("rss_end_kB") or {}, lastw.get("rss_end_kB") or {}
        rs = samples[0]["rss"] if samples else {}
        for n in sorted(set(r0) | set(r1)):
            g = rel(r0.get(n), r1.get(n))
            print(f"RSS {n:10s} start {fmt(rs.get(n) and rs[n] / 1024, '{:.1f}')} MB, end of "
                  f"first window {fmt(r0.get(n) and r0[n] / 1024, '{:.1f}')} MB, end "
                  f"{fmt(r1.get(n) and r1[n] / 1024, '{:.1f}')} MB: growth "
                  f"{fmt(g and 100 * g, '{:+.2f}')} % (target ≤ 5 %)")
            ok &= g is not None and g <= 0.05
        if samples:
            print(f"flight.mcap {samples[-1]['mcap_MB']:.1f} MB on disk at the end")
        sj = out / "summary.json"
        if sj.exists():
            sm = json.loads(sj.read_text())
            print(f"run summary: sim {sm.get('sim_time_s')} s, RTF "
                  f"{fmt(sm.get('real_time_factor'), '{:.4f}')}, vision latency_ms "
                  f"{sm.get('vision', {}).get('latency_ms')}, exposure_to_command_ms "
                  f"{sm.get('vision', {}).get('exposure_to_command_ms')}, frames "
                  f"{sm.get('frames')}, stop_reason {sm.get('stop_reason')!r}, diverged "
                  f"{sm.get('diverged')}, tracking {sm.get('tracking')}, realtime "
                  f"{sm.get('realtime')}")
            ok &= not sm.get("diverged", True)
        print(f"run folder {out}")
        if a.json:
            Path(a.json).write_text(json.dumps({"command": cmd_line, "samples": samples,
                                                "first": first, "last": lastw}, indent=1))
        status = 0 if ok else 1
        print("targets: " + ("met" if ok else "NOT met"))
    finally:
        if session is not None:
            session.close()
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
            try:
                run.wait(30)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait()
        log.close()
    return status


if __name__ == "__main__":
    sys.exit(main())
