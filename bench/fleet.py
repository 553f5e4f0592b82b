"""A fleet in one world (issue 16): the figures of its targets.

    python bench/fleet.py formation [--duration 60]   3 followers with vision, lockstep:
        RTF, each follower's position RMS against the same follower flown alone
    python bench/fleet.py cost [--duration 10] [--max 4] [--lead 1]   wall time per
        simulated second for N = 1..4 followers with vision, lockstep, and how busy the
        fleet process was (--lead 0: every vehicle waits for all, no overlap)
    python bench/fleet.py realtime [--duration 10] [--counts 1,2,4,8,12,16] [--physics-rate HZ]
        camera-less vehicles holding position at 1x in one `sitl fleet` process (and split
        over two): how late the loop fell behind the wall clock (late_max_ms, steps late > 5 ms)
        (--floor: after each run, the platform's floor: a trivial loop with that run's
        period, busy share and scheduling, `part floor`)
    python bench/fleet.py floor [--period-ms 4] [--busy-ms 1] [--rt-priority P]   that loop
    python bench/fleet.py hold [--duration 14] [--rates 1000,500,250]   what a coarser
        physics step costs a camera-less vehicle in accuracy: in-process VehicleSims
        holding, then a 5 m step of the held position at 2 s (+ 2 m up at 6 s), each rate's
        trajectory against the 1 kHz one (position / attitude difference, hold error)
    python bench/fleet.py where [--durations 4,14] [--repeat 1]   where the CPU goes: the
        formation and one `sitl run leader-follow`, each flown for both durations, every
        process's and thread's CPU read from /proc while it runs; the difference of the two
        flights over the difference of their simulated time is the CPU per simulated s with
        start-up removed (per process: its main thread, zenoh's threads, its other Python
        threads: render / vision / recorder), and how idle the box's cores were meanwhile
    python bench/fleet.py layout [--count 4] [--duration 5]   the physics' layout: N
        airframes in one `sitl fleet --clock free` against N `sitl vehicle --clock free`
        processes, simulated seconds per wall second

Every part prints its command line and `uptime` (the machine is shared)."""

import argparse
import copy
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401

from vtrack import config as scn

EXTRA = {"sysid": 4, "desired_offset_m": [-6.0, 0.0], "initial_position_m": [-6.0, 0.0, -8.0],
         "initial_rpy_rad": [0.01, 0.01, 0.0]}  # a 4th follower, 6 m behind the leader


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def fleet_table(followers):
    table, _ = scn.load_table("formation")
    table["followers"] = [copy.deepcopy(f) for f in followers]
    return table


def followers(n):
    table, _ = scn.load_table("formation")
    return (table["followers"] + [EXTRA])[:n]


def run(table, out: Path, duration: float, fleet_args: str = "") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    scen = out / "fleet.toml"
    scen.write_text(scn.dumps(table))
    t0 = time.perf_counter()
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", str(scen), "--duration",
                        f"{duration:g}", "--out", str(out / "run"), "--no-progress",
                        "--no-report", "--fleet-args", fleet_args]
                       + (["--zenoh-config", ZENOH_CONFIG] if ZENOH_CONFIG else []),
                       capture_output=True,
                       text=True)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode not in (0, 3):
        if KEEP:
            import shutil
            shutil.copytree(out, Path(KEEP) / f"failed-{out.name}-{int(time.time())}")
        raise SystemExit(f"sitl run failed ({p.returncode}): {p.stderr[-1500:]}")
    s = json.loads((out / "run" / "summary.json").read_text())
    s["bench_wall_s"] = wall
    # CPU of every process of the run (sitl run, fleet, companions: all reaped
    # descendants), the cost whatever else the machine runs
    s["cpu_s"] = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    try:
        s["fleet_process"] = json.loads((out / "run" / "fleet.json").read_text())
    except (OSError, ValueError):
        s["fleet_process"] = {}
    return s


def rms(s, sysid):
    return s["vehicles"][str(sysid)]["tracking"]["position_error_rms_m"]


