"""Helpers of :mod:`vtrack.gcs.run` (``sitl run``): its children's process set-up
(``PR_SET_PDEATHSIG``, parent pid, environment), their stop, the lockstep keep-alive,
and the end of a run: ``summary.json`` (fields: docs/LOGS.md), the report and the
exit status (``EXIT_DIVERGED``).  Behaviour: the docstring of :mod:`vtrack.gcs.run`."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

__all__ = ["EXIT_DIVERGED", "comp_lockstep"]


def _die_with_parent(parent: int | None = None):
    """preexec_fn of a child: SIGTERM when this process dies (Linux prctl); elsewhere the
    child's watchdog thread (vtrack/cli.py) does it.  ``parent``: this process's pid,
    taken before the fork (see :func:`_preexec`)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if parent and os.getppid() != parent:
        os._exit(1)  # the parent died before prctl took effect


def _realtime_block(rt) -> dict | None:
    """summary.json's ``realtime`` (vtrack/ladder/summary.py FIELDS) from the companion's
    exit summary; None in lockstep."""
    if not rt:
        return None
    pick = lambda d: None if not d else {k: d.get(k) for k in ("p50", "p90", "p99", "max")}  # noqa: E731
    return {"exposure_to_command_wall_ms": pick(rt.get("exposure_to_command_wall_ms")),
            "control_late_ms": pick(rt.get("control_late_ms")),
            "control_periods_skipped": int(rt.get("control_periods_skipped", 0)),
            "control_stalls_over_50ms": int(rt.get("control_stalls_over_50ms", 0))}


def _preexec():
    """The preexec_fn for a child of this process (its pid bound before the fork: the
    environment seen in preexec_fn is ours, not the child's)."""
    import functools
    return functools.partial(_die_with_parent, os.getpid())


def _child_env() -> dict:
    # one OpenBLAS thread in the children unless the caller chose: their only big matrix
    # products are the vehicle's marker atlas at start-up (track-circle scene 1.1-1.3 ->
    # 0.6 CPU s, same bits), and an idle BLAS pool beside the render thread helps nothing
    return {"OPENBLAS_NUM_THREADS": "1", **os.environ, "VTRACK_PARENT_PID": str(os.getpid())}


def _write_atomic(path: Path, text: str):
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _finish(a, sc, run_dir, wall0, progress, sim_t, events, interrupted, stop, error,
            children, cpu_flight: float | None = None, clock0: float | None = None) -> int:
    """The summary, the report and the exit status (the signal handlers still ours).
    ``clock0``: when the clock started (the t = 0 commands done); the flight's wall time
    is counted from it, the start-up before it is ``startup_wall_s``."""
    now = time.perf_counter()
    wall = now - (wall0 if clock0 is None else clock0)
    cpu_sum0 = time.process_time()
    summary = _summary(sc, run_dir, wall, events, interrupted, stop["why"] or error,
                       children, a.sequence)
    summary["startup_wall_s"] = None if clock0 is None else round(clock0 - wall0, 3)
    summary["cpu_s"] = _cpu_block(run_dir, cpu_flight, time.process_time() - cpu_sum0)
    summary["startup_cpu_s"] = _cpu_block(run_dir, None, None, key="startup_cpu_s")
    # the vehicle's own last sim time (this process stops reading the clock once its last
    # command is done: sim_t is then the last ground-truth sample it read, if any)
    progress.update(max(sim_t, float(summary.get("sim_time_s") or 0.0)), final=True)
    _write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    if not a.no_report and (run_dir / "flight.mcap").is_file():
        try:
            from vtrack.ladder.report import draw_report, draw_track_report
            t0 = (summary.get("tracking") or {}).get("engaged_at_s")
            if sc.mode == "track" and a.sequence and t0 is not None:
                draw_track_report(run_dir / "flight.mcap", a.sequence, t0,
                                  run_dir / "report.png", f"SITL rung: {sc.name}, seed "
                                  f"{sc.seed}, the seed's tracker (83)-(104) from vision")
            else:
                draw_report(run_dir / "flight.mcap", run_dir / "report.png", sc,
                            f"SITL rung: {sc.name}, seed {sc.seed}")
        except Exception as e:  # the summary and logs stand without the picture
            print(f"sitl run: report not drawn: {type(e).__name__}: {e}", file=sys.stderr)
    failed = _failure(summary, children)
    tr = summary.get("tracking") or {}
    print(f"sitl run: {sc.name}: {summary['sim_time_s']:.1f} s simulated in {wall:.1f} s "
          f"({summary['real_time_factor'] or 0:.1f}x real time"
          + (f", after {summary['startup_wall_s']:.1f} s of start-up"
             if summary.get("startup_wall_s") is not None else "") + ")"
          + (f"; position error RMS {tr['position_error_rms_m']:.3f} m, orientation RMS "
             f"{tr['orientation_error_rms_rad']:.4f} rad over {tr['window_s']}"
             if tr.get("position_error_rms_m") is not None else "")
          + ("; DIVERGED" if summary.get("diverged") else ""))
    return finish(run_dir, summary, error, failed, stop, _diverged_why(summary))


