"""``sitl``: the SITL command line.

    sitl model SCENARIO [--duration S] [--out DIR]   single-process model flight + plot
    sitl vehicle [options]                           one simulated vehicle (MAVLink over
                                                     zenoh and UDP); ``sitl vehicle --help``
    sitl fleet [--scenario formation]                several vehicles in one world, one clock
    sitl companion [--reference IMG --intrinsics YAML] the onboard companion
    sitl run [SCENARIO]                              vehicle + companion + ground-station
                                                     steps, logs and report in a run folder
    sitl report LOG | sitl replay LOG                redraw a report / replay a log
    sitl sweep SCENARIO --seeds K [--set k=v1,v2]    many runs at once, one table
    sitl router                                      a zenoh router (several machines)

"""

from __future__ import annotations

import argparse
import json

import numpy as np
import sys
import time
from pathlib import Path


def _cmd_model(args) -> int:
    from vtrack import config as scenario
    from vtrack.ladder.model_flight import plot_model_flight, run_model_flight

    try:
        sc = scenario.load(args.scenario)
    except scenario.ScenarioError as e:
        print(f"sitl model: {e}", file=sys.stderr)
        return 2
    if sc.mode == "track":
        return _model_track(sc, args)
    if sc.mode != "leader-follow":
        print(f"sitl model: scenario {sc.name!r} has mode {sc.mode!r}; the model flight "
              "flies 'leader-follow' and 'track' scenarios", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/model-{sc.name}")
    out.mkdir(parents=True, exist_ok=True)
    duration = args.duration if args.duration is not None else sc.duration_s
    t0 = time.perf_counter()
    log = run_model_flight(sc, duration, controller=args.controller)
    wall = time.perf_counter() - t0
    log.save(out / "model.npz")
    title = (f"Model rung: {sc.name}, the seed's controller (23)-(58), ideal features"
             if args.controller == "seed" else
             f"Model flight: {sc.name}, vehicle position hold (no vision)")
    plot_model_flight(log, out / "report.png", title)
    summary = {
        "scenario": sc.name,
        "rung": "model",
        "sim_time_s": float(log.t[-1]),
        "wall_time_s": wall,
        "real_time_factor": float(log.t[-1]) / wall if wall > 0 else None,
        "final_position_m": log.x_F[-1].tolist(),
        "features_in_view_fraction": float(log.in_view.mean()),
        "controller": args.controller,
    }
    late = log.t >= min(20.0, 0.5 * float(log.t[-1]))
    if late.any():
        summary["after_s"] = float(log.t[late][0])
        summary["xbar_h_norm_max"] = float(np.max(np.linalg.norm(log.xbar_h[late], axis=1)))
        summary["e_theta_norm_max_rad"] = float(np.max(np.linalg.norm(log.e_theta[late],
                                                                      axis=1)))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"model flight of {sc.name}: {summary['sim_time_s']:.1f} s simulated in {wall:.1f} s "
          f"({summary['real_time_factor']:.1f}x real time)")
    print(f"report: {out / 'report.png'}")
    return 0


def _model_track(sc, args) -> int:
    """Model rung of trajectory tracking: the seed's (83)-(104), ideal features."""
    from vtrack.ladder.model_tracking import plot_track, run_track_model

    out = Path(args.out or f"runs/model-{sc.name}")
    out.mkdir(parents=True, exist_ok=True)
    duration = args.duration if args.duration is not None else sc.duration_s
    t0 = time.perf_counter()
    log = run_track_model(sc, duration)
    wall = time.perf_counter() - t0
    plot_track(log, out / "report.png")
    err = np.linalg.norm(log.x_F - log.x_d, axis=1)
    late = log.t >= min(20.0, 0.5 * float(log.t[-1]))
    summary = {"scenario": sc.name, "rung": "model", "sim_time_s": float(log.t[-1]),
               "wall_time_s": wall, "real_time_factor": float(log.t[-1]) / wall,
               "after_s": float(log.t[late][0]),
               "position_error_rms_m": float(np.sqrt(np.mean(err[late] ** 2))),
               "position_error_max_m": float(err[late].max()),
               "orientation_error_rms_rad": float(np.sqrt(np.mean(np.sum(
                   log.e_theta[late] ** 2, axis=1))))}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"model flight of {sc.name}: {summary['sim_time_s']:.1f} s simulated in {wall:.1f} s;"
          f" ‖x − x_d‖ RMS {summary['position_error_rms_m']:.2f} m after "
          f"{summary['after_s']:g} s")
    print(f"report: {out / 'report.png'}")
    return 0