def busy_fraction(fp: dict) -> float | None:
    """The fleet process's CPU time over its wall time."""
    if not fp.get("wall_time_s") or fp.get("cpu_time_s") is None:
        return None
    return fp["cpu_time_s"] / fp["wall_time_s"]


def part_formation(a):
    fl = followers(3)
    with tempfile.TemporaryDirectory(prefix="bench-fleet-", dir=a.keep) as d:
        print(f"load before: {uptime()}")
        s = run(fleet_table(fl), Path(d) / "fleet", a.duration)
        print(f"formation, 3 followers, lockstep, {a.duration:g} s: RTF "
              f"{s['real_time_factor']:.2f} (wall {s['wall_time_s']:.1f} s, CPU "
              f"{s['cpu_s'] / s['sim_time_s']:.2f} s per simulated s); fleet diverged: "
              f"{s['fleet']['diverged']}; closest pair {s['separation']['closest_pair']} at "
              f"{s['separation']['closest_m']:.2f} m")
        for f in fl:
            alone = run(fleet_table([f]), Path(d) / f"alone-{f['sysid']}", a.duration)
            r_f, r_1 = rms(s, f["sysid"]), rms(alone, f["sysid"])
            print(f"  vehicle {f['sysid']} (offset {f['desired_offset_m']}): position RMS "
                  f"{r_f:.3f} m in the fleet, {r_1:.3f} m alone (ratio {r_f / r_1:.3f}); "
                  f"orientation RMS "
                  f"{s['vehicles'][str(f['sysid'])]['tracking']['orientation_error_rms_rad']:.4f}"
                  f" rad; alone RTF {alone['real_time_factor']:.2f}, CPU "
                  f"{alone['cpu_s'] / alone['sim_time_s']:.2f} s per simulated s")
        print(f"load after: {uptime()}")


def part_cost(a):
    print(f"sitl fleet --lockstep-lead {a.lead}")
    with tempfile.TemporaryDirectory(prefix="bench-fleet-", dir=a.keep) as d:
        base = None
        for n in range(1, a.max + 1):
            load = uptime()
            s = run(fleet_table(followers(n)), Path(d) / f"n{n}", a.duration,
                    f"--lockstep-lead {a.lead}")
            per = s["wall_time_s"] / s["sim_time_s"]
            cpu = s["cpu_s"] / s["sim_time_s"]
            base = base or (per, cpu)
            b = busy_fraction(s["fleet_process"])
            fcpu = s["fleet_process"].get("cpu_time_s", 0.0) / s["sim_time_s"]
            print(f"N = {n}: {per:.2f} wall s per simulated s ({per / base[0]:.2f}x N = 1), "
                  f"CPU {cpu:.2f} s per simulated s, all processes ({cpu / base[1]:.2f}x), of "
                  f"which the fleet process {fcpu:.2f} (busy {100 * b:.0f} % of its wall "
                  f"time); RTF {s['real_time_factor']:.2f}, worst position RMS "
                  f"{s['fleet']['worst']['position_error_rms_m']:.3f} m   [{load}]")


KEEP = None  # --keep DIR: failed run folders copied there
ZENOH_CONFIG = None  # --zenoh-config FILE, handed to sitl run
FLEET_ARGS = ""  # where: --fleet-args, handed to sitl run (e.g. "--render-threads 1")
SCENARIO = "leader-follow"  # what --count clones; --physics-rate writes a copy (main)


def _fleet_rt(count, duration, first=1, free=False, extra=(), rt=0, nice=0):
    cmd = [sys.executable, "-m", "vtrack.cli", "fleet", "--scenario", SCENARIO,
           "--count", str(count), "--first-sysid", str(first), "--no-camera", "--start",
           "air", "--no-udp", "--duration", f"{duration:g}", "--listen",
           f"tcp/127.0.0.1:{_common_port()}", "--clock", "free" if free else "realtime",
           *(["--rt-priority", str(rt)] if rt else []), *extra]
    # --nice: as sitl run --nice (vtrack.gcs.run._with_nice): a session of its own and its
    # autogroup's nice too (CFS autogroup weighs a task's nice only within its session)
    from vtrack.gcs.run import _with_nice
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=bool(nice),
                            preexec_fn=_with_nice(lambda: None, nice) if nice else None)