def _cpu_block(run_dir: Path, cpu_flight, cpu_summary: float | None,
               key: str = "cpu_s") -> dict:
    """summary.json's ``cpu_s``: CPU seconds (user + sys, all threads) of each process —
    the vehicle's and the companion's whole run (their exit summaries' ``cpu_s``), this
    process's from the children's start to their end (``sitl_run``) and for this summary
    (``sitl_run_summary``: reading flight.mcap).  Per simulated second it is the figure
    that the machine's load moves least (bench/sitl_run.py prints it)."""
    out = {}
    for name in ("vehicle", "companion"):
        try:
            v = json.loads((run_dir / f"{name}.json").read_text()).get(key)
        except (OSError, ValueError, AttributeError):
            v = None
        out[name] = round(float(v), 3) if isinstance(v, (int, float)) else None
    if key != "cpu_s":  # startup_cpu_s: the two children's only
        return out
    out["sitl_run"] = None if cpu_flight is None else round(cpu_flight, 3)
    out["sitl_run_summary"] = round(cpu_summary, 3)
    return out


def finish(run_dir, summary: dict, error, failed, stop, diverged_why: str) -> int:
    """The last lines of ``sitl run`` (one follower or a fleet) and its exit status: 130
    interrupted, 1 an error or a failed child, EXIT_DIVERGED when summary.json says so."""
    if error:
        print(f"sitl run: {error}", file=sys.stderr)
    if failed and not stop["flag"]:
        print(f"sitl run: FAILED: {failed}", file=sys.stderr)
    print(f"run folder: {run_dir}")
    if (run_dir / "report.png").is_file():
        print(f"report: {run_dir / 'report.png'}")
    if stop["flag"]:
        return 130
    if error or failed:
        return 1
    if summary.get("diverged"):
        # the last line says so: a script reading only the tail, or only $?, cannot miss it
        print(f"sitl run: DIVERGED ({diverged_why}); exit {EXIT_DIVERGED}")
        return EXIT_DIVERGED
    return 0


EXIT_DIVERGED = 3  # summary.json says "diverged": true (1: an error, 130: interrupted)


def _diverged_why(summary: dict) -> str:
    tr = summary.get("tracking") or {}
    if tr.get("nonfinite_samples"):
        return f"{tr['nonfinite_samples']} non-finite samples in the scoring window"
    if tr.get("position_error_max_m") is not None:
        return (f"position error up to {tr['position_error_max_m']:.2f} m in the scoring "
                f"window {tr.get('window_s')}")
    return tr.get("note") or "see summary.json"


