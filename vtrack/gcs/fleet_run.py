"""``sitl run FLEET_SCENARIO``: a fleet end to end (a scenario with ``[[followers]]``).

One ``sitl fleet`` process (every airframe in one world, one clock: vtrack/vehicle/fleet.py)
and one ``sitl companion`` per follower, all over one zenoh endpoint; this process is the
ground station of every vehicle (a ``GroundStation`` per sysid on one session) and, in
lockstep, a lockstep client of each (its acks carry ``"until"``, as in
:mod:`vtrack.gcs.run`: it answers a vehicle only when the slowest vehicle's clock reaches
the step it promised, and stops listening to the vehicles' telemetry and clocks after
its last scheduled command: the progress line then reads the 50 Hz ground truth).  The scenario's ``[[run.steps]]`` are issued to every vehicle at
their simulated times, ``{run_dir}`` being that vehicle's folder.

The run folder::

    scenario.toml  fleet.log  fleet.json  summary.json  report.png
    vehicle-<sysid>/  scenario.toml (the follower's own, complete)  reference.png/.yaml
                      flight.mcap  flight.tlog  companion.log  companion.json
                      vehicle.json  summary.json (a one-follower run's, docs/LOGS.md)

``summary.json`` holds ``vehicles`` (one block per sysid: that follower's summary),
``fleet`` (the worst of them: largest position and orientation RMS and which vehicle,
diverged if any did) and ``separation`` (the smallest distance between any two followers,
and an event whenever a pair came closer than the scenario's ``min_separation_m``,
checked by the fleet process at 50 Hz of simulated time).  Exit status as
:mod:`vtrack.gcs.run`: 0, 1 (an error), 3 (a follower diverged), 130 (interrupted).
"""

from __future__ import annotations

import json
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from vtrack.gcs.run_support import (_KeepAlive, _preexec, finish,
                                    _summary, _truth_t, _write_atomic, install_stop_handlers)

__all__ = ["fly_fleet", "fleet_summary"]

FOREVER = 2 ** 53


def _stop(children: dict, timeout: float = 15.0, hurry=lambda: False):
    """SIGINT the companions first (they close their logs), then the fleet; wait, kill."""
    order = [n for n in children if n != "fleet"] + ["fleet"]
    for n in order:
        p = children.get(n)
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout
    for n in order:
        p = children.get(n)
        while p is not None and p.poll() is None:
            if hurry() or time.monotonic() > deadline:
                p.kill()
                p.wait()
                break
            time.sleep(0.02)