#: set by ``sitl run`` in its children's environment: the pid they must not outlive
PARENT_ENV = "VTRACK_PARENT_PID"


def _watch_parent():
    """A child of ``sitl run`` ends when it dies, however it dies: the kernel's
    PR_SET_PDEATHSIG (set by the parent before exec, vtrack/gcs/run.py) and, as a
    fallback (another OS, a parent thread that exits), this thread: once the parent pid
    is gone (we are re-parented), SIGTERM to ourselves — a clean stop, logs closed —
    and, if that has not ended us within 10 s, exit."""
    import os
    import signal
    import threading

    try:
        parent = int(os.environ.get(PARENT_ENV, ""))
    except ValueError:
        return
    if os.getppid() != parent:
        sys.exit(1)  # orphaned before we even started

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    _watch_parent()
    if argv and argv[0] == "--version":
        from vtrack import __version__
        print(f"sitl (vtrack) {__version__}")
        return 0
    if argv and argv[0] == "vehicle":
        from vtrack.vehicle.vehicle_process import main as vehicle_main
        return vehicle_main(argv[1:])
    if argv and argv[0] == "fleet":
        from vtrack.vehicle.fleet import main as fleet_main
        return fleet_main(argv[1:])
    if argv and argv[0] == "companion":
        from vtrack.companion.companion import main as companion_main
        return companion_main(argv[1:])
    if argv and argv[0] == "run":
        from vtrack.gcs.run import main as run_main
        return run_main(argv[1:])
    if argv and argv[0] == "report":
        from vtrack.ladder.report import main as report_main
        return report_main(argv[1:])
    if argv and argv[0] == "replay":
        from vtrack.ladder.replay import main as replay_main
        return replay_main(argv[1:])
    if argv and argv[0] == "sweep":
        from vtrack.ladder.sweep import main as sweep_main
        return sweep_main(argv[1:])
    if argv and argv[0] == "router":
        from vtrack.wire.router import main as router_main
        return router_main(argv[1:])
    ap = argparse.ArgumentParser(prog="sitl", description="vtrack software-in-the-loop tools")
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("vehicle", add_help=False,
                   help="run one simulated vehicle: physics, pan-tilt camera and a "
                        "PX4-compatible flight controller on zenoh and UDP MAVLink "
                        "(sitl vehicle --help)")
    sub.add_parser("fleet", add_help=False,
                   help="several simulated vehicles in one world (one leader, one clock), "
                        "each its own sysid, zenoh keys and UDP ports (sitl fleet --help)")
    sub.add_parser("companion", add_help=False,
                   help="run the onboard companion: vision, estimator and the seed's "
                        "controller, commanding a vehicle over zenoh (sitl companion --help)")
    sub.add_parser("run", add_help=False,
                   help="fly a scenario end to end: vehicle and companion as separate "
                        "processes, the scenario's ground-station steps, a run folder with "
                        "flight.mcap, flight.tlog, summary.json, report.png (sitl run --help)")
    sub.add_parser("report", add_help=False,
                   help="redraw report.png (and summary.json) from a flight log (sitl report --help)")
    sub.add_parser("replay", add_help=False,
                   help="feed a log's frames and telemetry to a fresh companion and compare "
                        "its commands with the recorded ones (sitl replay --help)")
    sub.add_parser("sweep", add_help=False,
                   help="many `sitl run` flights at once, seeds × settings, scored into one "
                        "table and figure (sitl sweep --help)")
    sub.add_parser("router", add_help=False,
                   help="run a zenoh router for multi-machine setups (sitl router --help)")
    m = sub.add_parser("model", help="fly a scenario in one process with ideal features and "
                       "write report.png, model.npz and summary.json")
    m.add_argument("scenario", help="a shipped scenario name (e.g. leader-follow) or a TOML path")
    m.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    m.add_argument("--out", help="output folder (default: runs/model-<scenario>)")
    m.add_argument("--controller", choices=("seed", "hold"), default="seed",
                   help="seed: the paper's (23)-(58) on ideal features (default); hold: the "
                        "vehicle's position hold over the leader's start")
    m.set_defaults(func=_cmd_model)
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