def _failure(summary: dict, children: dict) -> str | None:
    """Why the flight failed (a child's exit status, no simulated time), or None.  The
    companion's 3 ("vehicle lost") after the vehicle ended cleanly is its normal end."""
    codes = {n: p.returncode for n, p in children.items()}
    if codes.get("vehicle") not in (0, None, -signal.SIGINT):
        return f"the vehicle exited with status {codes['vehicle']} (see vehicle.log)"
    if codes.get("companion") not in (0, None, 3, -signal.SIGINT):
        return f"the companion exited with status {codes['companion']} (see companion.log)"
    if not summary.get("sim_time_s"):
        return "the flight did not run (no simulated time; see vehicle.log)"
    return None


class _KeepAlive:
    """Lockstep: ``{"client": ..., "alive": true}`` on clock/ack every 0.5 s from a thread,
    so a step's long command does not trip the vehicle's ack timeout (wire/lockstep.py)."""

    def __init__(self, pub, client: str):
        import threading

        from vtrack.wire.lockstep import KEEPALIVE_S, keepalive_json
        self.pub, self.msg, self.every = pub, keepalive_json(client), KEEPALIVE_S
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="keep-alive", daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.wait(self.every):
            try:
                self.pub.put(self.msg)
            except Exception:  # the session is closing
                return

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)


def _stop_children(children: dict, timeout: float = 15.0, hurry=lambda: False):
    """SIGINT each child (companion first: it closes the logs), then wait, then kill
    (at once when ``hurry()`` turns true: a second Ctrl-C)."""
    for name in ("companion", "vehicle"):
        p = children.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout
    for p in children.values():
        while p.poll() is None:
            if hurry() or time.monotonic() > deadline:
                p.kill()
                p.wait()
                break
            time.sleep(0.02)


def comp_lockstep(children) -> bool:
    p = children.get("companion")
    return p is not None and "--lockstep" in p.args


def _estimator_block(states, truth, sc, comp, sequence) -> dict:
    """summary.json's ``estimator`` block (vtrack.ladder.summary.velocity_estimate);
    ``states``: the log's /companion/state objects."""
    from vtrack.logs.reader import load
    from vtrack.ladder.summary import velocity_estimate
    from vtrack.wire.records import Event
    des, t0 = None, None
    if sc.mode == "track" and sequence:
        seq = Path(sequence)
        seq = seq / "flight.mcap" if seq.is_dir() else seq
        des = [o for _t, o in load(seq, ["/truth"]).get("/truth", [])]
        t0 = next((e[0] for e in comp.get("events", [])
                   if Event.of(e[1]) is Event.TRACKING_STARTS), None)
    return velocity_estimate(states, truth, sc, desired_truth=des, t0=t0)