def _common_port():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last_json(err: str, prefix: str) -> dict:
    for line in reversed(err.splitlines()):
        if line.startswith(prefix):
            return json.loads(line[len(prefix):])
    raise SystemExit(f"no summary line: {err[-1500:]}")


def part_realtime(a):
    """Camera-less vehicles holding position at 1x: for each N, the world process's
    lateness against the wall clock (p50 / p99 / max of every physics step, ms), the
    steps later than 5 ms, its CPU per vehicle per simulated s, and the load, each
    repeated --repeat times (the box is shared)."""
    print(f"physics {a.physics_rate or 'scenario (1000)'} Hz, --rt-priority {a.rt_priority}, "
          f"nice {a.nice}, "
          f"split over {a.split} process(es), {a.duration:g} s each")
    for n in [int(x) for x in a.counts.split(",")]:
        for rep in range(a.repeat):
            split = a.split
            if n < split:
                continue
            load = uptime()
            shares = [n // split + (1 if i < n % split else 0) for i in range(split)]
            procs, first = [], 1
            for c in shares:
                procs.append(_fleet_rt(c, a.duration, first, rt=a.rt_priority, nice=a.nice))
                first += c
            res = [_last_json(p.communicate()[1], "sitl fleet: ") for p in procs]
            late = max(r["late_max_ms"] for r in res)
            p50 = max(r["late_p50_ms"] for r in res)
            p99 = max(r["late_p99_ms"] for r in res)
            over = sum(r["steps_late_over_5ms"] for r in res)
            cpu = sum(r["cpu_time_s"] for r in res) / (n * a.duration)
            ok = "OK " if late <= 5.0 and min(r["real_time_factor"] for r in res) > 0.99 \
                else "LATE"
            at = max(res, key=lambda r: r["late_max_ms"])["late_max_at_s"]
            print(f"{ok} N = {n:2d} (run {rep + 1}): late p50 {p50:6.2f} p99 {p99:7.2f} max "
                  f"{late:8.2f} ms (at t = {at or 0:.2f} s), steps > 5 ms {over} of "
                  f"{sum(r['steps'] for r in res)}, "
                  f"RTF {min(r['real_time_factor'] for r in res):.3f}, CPU {cpu:.3f} s per "
                  f"vehicle per simulated s   [{load}]", flush=True)
            if a.floor and split == 1:
                # the platform's floor right after, with this run's period and busy share
                r = res[0]
                period = 1e3 / r["physics_rate_hz"]
                busy = min(0.95, r["cpu_time_s"] / r["wall_time_s"]) * period
                load = uptime()
                f = _floor(a.duration, period, busy, a.rt_priority)
                ok = "OK " if f["late_max_ms"] <= 5.0 else "LATE"
                print(f"{ok} floor  (run {rep + 1}): a trivial loop busy {busy:.2f} of every "
                      f"{period:g} ms, {f['runtime']['sched']}: late p50 "
                      f"{f['late_p50_ms']:6.2f} p99 {f['late_p99_ms']:7.2f} max "
                      f"{f['late_max_ms']:8.2f} ms (at t = {f['late_max_at_s'] or 0:.2f} s), "
                      f"steps > 5 ms {f['steps_late_over_5ms']} of {f['steps']}   [{load}]",
                      flush=True)


def part_floor(a):
    """The platform's floor for the real-time row: a trivial loop with the deadline and
    the scheduling of `sitl fleet --clock realtime` (the same period, the same Lateness
    histogram, the same start-up tuning, SCHED_RR at --rt-priority set the same way, the
    same ≤ 1 ms sleeps while ahead) whose only work is spinning --busy-ms of every
    period: how late it falls behind is what the machine alone costs.  Prints the same
    summary line as sitl fleet."""
    from vtrack.vehicle.fleet import Lateness, _realtime_setup

    if a.rt_priority:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(a.rt_priority))
    a.tuning = _realtime_setup(a)
    dt, busy = a.period_ms * 1e-3, a.busy_ms * 1e-3
    late, n = Lateness(), int(round(a.duration / dt))
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for k in range(1, n + 1):
        t_end = time.perf_counter() + busy
        while time.perf_counter() < t_end:  # the "physics step": busy_ms of CPU
            pass
        t = k * dt
        late.add(((time.perf_counter() - wall0) - t) * 1e3, t)
        while (ahead := t - (time.perf_counter() - wall0)) > 0.0:
            time.sleep(min(ahead, 0.001))
    wall = time.perf_counter() - wall0
    print("floor: " + json.dumps({**late.as_dict(), "sim_time_s": n * dt, "wall_time_s": wall,
                                  "real_time_factor": n * dt / wall,
                                  "cpu_time_s": time.process_time() - cpu0,
                                  "busy_ms": a.busy_ms, "period_ms": a.period_ms,
                                  "runtime": a.tuning}), file=sys.stderr)