def fly_fleet(a, table: dict, sc, scen_path: Path, run_dir: Path, progress) -> int:
    """Fly the fleet scenario ``sc`` (its raw ``table``) into ``run_dir``."""
    import zenoh

    from vtrack import config as scn
    from vtrack.config.fleet import follower_scenarios
    from vtrack.gcs.cli import build_parser as gcs_parser
    from vtrack.gcs.cli import run_command
    from vtrack.gcs.client import GcsError, GroundStation
    from vtrack.gcs.run import _children_setup, _reference, _with_nice, _with_rt
    from vtrack.wire import keys
    from vtrack.wire.lockstep import BadSample, holder_ack_due, parse_tick
    from vtrack.wire.session import SessionError, open_session

    followers = follower_scenarios(table, str(scen_path))
    vdirs, vscen = {}, {}
    for sysid, fsc in followers:
        d = run_dir / f"vehicle-{sysid}"
        d.mkdir(exist_ok=True)
        ft = next(t for s, t in _tables(table) if s == sysid)
        _write_atomic(d / "scenario.toml", f"# follower {sysid} of {scen_path}\n" +
                      scn.dumps(ft))
        _reference(fsc, d)
        vdirs[sysid], vscen[sysid] = d, fsc
    endpoint, lockstep, env, zc, py = _children_setup(a, sc)
    fcmd = py + ["fleet", "--scenario", str(scen_path), "--listen", endpoint,
                 "--start", sc.run.vehicle_start, "--duration", f"{sc.duration_s:g}",
                 "--stats-dir", str(run_dir), "--stats-out", str(run_dir / "fleet.json"),
                 "--min-separation", f"{sc.min_separation_m:g}"] + zc
    fcmd += ["--no-udp"] if not a.udp else []
    fcmd += shlex.split(a.fleet_args)
    fcmd += (["--clock", "lockstep", "--lockstep-clients", "2", "--lockstep-period",
              f"{a.lockstep_period:g}"] if lockstep else
             ["--clock", "realtime", "--speed", f"{a.speed:g}"])
    ccmds = {}
    for sysid, fsc in followers:
        c = py + ["companion", "--scenario", str(vdirs[sysid] / "scenario.toml"),
                  "--sysid", str(sysid), "--connect", endpoint,
                  "--stats-out", str(vdirs[sysid] / "companion.json"),
                  "--control-rate", f"{1.0 / a.lockstep_period:g}",
                  "--telemetry-rate", f"{fsc.run.telemetry_rate_hz:g}",
                  "--data-dir", str(vdirs[sysid])] + zc
        if lockstep:
            c.append("--lockstep")
        c += ["--record", str(vdirs[sysid])]  # from its start, before its first tick
        ccmds[sysid] = c + shlex.split(a.companion_args)
    steps = sorted(sc.run.steps, key=lambda s: s.at_s)
    stop, old = install_stop_handlers()
    logs = {"fleet": open(run_dir / "fleet.log", "w")}
    logs.update({s: open(vdirs[s] / "companion.log", "w") for s in vdirs})
    children: dict = {}
    wall0 = time.perf_counter()
    events = {s: [] for s in vdirs}
    error, sim_t = None, 0.0
    session = None
    stations: dict = {}
    keepalives: list = []
    # --realtime --nice N / --rt-priority P (checked by sitl run): the fleet process and
    # every companion, as a one-follower run's vehicle and companion
    pre = _with_rt(_with_nice(_preexec(), a.nice), a.rt_priority)
    try:
        children["fleet"] = subprocess.Popen(fcmd, env=env, stdout=logs["fleet"],
                                             stderr=subprocess.STDOUT, start_new_session=True,
                                             preexec_fn=pre)
        for s, c in ccmds.items():
            children[s] = subprocess.Popen(c, env=env, stdout=logs[s], stderr=subprocess.STDOUT,
                                           start_new_session=True, preexec_fn=pre)
        session = open_session(connect=[endpoint], config_file=a.zenoh_config)
        acks = {}
        for s in vdirs:
            stations[s] = GroundStation(session=session, sysid=s, timeout=10.0)
            acks[s] = session.declare_publisher(
                keys.key("clock/ack", s), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
            if lockstep:
                keepalives.append(_KeepAlive(acks[s], "gcs"))
        first = next(iter(vdirs))
        # every vehicle's clock: the fleet's time is its slowest vehicle's (with
        # --lockstep-lead a vehicle may be a period ahead), so a step's commands go out
        # once every vehicle holds at that tick, and apply there in every run
        clks = {s: session.declare_subscriber(keys.key("clock", s),
                                              zenoh.handlers.RingChannel(64)) for s in vdirs}
        seen = {s: (-1, 0.0) for s in vdirs}  # sysid -> (latest tick, its sim time)
        deadline = time.monotonic() + 90
        for s, gs in stations.items():
            while gs.companion_state() is None:
                if stop["flag"] or time.monotonic() > deadline or \
                        any(p.poll() is not None for p in children.values()):
                    raise GcsError(f"the companion of vehicle {s} did not come up (see "
                                   f"vehicle-{s}/companion.log)")
        parser = gcs_parser()
        i, last_tick = 0, -1
        # each vehicle: the step this holder promised to acknowledge next ("until") and
        # the last step it acknowledged (a re-published tick of it: said again)
        promised = {s: -1 for s in vdirs}
        acked = {s: -1 for s in vdirs}
        tel_paused = False
        truth_rings: dict = {}  # once the clocks are not heard: each vehicle's truth
        t_of: dict = {}  # and its latest sim time (the progress line's)
        while not stop["flag"]:
            if children["fleet"].poll() is not None:
                break
            dead = [s for s in vdirs if children[s].poll() is not None]
            if dead:
                raise GcsError(f"the companion of vehicle {dead[0]} exited "
                               f"({children[dead[0]].returncode}); see "
                               f"vehicle-{dead[0]}/companion.log")
            if lockstep and clks is None:
                # nothing left to do at any tick (every vehicle was promised FOREVER, no
                # command left): the clocks are not listened to (each vehicle's 100 ticks
                # a simulated second, each with its telemetry attached, woke this process
                # to the end), as a one-follower run's (gcs/run.py); the progress line
                # reads the slowest vehicle's sim time from the 50 Hz ground truth
                for s, ring in truth_rings.items():
                    if (ts := ring.try_recv()) is not None:
                        t_of[s] = _truth_t(ts.payload.to_bytes(), t_of[s])
                if t_of:
                    sim_t = max(sim_t, min(t_of.values()))
                progress.update(sim_t)
                time.sleep(0.05)
                continue
            if lockstep:
                # a tick of a vehicle re-published at the step acknowledged last (that
                # ack may have been lost): acknowledged again
                again = set()
                for s, clk in clks.items():
                    while (smp := clk.try_recv()) is not None:
                        try:
                            tick = parse_tick(smp.payload.to_bytes())
                        except BadSample:
                            continue  # not a tick: a stranger's sample on the clock key
                        if tick.step > seen[s][0]:
                            seen[s] = (tick.step, tick.t_ns * 1e-9)
                        elif tick.step == seen[s][0] == acked[s]:
                            again.add(s)
                slowest = min(seen.values())
                if slowest[0] < 0 or slowest[0] < last_tick or (
                        slowest[0] == last_tick and not again):
                    if not tel_paused:
                        for gs in stations.values():
                            gs.link.discard()  # telemetry only matters to a command's acks
                    # after the last command nothing here is due at a tick (every
                    # vehicle was promised FOREVER): only a re-published tick, a child's
                    # exit and the progress line, so 50 Hz; was 500 Hz throughout
                    time.sleep(0.02 if tel_paused else 0.002)
                    progress.update(sim_t)
                    continue
                last_tick, sim_t = slowest
            else:
                gs = stations[first]
                st = gs.link.latest.get("ODOMETRY")
                gs.link.pump()
                sim_t = st.time_usec * 1e-6 if st is not None else 0.0
                time.sleep(0.01)
            while i < len(steps) and steps[i].at_s <= sim_t + 1e-9:
                for s, gs in stations.items():
                    gs.lockstep_step = last_tick if lockstep else None
                    line = steps[i].gcs.replace("{run_dir}", str(vdirs[s]))
                    out = run_command(gs, parser.parse_args(shlex.split(line)))
                    events[s].append([sim_t, f"gcs {line}: {out}"])
                i += 1
            if lockstep:
                nxt = FOREVER if i >= len(steps) else \
                    max(last_tick + 1, int(steps[i].at_s / a.lockstep_period))
                # a holder is waited for only at the step it promised: answered when the
                # slowest vehicle's clock reaches it (every vehicle then holds there) or
                # the promise gets shorter, as a one-follower run's (gcs/run.py)
                for s in vdirs:
                    if holder_ack_due(last_tick, promised[s], nxt) or s in again:
                        acks[s].put(json.dumps({"step": last_tick, "client": "gcs",
                                                "until": nxt}))
                        promised[s], acked[s] = nxt, last_tick
                if i >= len(steps) and not tel_paused:
                    for gs in stations.values():
                        gs.link.pause()  # no command left: the vehicles' telemetry unheard
                    tel_paused = True
                    for clk in clks.values():
                        clk.undeclare()  # and their clocks: this holder promised FOREVER
                    clks = None
                    if progress.enabled:
                        truth_rings = {s: session.declare_subscriber(
                            keys.key("truth", s), zenoh.handlers.RingChannel(1))
                            for s in vdirs}
                        t_of = {s: sim_t for s in vdirs}
            progress.update(sim_t)
    except (GcsError, SessionError) as e:
        error = str(e)
    finally:
        for k in keepalives:
            k.close()
        interrupted = stop["flag"] or error is not None
        try:
            for s, gs in stations.items():
                try:
                    gs.companion("record.stop", timeout=10.0)
                except GcsError as e:
                    events[s].append([sim_t, f"record stop: {e}"])
        finally:
            _stop(children, hurry=lambda: stop["count"] >= 2)
            for gs in stations.values():
                gs.close()
            if session is not None:
                session.close()
            for f in logs.values():
                f.close()
    try:
        return _finish_fleet(a, sc, vscen, vdirs, run_dir, wall0, progress, sim_t, events,
                             interrupted, stop, error, children)
    finally:
        for s_, h in old.items():
            signal.signal(s_, signal.SIG_IGN if stop["flag"] else h)


def _tables(table):
    from vtrack.config.fleet import follower_tables
    return follower_tables(table)


def fleet_summary(per: dict, fleet_stats: dict, min_sep: float) -> dict:
    """The fleet's own blocks of summary.json from the per-vehicle summaries ``per``
    ({sysid: summary}) and the fleet process's exit summary."""
    def worst(key):
        vals = [(v["tracking"].get(key), s) for s, v in per.items()
                if (v.get("tracking") or {}).get(key) is not None]
        if not vals:
            return None, None
        x, s = max(vals)
        return x, s

    pe, pe_s = worst("position_error_rms_m")
    pm, pm_s = worst("position_error_max_m")
    oe, oe_s = worst("orientation_error_rms_rad")
    sep = fleet_stats.get("separation") or {}
    return {
        "fleet": {"vehicles": len(per), "sysids": sorted(per),
                  "diverged": any(bool(v.get("diverged")) for v in per.values()),
                  "diverged_sysids": sorted(s for s, v in per.items() if v.get("diverged")),
                  "worst": {"position_error_rms_m": pe, "position_error_rms_sysid": pe_s,
                            "position_error_max_m": pm, "position_error_max_sysid": pm_s,
                            "orientation_error_rms_rad": oe,
                            "orientation_error_rms_sysid": oe_s}},
        "separation": {"min_separation_m": min_sep,
                       "closest_m": sep.get("closest_m"), "closest_pair": sep.get("closest_pair"),
                       "closest_at_s": sep.get("closest_at_s"),
                       "events": sep.get("events", [])},
    }


def _finish_fleet(a, sc, vscen, vdirs, run_dir, wall0, progress, sim_t, events, interrupted,
                  stop, error, children) -> int:
    import shutil

    wall = time.perf_counter() - wall0
    progress.update(sim_t, final=True)
    per = {}
    for s, d in vdirs.items():
        src = run_dir / f"vehicle-{s}.json"
        if src.is_file():
            shutil.move(str(src), str(d / "vehicle.json"))
        kids = {"vehicle": children.get("fleet"), "companion": children.get(s)}
        kids = {k: p for k, p in kids.items() if p is not None}
        summ = _summary(vscen[s], d, wall, events[s], interrupted, stop["why"] or error, kids)
        summ["sysid"] = s
        _write_atomic(d / "summary.json", json.dumps(summ, indent=2) + "\n")
        per[s] = summ
    try:
        fstats = json.loads((run_dir / "fleet.json").read_text())
    except (OSError, ValueError):
        fstats = {}
    fsum = fleet_summary(per, fstats, float(sc.min_separation_m))
    sim_time = max([v["sim_time_s"] for v in per.values()] or [0.0])
    w = fsum["fleet"]["worst"]
    wins = [v["tracking"].get("window_s") for v in per.values()
            if (v.get("tracking") or {}).get("window_s")]
    # the one-follower keys (docs/LOGS.md), so tools reading a run's summary.json (sitl
    # sweep, validate) read a fleet's too: its worst follower per figure, frames summed
    tracking = {"window_s": wins[0] if wins else None,
                "position_error_rms_m": w["position_error_rms_m"],
                "position_error_max_m": w["position_error_max_m"],
                "orientation_error_rms_rad": w["orientation_error_rms_rad"],
                "samples": sum(int((v.get("tracking") or {}).get("samples") or 0)
                               for v in per.values()),
                "note": "a fleet: each figure is its worst follower's (fleet.worst names it)"}
    frames = {k: sum(int(v["frames"][k]) for v in per.values())
              for k in ("published", "processed", "dropped")}
    summary = {"scenario": sc.name, "seed": sc.seed, "sim_time_s": sim_time,
               "wall_time_s": wall, "real_time_factor": sim_time / wall if wall > 0 else None,
               "clock": "realtime" if a.realtime else "lockstep",
               "diverged": fsum["fleet"]["diverged"], "frames": frames, "tracking": tracking,
               **fsum,
               "vehicles": {str(s): v for s, v in per.items()},
               "interrupted": bool(interrupted), "stop_reason": stop["why"] or error,
               "exit_codes": {str(n): p.returncode for n, p in children.items()},
               "files": sorted(p.name for p in run_dir.iterdir() if p.is_file())}
    _write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    if not a.no_report:
        try:
            from vtrack.ladder.fleet_report import draw_fleet_report
            draw_fleet_report({s: (vscen[s], vdirs[s] / "flight.mcap") for s in vdirs},
                              run_dir / "report.png", f"SITL fleet: {sc.name}, seed {sc.seed}, "
                              f"{len(vdirs)} followers", summary)
        except Exception as e:  # the summary and logs stand without the picture
            print(f"sitl run: report not drawn: {type(e).__name__}: {e}", file=sys.stderr)
    codes = {n: p.returncode for n, p in children.items()}
    failed = None
    if codes.get("fleet") not in (0, None, -signal.SIGINT):
        failed = f"the fleet process exited with status {codes['fleet']} (see fleet.log)"
    for s in vdirs:
        if not failed and codes.get(s) not in (0, None, 3, -signal.SIGINT):
            failed = (f"the companion of vehicle {s} exited with status {codes[s]} "
                      f"(see vehicle-{s}/companion.log)")
    if not failed and not sim_time:
        failed = "the flight did not run (no simulated time; see fleet.log)"
    sep = fsum["separation"]
    for s, v in per.items():
        tr = v.get("tracking") or {}
        if tr.get("position_error_rms_m") is not None:
            print(f"sitl run: vehicle {s}: position error RMS {tr['position_error_rms_m']:.3f} m, "
                  f"orientation RMS {tr['orientation_error_rms_rad']:.4f} rad"
                  + ("; DIVERGED" if v.get("diverged") else ""))
    print(f"sitl run: {sc.name}: {len(per)} followers, {sim_time:.1f} s simulated in "
          f"{wall:.1f} s ({summary['real_time_factor'] or 0:.1f}x real time)"
          + (f"; worst position RMS {w['position_error_rms_m']:.3f} m (vehicle "
             f"{w['position_error_rms_sysid']})" if w["position_error_rms_m"] is not None else "")
          + (f"; closest pair {sep['closest_pair']} at {sep['closest_m']:.2f} m"
             if sep.get("closest_m") is not None else "")
          + (f"; {len(sep['events'])} separation events" if sep["events"] else ""))
    return finish(run_dir, summary, error, failed, stop,
                  f"vehicles {fsum['fleet']['diverged_sysids']}")