def _summary(sc, run_dir: Path, wall: float, events, interrupted, why, children,
             sequence=None) -> dict:
    def read(name):
        try:
            return json.loads((run_dir / name).read_text())
        except (OSError, ValueError):
            return {}

    veh, comp = read("vehicle.json"), read("companion.json")
    sim_t = float(veh.get("sim_time_s") or comp.get("t") or 0.0)
    published, processed = int(veh.get("frames", 0)), int(comp.get("frames", 0))
    received = int(comp.get("frames_in", processed))
    tracking, diverged = {"window_s": None, "position_error_rms_m": None,
                          "position_error_max_m": None, "orientation_error_rms_rad": None}, None
    effort = {"window_s": None, "samples": 0, "note": "no ground truth in the log"}
    estimator = {"window_s": None, "samples": 0, "note": "no ground truth in the log"}
    if (run_dir / "flight.mcap").is_file():
        try:
            from vtrack.logs.reader import load
            from vtrack.ladder.summary import tracking as tracking_fn
            # one pass over the log for both topics (each pass parses every record of
            # the file, frames included: 1.6 s for 20 s of leader-follow on a busy box)
            log = load(run_dir / "flight.mcap", ["/truth", "/companion/state"])
            truth = [o for _t, o in log.get("/truth", [])]
            states = [o for _t, o in log.get("/companion/state", [])]
            del log
            if truth and sc.mode == "track" and sequence:
                from vtrack.ladder.summary import tracking_track
                from vtrack.wire.records import Event
                seq = Path(sequence)
                seq = seq / "flight.mcap" if seq.is_dir() else seq
                des = [o for _t, o in load(seq, ["/truth"]).get("/truth", [])]
                t0 = next((e[0] for e in comp.get("events", [])
                           if Event.of(e[1]) is Event.TRACKING_STARTS), None)
                if des and t0 is not None:
                    tracking = tracking_track(truth, des, t0)
                    diverged = bool(tracking.pop("diverged", False))
                else:
                    tracking["note"] = "the tracker never engaged" if t0 is None else \
                        "the sequence has no ground truth"
                    diverged = t0 is None
            elif truth:
                tracking = tracking_fn(truth, sc)
                diverged = bool(tracking.pop("diverged", False))
            if truth:
                from vtrack.ladder.summary import effort as effort_fn
                win = tracking.get("window_s")
                effort = effort_fn(truth, sc, t_from=win[0] if win else None)
                estimator = _estimator_block(states, truth, sc, comp, sequence)
        except Exception as e:
            tracking["note"] = f"not computed: {type(e).__name__}: {e}"
            effort["note"] = estimator["note"] = tracking["note"]
    failsafe = [e for e in veh.get("events", []) if any(
        w in str(e[1]).lower() for w in ("failsafe", "lost", "land"))]
    vis = comp.get("vision_ms") or {}
    e2c = comp.get("exposure_to_command_ms") or {}
    return {
        "scenario": sc.name, "seed": sc.seed, "sim_time_s": sim_t, "wall_time_s": wall,
        "real_time_factor": sim_t / wall if wall > 0 else None,
        "clock": "lockstep" if comp_lockstep(children) else "realtime",
        "diverged": diverged,
        "frames": {"published": published, "processed": processed,
                   "dropped": max(0, published - processed) if published and processed else
                   max(0, published - received)},
        "vision": {"ok": int(comp.get("vision_ok", 0)),
                   "lost": int(comp.get("frames", 0)) - int(comp.get("vision_ok", 0)),
                   "latency_ms": {k: vis.get(k) for k in ("p50", "p90", "p99")},
                   "exposure_to_command_ms": {k: e2c.get(k) for k in ("p50", "p90", "p99")}},
        "realtime": _realtime_block(comp.get("realtime")),
        "tracking": tracking,
        "effort": effort,
        "estimator": estimator,
        "lockstep": _lockstep_block(veh) if comp_lockstep(children) else None,
        "failsafe_events": failsafe,
        "companion_events": comp.get("events", []),
        "gcs_events": events,
        "interrupted": bool(interrupted), "stop_reason": why,
        "exit_codes": {n: p.returncode for n, p in children.items()},
        "files": sorted(p.name for p in run_dir.iterdir() if p.is_file()),
    }


def _lockstep_block(veh: dict) -> dict:
    """summary.json's ``lockstep`` block from the vehicle's exit stats (zeros if it wrote
    none, e.g. killed)."""
    return {"ticks": int(veh.get("lockstep_ticks", 0)),
            "timeouts": int(veh.get("lockstep_timeouts", 0)),
            "late_answers": int(veh.get("lockstep_late_answers", 0)),
            "acks_ignored": int(veh.get("lockstep_acks_ignored", 0))}


def _truth_t(data: bytes, default: float) -> float:
    """The sim time ``t`` of a ground-truth sample (``default`` if it has none)."""
    try:
        return float(json.loads(data)["t"])
    except (ValueError, KeyError, TypeError):
        return default


def install_stop_handlers():
    """SIGINT/SIGTERM set ``stop`` (flag, the first signal's name, how many came) instead
    of raising: kept until summary.json is written, so a second Ctrl-C hurries the
    shutdown (children killed rather than waited for) but never interrupts it.  Returns
    (stop, the previous handlers, to restore)."""
    import signal

    stop = {"flag": False, "why": None, "count": 0}

    def on_signal(signum, frame):
        stop["count"] += 1
        stop["flag"] = True
        stop["why"] = stop["why"] or signal.Signals(signum).name

    return stop, {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