def _floor(duration, period_ms, busy_ms, rt=0) -> dict:
    p = subprocess.run([sys.executable, __file__, "floor", "--duration", f"{duration:g}",
                        "--period-ms", f"{period_ms:g}", "--busy-ms", f"{busy_ms:.3f}",
                        "--rt-priority", str(rt)], capture_output=True, text=True)
    return _last_json(p.stderr, "floor: ")


def part_hold(a):
    import numpy as np

    from vtrack.geometry.so3 import R_to_rpy
    from vtrack.vehicle.vehicle_sim import VehicleSim

    rates = [float(x) for x in a.rates.split(",")]
    base_sc = scn.load("leader-follow")
    T = 0.004  # compare every 4 ms (a step of every rate)
    traj = {}
    for hz in rates:
        import dataclasses
        sc = dataclasses.replace(base_sc, vehicle=dataclasses.replace(base_sc.vehicle,
                                                                      physics_rate_hz=hz))
        sim = VehicleSim(sc, 1, "air", camera=False)
        x0 = sim.q.x.copy()
        every = int(round(T * hz))
        xs, rpys, errs = [], [], []
        t0 = time.process_time()
        n = int(round(a.duration * hz))
        for k in range(n):
            t = k / hz
            if k == int(round(2.0 * hz)):  # the held position steps 5 m north
                sim.fc.hold_sp = x0 + np.array([5.0, 0.0, 0.0])
            if k == int(round(6.0 * hz)):  # then 2 m up
                sim.fc.hold_sp = x0 + np.array([5.0, 0.0, -2.0])
            if k % every == 0:
                xs.append(sim.q.x.copy())
                rpys.append(R_to_rpy(sim.q.R))
                errs.append((t, np.linalg.norm(sim.q.x - sim.fc.hold_sp)))
            sim.step()
        cpu = (time.process_time() - t0) / a.duration
        traj[hz] = (np.array(xs), np.array(rpys), np.array(errs), cpu)
    ref = max(rates)
    xr, ar, _, _ = traj[ref]
    print(f"hold, then a 5 m step at 2 s and 2 m up at 6 s; {a.duration:g} s; against "
          f"{ref:g} Hz   [{uptime()}]")
    for hz in rates:
        x, att, err, cpu = traj[hz]
        m = min(len(x), len(xr))
        dx = np.linalg.norm(x[:m] - xr[:m], axis=1)
        hold = max(e for t, e in err if t < 2.0)
        settled = max(e for t, e in err if t > a.duration - 2.0)
        da = np.abs(att[:m] - ar[:m]).max(axis=1)
        print(f"  {hz:6g} Hz: position vs {ref:g} Hz RMS {np.sqrt(np.mean(dx ** 2)) * 100:.2f} "
              f"cm, max {dx.max() * 100:.2f} cm; attitude max {np.degrees(da.max()):.3f} deg; "
              f"hold error max {hold * 100:.3f} cm (t < 2 s), {settled * 100:.3f} cm (last 2 s); "
              f"in-process "
              f"CPU {cpu * 1e3:.0f} ms per simulated s")


ZENOH_THREADS = ("rx-", "tx-", "net-", "acc-", "app-", "Watchdog")


class _ThreadCpu:
    """Every thread of a process tree, its CPU seconds (utime + stime) as last read from
    /proc, polled on a thread of this process every ``every`` s until :meth:`stop`: a
    thread's figure is its total when last seen alive (≤ ``every`` s short)."""

    def __init__(self, root_pid: int, every: float = 0.25):
        import threading
        self.root, self.every = root_pid, every
        self.cpu: dict = {}  # (pid, tid) -> (role, comm, cpu s)
        self.tick = os.sysconf("SC_CLK_TCK")
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _tree(self):
        kids: dict = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as f:
                        ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                kids.setdefault(ppid, []).append(int(d))
        out, todo = [], [self.root]
        while todo:
            p = todo.pop()
            out.append(p)
            todo += kids.get(p, [])
        return out

    @staticmethod
    def _role(pid: int) -> str:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            return "?"
        for i, x in enumerate(argv):
            if x == b"vtrack.cli" and i + 1 < len(argv):
                role = argv[i + 1].decode()
                if role == "companion" and b"--sysid" in argv:
                    role += " " + argv[argv.index(b"--sysid") + 1].decode()
                return role
        return "?"

    def _loop(self):
        roles: dict = {}
        while not self._stop.wait(self.every):
            for pid in self._tree():
                role = roles.get(pid) or roles.setdefault(pid, self._role(pid))
                try:
                    tids = os.listdir(f"/proc/{pid}/task")
                except OSError:
                    continue
                for tid in tids:
                    try:
                        with open(f"/proc/{pid}/task/{tid}/stat") as f:
                            st = f.read()
                    except OSError:
                        continue
                    comm = st[st.index("(") + 1:st.rindex(")")]
                    f = st.rsplit(")", 1)[1].split()
                    self.cpu[(pid, int(tid))] = (role, comm,
                                                 (int(f[11]) + int(f[12])) / self.tick)

    def stop(self) -> dict:
        """{role: {"main", "zenoh", "other python", "all"}: CPU s} of the run, and under
        "threads" {role: {thread name: CPU s}} (the threads of one name summed)."""
        self._stop.set()
        self._t.join()
        out: dict = {}
        names: dict = {}
        for (pid, tid), (role, comm, cpu) in self.cpu.items():
            kind = "main" if pid == tid else "zenoh" if comm.startswith(ZENOH_THREADS) \
                else "other python"
            r = out.setdefault(role, {"main": 0.0, "zenoh": 0.0, "other python": 0.0,
                                      "all": 0.0})
            r[kind] += cpu
            r["all"] += cpu
            n = names.setdefault(role, {})
            name = "main" if pid == tid else comm
            n[name] = n.get(name, 0.0) + cpu
        self.threads = names
        return out


def _cpu_idle():
    """(idle + iowait, all) jiffies of the whole machine, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return v[3] + v[4], sum(v[:8])


def _flight_where(table_or_name, out: Path, duration: float) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(table_or_name, dict):
        scen = out / "fleet.toml"
        scen.write_text(scn.dumps(table_or_name))
        scen = str(scen)
    else:
        scen = table_or_name
    i0, a0 = _cpu_idle()
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "run", scen, "--duration",
                          f"{duration:g}", "--out", str(out / "run"), "--no-progress",
                          "--no-report"] + (["--fleet-args", FLEET_ARGS] if FLEET_ARGS else []),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    tc = _ThreadCpu(p.pid)
    err = p.communicate()[1]
    i1, a1 = _cpu_idle()
    per = tc.stop()
    threads = tc.threads  # as polled (not scaled to the exit summaries' totals)
    if p.returncode not in (0, 3):
        raise SystemExit(f"sitl run failed ({p.returncode}): {err[-1500:]}")
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    s = json.loads((out / "run" / "summary.json").read_text())
    # each process's exact total from its own exit summary (the polled figures miss what
    # a thread did after its last reading), split over its threads as the polling saw it
    r = out / "run"
    exact = {}
    for role, f, key in [("fleet", r / "fleet.json", "cpu_time_s"),
                         ("vehicle", r / "vehicle.json", "cpu_s"),
                         ("companion 1", r / "companion.json", "cpu_s")] + \
            [(f"companion {v.name.split('-')[1]}", v / "companion.json", "cpu_s")
             for v in sorted(r.glob("vehicle-*")) if v.is_dir()]:
        if f.is_file():
            exact[role] = float(json.loads(f.read_text())[key])
    allcpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    exact["run"] = allcpu - sum(exact.values())
    for role, cpu in exact.items():
        t = per.setdefault(role, {"main": cpu, "zenoh": 0.0, "other python": 0.0, "all": cpu})
        k = cpu / t["all"] if t["all"] > 0 else 1.0
        for key in ("main", "zenoh", "other python"):
            t[key] *= k
        t["all"] = cpu
    return {"sim": s["sim_time_s"], "wall": s["wall_time_s"], "per": per, "threads": threads,
            "idle": (i1 - i0) / max(1, a1 - a0), "rtf": s["real_time_factor"]}


def part_where(a):
    d1, d2 = (float(x) for x in a.durations.split(","))
    cases = [("formation (3 followers)", fleet_table(followers(3)), "formation"),
             ("a fleet of one follower", fleet_table(followers(1)), "fleet1"),
             ("leader-follow (one sitl run)", "leader-follow", "single")]
    cases = [c for c in cases if c[2] in a.cases.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench-fleet-", dir=a.keep) as d:
        for rep in range(a.repeat):
            for name, what, tag in cases:
                load = uptime()
                # a folder per case: a case must not read another's exit summaries
                short = _flight_where(what, Path(d) / f"{tag}-s{rep}", d1)
                long = _flight_where(what, Path(d) / f"{tag}-l{rep}", d2)
                dt = long["sim"] - short["sim"]
                print(f"{name}: CPU s per simulated s, {d1:g} s and {d2:g} s flights' "
                      f"difference (RTF {long['rtf']:.2f}; the box's cores idle "
                      f"{100 * long['idle']:.0f} % of the long flight)   [{load}]")
                total = 0.0
                for role in sorted(long["per"]):
                    L, S = long["per"][role], short["per"].get(role, {})
                    f = {k: (L[k] - S.get(k, 0.0)) / dt for k in L}
                    total += f["all"]
                    print(f"  {role:12s} {f['all']:.3f}  (main thread {f['main']:.3f}, zenoh "
                          f"{f['zenoh']:.3f}, other Python threads {f['other python']:.3f})")
                print(f"  {'all':12s} {total:.3f}", flush=True)
                if a.threads:  # each thread name, as polled (--threads)
                    for role in sorted(long["threads"]):
                        L, S = long["threads"][role], short["threads"].get(role, {})
                        row = sorted(((L[k] - S.get(k, 0.0)) / dt, k) for k in L)[::-1]
                        print(f"    {role:12s} " + ", ".join(
                            f"{k} {v:.3f}" for v, k in row if abs(v) >= 0.004))


def part_layout(a):
    load = uptime()
    t0 = time.perf_counter()
    p = _fleet_rt(a.count, a.duration, free=True)
    r = _last_json(p.communicate()[1], "sitl fleet: ")
    one = a.duration / (time.perf_counter() - t0)
    print(f"{a.count} airframes in one `sitl fleet --clock free`: {r['real_time_factor']:.2f} "
          f"simulated s per wall s (loop), {one:.2f} with start-up; CPU "
          f"{r['cpu_time_s'] / (a.count * r['sim_time_s']):.3f} s per airframe per simulated s"
          f"   [{load}]")
    load = uptime()
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "vtrack.cli", "vehicle", "--scenario",
                               "leader-follow", "--sysid", str(i + 1), "--no-camera", "--start",
                               "air", "--no-udp", "--duration", f"{a.duration:g}", "--listen",
                               f"tcp/127.0.0.1:{_common_port()}", "--clock", "free"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(a.count)]
    res = [_last_json(p.communicate()[1], "sitl vehicle: ") for p in procs]
    sep = a.duration / (time.perf_counter() - t0)
    print(f"{a.count} `sitl vehicle --clock free` processes: slowest "
          f"{min(x['real_time_factor'] for x in res):.2f} simulated s per wall s (loop), "
          f"{sep:.2f} with start-up; no shared world or clock between them   [{load}]")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("part", choices=("formation", "cost", "realtime", "layout", "hold", "where",
                                     "floor"))
    ap.add_argument("--floor", action="store_true",
                    help="realtime: after each run, the platform's floor (part floor) with "
                         "that run's period, busy share and scheduling")
    ap.add_argument("--period-ms", type=float, default=4.0, help="floor: the loop's period")
    ap.add_argument("--busy-ms", type=float, default=1.0, help="floor: busy ms a period")
    ap.add_argument("--durations", default="4,14", help="where: the two flights, simulated s")
    ap.add_argument("--cases", default="formation,single",
                    help="where: formation, fleet1 (a fleet of one follower), single (one "
                         "sitl run leader-follow), comma-separated")
    ap.add_argument("--fleet-args", default="",
                    help="where: sitl run --fleet-args ARGS (a fleet's own options)")
    ap.add_argument("--threads", action="store_true",
                    help="where: every thread name's CPU too (as /proc showed it)")
    ap.add_argument("--rates", default="1000,500,250", help="hold: physics rates, Hz")
    ap.add_argument("--keep", metavar="DIR", help="formation/cost: copy a failed run here")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="formation/cost: sitl run --zenoh-config FILE (vtrack turns zenoh's "
                         "shared memory off itself in a SCHED_RR/FIFO process: "
                         "vtrack/wire/session.py)")
    ap.add_argument("--duration", type=float)
    ap.add_argument("--max", type=int, default=4)
    ap.add_argument("--lead", type=int, default=1, help="cost: sitl fleet --lockstep-lead")
    ap.add_argument("--counts", default="1,2,4,6,8,12,16")
    ap.add_argument("--count", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=1, help="realtime: runs per N")
    ap.add_argument("--split", type=int, default=1,
                    help="realtime: the N vehicles over this many `sitl fleet` processes")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="P",
                    help="realtime: sitl fleet --rt-priority P (SCHED_RR)")
    ap.add_argument("--nice", type=int, default=0, help="realtime: run sitl fleet at nice N")
    ap.add_argument("--physics-rate", type=float, default=None,
                    help="realtime/layout: vehicle.physics_rate_hz of the cloned scenario")
    a = ap.parse_args()
    global KEEP, ZENOH_CONFIG, FLEET_ARGS
    KEEP = a.keep
    ZENOH_CONFIG = a.zenoh_config
    FLEET_ARGS = a.fleet_args
    if a.physics_rate:
        global SCENARIO
        table, _ = scn.load_table("leader-follow")
        table["vehicle"]["physics_rate_hz"] = float(a.physics_rate)
        f = tempfile.NamedTemporaryFile("w", suffix=".toml", prefix="fleet-", delete=False)
        f.write(scn.dumps(table))
        f.close()
        SCENARIO = f.name
    a.duration = a.duration or {"formation": 60.0, "cost": 10.0, "realtime": 10.0,
                                "layout": 5.0, "hold": 14.0, "where": 0.0,
                                "floor": 10.0}[a.part]
    if a.part != "floor":
        print("command: python bench/fleet.py " + " ".join(sys.argv[1:]))
    os.environ.setdefault("MAVLINK20", "1")
    {"formation": part_formation, "cost": part_cost, "realtime": part_realtime,
     "layout": part_layout, "hold": part_hold, "where": part_where,
     "floor": part_floor}[a.part](a)


if __name__ == "__main__":
    main()
