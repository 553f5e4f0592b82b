"""Region of attraction of the leader-follower law (issue 15): a sweep over starts and
leader paths, each start one that sees the whole pattern, classified converged / lost /
diverged.

    python bench/region_of_attraction.py [--rung model|vision|sitl] [--duration 30] [--quick]
                                         [--scenario leader-follow|leader-follow-ff]
                                         [--heights 5,10,15] [--yaws 4] [--paths a,b]
                                         [--seeds 1] [--position-error-limit L]
                                         [--loss] [--reacquire] [--visibility]
                                         [--limit-speed V] [--search-after S]
                                         [--fade-mismatch FULL,ZERO]
                                         [--settle-law XBAR,ETHETA] [--fade-down A]
                                         [--limiter project|scale] [--vis-margin PX]
                                         [--leader-motion none|fed|estimate]
                                         [--leader-speed-max V]
                                         [--fade-up A] [--observer A,B[,G]] [--recovery N]
                                         [--observer-drift TAU]
                                         [--accel-max A] [--accel-gate C] [--fade-confident A]
                                         [--yaw-lever L] [--drift-gate C]

Starts (relative to the leader's start, leader frame = its heading): height above the
leader's plate 5-15 m, lateral offset 0 or 2 m, yaw offset over ±π, initial tilt (roll)
0 or 0.2 rad; a start is kept only if all eight features are inside the image at t = 0.
Leader paths: circles of r 10 m at 0.3, 0.5 (the default) and 1.0 m/s, a sharper circle
(r 6 m, 1.0 m/s), a figure-eight (half-length 10 m, peak ≈ 0.9 m/s) and lines with stops
(waypoints at 0.8 m/s, 4 s stops: a staircase whose leader turns in place during the
stops, the same holding its heading, a straight line).  ``--seeds N`` perturbs each start by ±0.3 m (seed
0 unperturbed); ``--position-error-limit`` overrides controller.position_error_limit
(issue 15: the law's x̄_h seen at most this norm, the region's widening).

``--loss`` applies the companion's loss rules (core.py: hold after
``companion.loss_hold_s`` without the pattern, stop after ``loss_stop_s``; the model rung
sees the pattern when all eight ideal features are in view); ``--reacquire`` turns on
``controller.reacquire`` (it implies ``--loss``: the search replaces the hold,
vtrack/companion/reacquire.py) and ``--visibility`` ``controller.visibility``
(control/visibility.py; ``--limiter`` its ``limiter``, "project" by default, "scale" the
roa8 single factor; ``--vis-margin`` its ``margin_px``; ``--leader-motion`` and
``--leader-speed-max`` its roa10 ``leader_motion`` and ``leader_speed_max_m_s``;
``--fade-up``, ``--observer``, ``--recovery`` the roa11 feed-forward keys
``controller.feedforward_fade_up_m_s2``, ``_velocity_observer``, ``_recovery_frames``;
``--observer-drift`` roa12's ``controller.feedforward_observer_drift_s``; ``--accel-max``,
``--accel-gate``, ``--fade-confident``, ``--yaw-lever``, ``--drift-gate`` roa13's
``controller.leader_accel_max_m_s2``, ``feedforward_accel_gate``,
``feedforward_fade_confident_m_s2``, ``feedforward_mismatch_yaw_lever_m``,
``feedforward_observer_drift_gate``; with
``$VTRACK_ROA_KEEP`` = a folder each SITL flight's run folder is kept there).  With ``--loss`` a run whose follow ended (stopped, or the
search gave up) is **lost**; the table also counts the re-acquisitions.

``--rung sitl`` flies each start as ``sitl run`` does (vehicle and companion as separate
processes over zenoh, lockstep; one TOML per start written from the scenario's table,
``nice -n 19``), and classifies from its summary.json: **diverged** if ``diverged`` or
the position error in the scoring window exceeds 5 m; **lost** if it exceeds 2 m and the
companion stopped streaming, held, searched or its search gave up (diverged if it did not);
converged otherwise (at most 2 m in the window),
with the window's position RMS (the window: ``sitl run``'s, after 20 s, or the second half
of a shorter flight).  ``--ratio-to R``: also count the converged runs whose RMS is
within 2 R (R: the circle's figure the issue compares with).

Classes, from ground truth (the model rung has ideal features, so "lost" means the
pattern left the image at some time after the first second — at the vision rung that is
where the companion would hold): **diverged** if the position error exceeds 5 m after
20 s (or the run blew up); **lost** if the pattern left the view and the run did not
converge; **converged** otherwise, with its position RMS after 20 s.
"""

import argparse
import dataclasses
import itertools
import math
import multiprocessing as mp
import shlex
import time

import _common  # noqa: F401
import numpy as np

from vtrack import config as scenario
from vtrack.geometry.camera import camera_pose, project
from vtrack.geometry.pantilt import R_F_C
from vtrack.geometry.so3 import exp_so3, rpy_to_R
from vtrack.ladder.model_flight import _run_seed
from vtrack.vehicle.camera.sensor import intrinsics_from_scenario
from vtrack.vehicle.world.leader import Leader

STAIRCASE = [[0, 0, -10], [12, 0, -0.4], [16, 0, -0.4], [28, 9.6, -0.4], [32, 9.6, -0.4],
             [44, 9.6, 9.2]]
PATHS = {
    "circle 0.3": dict(kind="circle", radius_m=10.0, speed_m_s=0.3),
    "circle 0.5": dict(kind="circle", radius_m=10.0, speed_m_s=0.5),
    "circle 1.0": dict(kind="circle", radius_m=10.0, speed_m_s=1.0),
    "circle 1.0 r6": dict(kind="circle", radius_m=6.0, speed_m_s=1.0),
    "figure-eight": dict(kind="figure-eight", radius_m=10.0, period_s=70.0),
    # a staircase east, north, east at 0.8 m/s with 4 s stops; the leader turns in place
    # by 90° during each stop at ≤ 0.6 rad/s (leader.path.turn_rate_rad_s, roa11).  Until
    # roa10 the path model gave a stopped leader heading 0 (north): a 90° turn in no time at
    # the first stop (and at the second re-start); the roa7-roa10 figures of this path are
    # of that leader (docs/REACQUIRE.md, roa11)
    "line stops": dict(kind="waypoints", waypoints=STAIRCASE, turn_rate_rad_s=0.6),
    # the same, the heading held while stopped and the next leg's taken at the re-start
    # (turn_rate_rad_s = 0): a 90° turn in no time at each re-start
    "line stops hold": dict(kind="waypoints", waypoints=STAIRCASE, turn_rate_rad_s=0.0),
    # the same stops on one straight line north (no turn: the roa7-roa10 leader exactly)
    "line stops straight": dict(kind="waypoints", waypoints=[
        [0, -6, 0], [12, 3.6, 0], [16, 3.6, 0], [28, 13.2, 0], [32, 13.2, 0], [44, 22.8, 0]]),
}


# the lines with stops as a ground robot drives them (roa10, bench/line_stops.py)
ACCEL = 0.5  # m/s², a ground robot's gentle stop
V = 0.8


def real_path(start, legs, stop_s=4.0, dt=0.1, accel=ACCEL, v=V):
    """Timed waypoints [(t, x, y)] for ``legs`` [(heading rad, length m), ...] with a stop
    of ``stop_s`` between legs: trapezoidal speed (±accel), the heading turned in place
    during each stop (a half-cosine over the middle 3 s)."""
    t_r = v / accel
    out, t, p = [], 0.0, np.asarray(start, float)
    out.append((0.0, *p))
    for i, (psi, L) in enumerate(legs):
        d = np.array([math.cos(psi), math.sin(psi)])
        cruise = (L - v * t_r) / v
        T = 2 * t_r + cruise
        for tau in np.arange(dt, T + 1e-9, dt):
            if tau < t_r:
                s = 0.5 * accel * tau ** 2
            elif tau < t_r + cruise:
                s = 0.5 * v * t_r + v * (tau - t_r)
            else:
                r = T - tau
                s = L - 0.5 * accel * r ** 2
            out.append((t + tau, *(p + d * s)))
        t += T
        p = p + d * L
        if i + 1 < len(legs):
            psi_b = legs[i + 1][0]
            for tau in np.arange(dt, stop_s + 1e-9, dt):
                f = min(max((tau - 0.5) / (stop_s - 1.0), 0.0), 1.0)
                h = psi + (psi_b - psi) * 0.5 * (1 - math.cos(math.pi * f))
                p = p + 1e-4 * dt * np.array([math.cos(h), math.sin(h)])
                out.append((t + tau, *p))
            t += stop_s
    return [[float(a) for a in row] for row in out]


PATHS["line stops real"] = dict(kind="waypoints", waypoints=real_path(
    (0.0, -10.0), [(math.pi / 2, 9.6), (0.0, 9.6), (math.pi / 2, 9.6)]))
PATHS["line stops straight real"] = dict(kind="waypoints", waypoints=real_path(
    (-6.0, 0.0), [(0.0, 9.6)] * 3))  # the bench's straight line: 9.6 m north per leg


def scenario_for(base, path_name, height, lateral, yaw_off, tilt):
    sc = base
    lp = dataclasses.replace(sc.leader.path, **PATHS[path_name])
    sc = dataclasses.replace(sc, leader=dataclasses.replace(sc.leader, path=lp))
    leader = Leader.from_scenario(sc)
    L0 = leader.state(0.0)
    yaw_L = math.atan2(L0.R_I_L[1, 0], L0.R_I_L[0, 0])
    off = L0.R_I_L @ np.array([0.0, lateral, -height])  # relative to the leader, in I
    rpy = [tilt, 0.0, yaw_L + yaw_off]
    v = dataclasses.replace(sc.vehicle, initial_position_relative_to="leader",
                            initial_position_m=[float(x) for x in off],
                            initial_rpy_rad=[float(x) for x in rpy])
    sc = dataclasses.replace(sc, vehicle=v)
    # does the camera see the whole pattern at t = 0?
    K = intrinsics_from_scenario(sc.camera)
    x0 = L0.x_IL_I + off
    x_IC, R_IC = camera_pose(x0, rpy_to_R(rpy), R_F_C(sc.gimbal.initial_pan_rad,
                                                     sc.gimbal.initial_tilt_rad))
    feats = L0.features_I(leader.pattern)
    uv, z = project(K, x_IC, R_IC, feats)
    visible = bool(np.all(z > 0) and uv.min() >= 0 and uv[:, 0].max() < K.width and
                   uv[:, 1].max() < K.height)
    return sc, visible


def sitl_table(base_name, path_name, height, lateral, yaw_off, tilt, seed, opts, pel):
    """The scenario table of one SITL start (as scenario_for), and the Scenario."""
    t, _ = scenario.load_table(base_name)
    t["seed"] = seed
    lp = dict(t["leader"].get("path", {}))
    for k in ("radius_m", "speed_m_s", "period_s", "waypoints", "turn_rate_rad_s"):
        lp.pop(k, None)
    lp.update(PATHS[path_name])
    t["leader"]["path"] = lp
    c = t.setdefault("controller", {})
    if pel is not None:
        c["position_error_limit"] = pel
    if opts["reacquire"]:
        c["reacquire"] = dict(c.get("reacquire", {}), enabled=True)
    if opts["visibility"]:
        c["visibility"] = dict(c.get("visibility", {}), enabled=True)
    if opts.get("limiter"):
        c["visibility"] = dict(c.get("visibility", {}), limiter=opts["limiter"])
    if opts.get("vis_margin") is not None:
        c["visibility"] = dict(c.get("visibility", {}), margin_px=opts["vis_margin"])
    if opts.get("leader_motion"):
        c["visibility"] = dict(c.get("visibility", {}), leader_motion=opts["leader_motion"])
    if opts.get("leader_speed_max") is not None:
        c["visibility"] = dict(c.get("visibility", {}),
                               leader_speed_max_m_s=opts["leader_speed_max"])
    for opt, (key, conv) in CONTROLLER_OPTS.items():  # the plain controller keys
        if opts.get(opt):
            c[key] = conv(opts[opt])
    if opts.get("search_after") and opts["reacquire"]:
        c["reacquire"] = dict(c.get("reacquire", {}), search_after_s=opts["search_after"])
    if opts.get("settle_law") and opts["reacquire"]:
        xb, et = opts["settle_law"]
        c["reacquire"] = dict(c.get("reacquire", {}), settle_xbar_h=xb, settle_e_theta_rad=et)
    sc0 = scenario.parse(t)
    sc, visible = scenario_for(sc0, path_name, height, lateral, yaw_off, tilt)
    v = t["vehicle"]
    v["initial_position_relative_to"] = "leader"
    v["initial_position_m"] = list(sc.vehicle.initial_position_m)
    v["initial_rpy_rad"] = list(sc.vehicle.initial_rpy_rad)
    return t, sc, visible


def _sitl(args):
    """One start at the SITL rung: ``sitl run`` in a fresh folder, scored from its
    summary.json."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    rung, path_name, height, lateral, yaw_off, tilt, duration, seed = args
    if seed > 0:  # a perturbed start, as the ladder's
        lateral = lateral + float(np.random.default_rng(seed).uniform(-0.3, 0.3))
        height = height + float(np.random.default_rng(seed + 100).uniform(-0.3, 0.3))
    t, sc, visible = sitl_table(args_scenario[0], path_name, height, lateral, yaw_off, tilt,
                                seed + 1, args_scenario[2], args_scenario[1])
    if not visible:
        return args, "not in view", None, 0.0, 0
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="roa-") as d:
        toml = Path(d) / "start.toml"
        toml.write_text(scenario.dumps(t))
        t0 = time.perf_counter()
        env = dict(os.environ, PYTHONPATH=str(root))
        subprocess.run(["nice", "-n", "19", sys.executable, "-m", "vtrack.cli", "run",
                        str(toml), "--duration", f"{duration:g}", "--out", f"{d}/run",
                        "--no-progress", "--no-report"], env=env, cwd=d,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=3600)
        wall = time.perf_counter() - t0
        keep = os.environ.get("VTRACK_ROA_KEEP")  # a folder: keep each flight's run there
        if keep:
            import shutil
            name = f"{path_name}_{height:g}_{lateral:g}_{yaw_off:.2f}_{tilt:g}_s{seed}"
            shutil.copytree(Path(d) / "run", Path(keep) / name.replace(" ", "-"),
                            dirs_exist_ok=True)
        try:
            s = json.loads((Path(d) / "run" / "summary.json").read_text())
        except (OSError, ValueError):
            return args, "error: no summary.json", None, wall, 0
    if s.get("interrupted") and not s.get("diverged"):
        return args, f"error: {s.get('stop_reason')}", None, wall, 0
    tr = s.get("tracking") or {}
    rms, mx = tr.get("position_error_rms_m"), tr.get("position_error_max_m")
    ev = [str(e[1]) for e in s.get("companion_events", [])]
    reacq = sum(e.startswith("re-acquired") for e in ev)
    ended = any(e.startswith(("stopped streaming", "search gave up", "Vision lost"))
                for e in ev) or any("holding" in e for e in ev)
    if s.get("diverged") or mx is None or mx > 5.0:
        cls = "diverged"
    elif mx > 2.0:  # neither converged nor far away: lost if the companion said so
        cls = "lost" if ended or reacq else "diverged"
    else:
        cls = "converged"
    return args, cls, rms, wall, reacq


def one(args):
    if args[0] == "sitl":
        try:
            return _sitl(args)
        except Exception as e:
            return args, f"error: {type(e).__name__}: {e}", None, 0.0, 0
    try:
        return _one(args)
    except Exception as e:  # reported as a row (an exception may not pickle back)
        return args, f"error: {type(e).__name__}: {e}", None, 0.0, 0


def _one(args):
    rung, path_name, height, lateral, yaw_off, tilt, duration, seed = args
    base = scenario.load(args_scenario[0])
    base = dataclasses.replace(base, seed=seed)
    if args_scenario[1] is not None:
        base = dataclasses.replace(base, controller=dataclasses.replace(
            base.controller, position_error_limit=args_scenario[1]))
    opts = args_scenario[2]
    c = base.controller
    base = dataclasses.replace(base, controller=dataclasses.replace(
        c, reacquire=dataclasses.replace(c.reacquire, enabled=c.reacquire.enabled or
                                         opts["reacquire"]),
        visibility=dataclasses.replace(c.visibility, enabled=c.visibility.enabled or
                                       opts["visibility"],
                                       limiter=opts.get("limiter") or c.visibility.limiter,
                                       margin_px=c.visibility.margin_px if
                                       opts.get("vis_margin") is None else opts["vis_margin"],
                                       leader_motion=opts.get("leader_motion") or
                                       c.visibility.leader_motion,
                                       leader_speed_max_m_s=c.visibility.leader_speed_max_m_s
                                       if opts.get("leader_speed_max") is None else
                                       opts["leader_speed_max"])))
    c = base.controller
    c = dataclasses.replace(c, **{key: conv(opts[opt]) for opt, (key, conv)
                                  in CONTROLLER_OPTS.items() if opts.get(opt)})
    if opts.get("search_after"):
        c = dataclasses.replace(c, reacquire=dataclasses.replace(
            c.reacquire, search_after_s=opts["search_after"]))
    if opts.get("settle_law"):
        c = dataclasses.replace(c, reacquire=dataclasses.replace(
            c.reacquire, settle_xbar_h=opts["settle_law"][0],
            settle_e_theta_rad=opts["settle_law"][1]))
    base = dataclasses.replace(base, controller=c)
    loss = opts["loss"] or base.controller.reacquire.enabled
    if seed > 0:  # a perturbed start, as the ladder's
        lateral = lateral + float(np.random.default_rng(seed).uniform(-0.3, 0.3))
        height = height + float(np.random.default_rng(seed + 100).uniform(-0.3, 0.3))
    sc, visible = scenario_for(base, path_name, height, lateral, yaw_off, tilt)
    if not visible:
        return args, "not in view", None, 0.0, 0
    t0 = time.perf_counter()
    try:
        log = _run_seed(sc, duration, vision=rung == "vision", loss=loss)
    except (FloatingPointError, ValueError, np.linalg.LinAlgError):
        return args, "diverged", None, time.perf_counter() - t0, 0
    wall = time.perf_counter() - t0
    LAST.update(log=log, sc=sc)  # for a diagnostic script (bench/line_stops.py)
    d = sc.follow.desired_height_m
    x_s = np.array([0.0, 0.0, d])
    pos = np.array([np.linalg.norm(d * xh + (exp_so3(e) - np.eye(3)) @ x_s)
                    for xh, e in zip(log.xbar_h, log.e_theta)])
    late = log.t >= min(20.0, 0.6 * duration)
    lost = bool(np.any(~log.in_view[log.t >= 1.0]))
    reacq = sum(str(e[1]).startswith("re-acquired") for e in (log.events or []))
    ended = loss and log.mode is not None and log.mode[-1] == 3  # stopped / gave up
    if ended:
        cls = "lost"
    elif not np.all(np.isfinite(pos)) or pos[late].max() > 5.0:
        cls = "diverged"
    elif lost and pos[late].max() > 2.0:
        cls = "lost"
    else:
        cls = "converged"
    rms = float(np.sqrt(np.mean(pos[late] ** 2))) if np.all(np.isfinite(pos)) else None
    return args, cls, rms, wall, reacq


LAST: dict = {}  # the last _one's ModelLog and Scenario

# scenario, position_error_limit override, options
# the options that set one controller key each, as they are applied to a scenario (SITL:
# its TOML; model: its dataclass): option -> (controller key, conversion)
_same = lambda v: v  # noqa: E731
CONTROLLER_OPTS = {
    "limit_speed": ("position_error_limit_speed_m_s", _same),
    "fade_mismatch": ("feedforward_fade_mismatch_m_s", list),
    "fade_down": ("feedforward_fade_down_m_s2", _same),
    "fade_up": ("feedforward_fade_up_m_s2", _same),
    "observer": ("feedforward_velocity_observer", list),
    "recovery": ("feedforward_recovery_frames", int),
    "observer_drift": ("feedforward_observer_drift_s", float),
    "accel_max": ("leader_accel_max_m_s2", float),
    "accel_gate": ("feedforward_accel_gate", float),
    "fade_confident": ("feedforward_fade_confident_m_s2", float),
    "yaw_lever": ("feedforward_mismatch_yaw_lever_m", float),
    "drift_gate": ("feedforward_observer_drift_gate", float),
}

args_scenario = ["leader-follow", None, {"loss": False, "reacquire": False, "visibility": False}]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rung", choices=("model", "vision", "sitl"), default="model")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--quick", action="store_true", help="a coarser grid (heights 5, 10, "
                    "15; yaw 0, ±π/2, π; no lateral offset, no tilt)")
    ap.add_argument("--scenario", default="leader-follow")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--heights", default=None, help="comma list (m above the leader)")
    ap.add_argument("--yaws", type=int, default=None, help="yaw offsets: N evenly over ±π")
    ap.add_argument("--yaw-values", default=None, help="comma list of yaw offsets (rad)")
    ap.add_argument("--cells", default=None, help="instead of the grid: ';'-separated "
                    "cells 'path,height,lateral,yaw,tilt' (each with --seeds starts)")
    ap.add_argument("--paths", default=None, help="comma list of: " + ", ".join(PATHS))
    ap.add_argument("--seeds", type=int, default=1, help="starts per grid point (0: as is)")
    ap.add_argument("--position-error-limit", type=float, default=None)
    ap.add_argument("--loss", action="store_true", help="the companion's hold/stop rules")
    ap.add_argument("--reacquire", action="store_true", help="controller.reacquire on")
    ap.add_argument("--visibility", action="store_true", help="controller.visibility on")
    ap.add_argument("--limit-speed", type=float, default=None, metavar="V",
                    help="controller.position_error_limit_speed_m_s (the limit widened "
                    "while the feed-forward is faded)")
    ap.add_argument("--fade-mismatch", default=None, metavar="FULL,ZERO",
                    help="controller.feedforward_fade_mismatch_m_s (m/s)")
    ap.add_argument("--search-after", type=float, default=None, metavar="S",
                    help="controller.reacquire.search_after_s (the search starts after S "
                    "s lost instead of companion.loss_hold_s)")
    ap.add_argument("--settle-law", default=None, metavar="XBAR,ETHETA",
                    help="controller.reacquire.settle_xbar_h, settle_e_theta_rad (re-engage "
                    "on the law's own errors too)")
    ap.add_argument("--fade-down", type=float, default=None, metavar="A",
                    help="controller.feedforward_fade_down_m_s2 (m/s²)")
    ap.add_argument("--limiter", choices=("project", "scale"), default=None,
                    help="controller.visibility.limiter (with --visibility)")
    ap.add_argument("--vis-margin", type=float, default=None, metavar="PX",
                    help="controller.visibility.margin_px (with --visibility)")
    ap.add_argument("--leader-motion", choices=("none", "fed", "estimate"), default=None,
                    help="controller.visibility.leader_motion (with --visibility): the "
                    "leader's predicted image motion in the limiter (roa10)")
    ap.add_argument("--leader-speed-max", type=float, default=None, metavar="V",
                    help="controller.visibility.leader_speed_max_m_s (with --visibility): "
                    "the unknown part of a leader speed ≤ V as a margin reserve (roa10)")
    ap.add_argument("--fade-up", type=float, default=None, metavar="A",
                    help="controller.feedforward_fade_up_m_s2 (m/s², roa11)")
    ap.add_argument("--observer", default=None, metavar="ALPHA,BETA[,GAMMA]",
                    help="controller.feedforward_velocity_observer (the feed-forward's own "
                    "leader-velocity observer, roa11)")
    ap.add_argument("--recovery", type=int, default=None, metavar="N",
                    help="controller.feedforward_recovery_frames (release the mismatch hold "
                    "after N agreeing frames, roa11)")
    ap.add_argument("--observer-drift", type=float, default=None, metavar="TAU",
                    help="controller.feedforward_observer_drift_s (the law's estimator "
                    "propagated with the observer's rates, pulled to it over TAU s, roa12)")
    ap.add_argument("--accel-max", type=float, default=None, metavar="A",
                    help="controller.leader_accel_max_m_s2 (the observer's γ state clipped "
                    "to the leader's acceleration bound, roa13)")
    ap.add_argument("--accel-gate", type=float, default=None, metavar="C",
                    help="controller.feedforward_accel_gate (γ learns only while c >= C, "
                    "roa13)")
    ap.add_argument("--fade-confident", type=float, default=None, metavar="A",
                    help="controller.feedforward_fade_confident_m_s2 (the fed velocity's "
                    "slew while c = 1, roa13)")
    ap.add_argument("--yaw-lever", type=float, default=None, metavar="L",
                    help="controller.feedforward_mismatch_yaw_lever_m (the mismatch's "
                    "rotation about the optical axis at L m instead of d*, roa13)")
    ap.add_argument("--drift-gate", type=float, default=None, metavar="C",
                    help="controller.feedforward_observer_drift_gate (the law's estimator "
                    "driven only while c >= C, roa13)")
    ap.add_argument("--laterals", default=None, help="comma list (m, leader's right)")
    ap.add_argument("--tilts", default=None, help="comma list (rad, initial roll)")
    ap.add_argument("--ratio-to", type=float, default=None, metavar="R",
                    help="count converged runs with RMS within 2 R (m)")
    a = ap.parse_args()
    args_scenario[0] = a.scenario
    args_scenario[1] = a.position_error_limit
    args_scenario[2] = {"loss": a.loss, "reacquire": a.reacquire, "visibility": a.visibility,
                        "limit_speed": a.limit_speed, "search_after": a.search_after,
                        "fade_mismatch": None if a.fade_mismatch is None else
                        [float(x) for x in a.fade_mismatch.split(",")],
                        "settle_law": None if a.settle_law is None else
                        [float(x) for x in a.settle_law.split(",")],
                        "fade_down": a.fade_down, "limiter": a.limiter,
                        "vis_margin": a.vis_margin, "leader_motion": a.leader_motion,
                        "leader_speed_max": a.leader_speed_max, "fade_up": a.fade_up,
                        "observer": None if a.observer is None else
                        [float(x) for x in a.observer.split(",")],
                        "recovery": a.recovery, "observer_drift": a.observer_drift,
                        "accel_max": a.accel_max, "accel_gate": a.accel_gate,
                        "fade_confident": a.fade_confident, "yaw_lever": a.yaw_lever,
                        "drift_gate": a.drift_gate}
    extra = "".join(f" --{k.replace('_', '-')} {shlex.quote(str(v))}" for k, v in vars(a).items()
                    if k in ("heights", "yaws", "yaw_values", "paths", "position_error_limit",
                             "limit_speed", "search_after", "fade_mismatch", "laterals",
                             "settle_law", "fade_down", "limiter", "vis_margin", "leader_motion", "leader_speed_max",
                             "tilts", "cells", "fade_up", "observer", "recovery",
                             "observer_drift", "accel_max", "accel_gate", "fade_confident",
                             "yaw_lever", "drift_gate")
                    and v is not None)
    extra += "".join(f" --{k}" for k in ("loss", "reacquire", "visibility") if getattr(a, k))
    extra += "" if a.ratio_to is None else f" --ratio-to {a.ratio_to:g}"
    extra += f" --jobs {a.jobs}"
    print(f"command: python bench/region_of_attraction.py --rung {a.rung} --duration "
          f"{a.duration:g}{' --quick' if a.quick else ''} --scenario {a.scenario} "
          f"--seeds {a.seeds}{extra}", flush=True)
    heights = [5.0, 10.0, 15.0] if a.quick else [5.0, 7.5, 10.0, 12.5, 15.0]
    if a.heights:
        heights = [float(h) for h in a.heights.split(",")]
    laterals = [0.0] if a.quick else [0.0, 2.0]
    yaws = [0.0, math.pi / 2, math.pi, -math.pi / 2] if a.quick else \
        [0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4, math.pi, -3 * math.pi / 4,
         -math.pi / 2, -math.pi / 4]
    if a.yaws:
        yaws = [-math.pi + 2 * math.pi * (k + 0.5) / a.yaws for k in range(a.yaws)]
    if a.yaw_values:
        yaws = [float(x) for x in a.yaw_values.split(",")]
    tilts = [0.0] if a.quick else [0.0, 0.2]
    if a.laterals:
        laterals = [float(x) for x in a.laterals.split(",")]
    if a.tilts:
        tilts = [float(x) for x in a.tilts.split(",")]
    paths = a.paths.split(",") if a.paths else list(PATHS)
    bad = [p for p in paths if p not in PATHS]
    if bad:
        raise SystemExit(f"region_of_attraction: unknown path {bad[0]!r} (known: "
                         f"{', '.join(PATHS)})")
    jobs = [(a.rung, p, h, lat, y, tl, a.duration, s) for p in paths for h, lat, y, tl in
            itertools.product(heights, laterals, yaws, tilts) for s in range(a.seeds)]
    if a.cells:
        cells = [c.split(",") for c in a.cells.split(";")]
        bad = [c[0] for c in cells if c[0] not in PATHS or len(c) != 5]
        if bad:
            raise SystemExit(f"region_of_attraction: bad cell for path {bad[0]!r}")
        jobs = [(a.rung, c[0], float(c[1]), float(c[2]), float(c[3]), float(c[4]),
                 a.duration, s) for c in cells for s in range(a.seeds)]
        paths = list(dict.fromkeys(c[0] for c in cells))
    res = []
    with mp.Pool(a.jobs) as pool:
        for r in pool.imap_unordered(one, jobs):  # each as it ends (long SITL sweeps)
            res.append(r)
            _, p, h, lat, y, tl, _dur, sd = r[0]
            print(f"  [{len(res)}/{len(jobs)}] {p}, {h:g}, {lat:g}, {y:+.2f}, {tl:g}, {sd}: "
                  f"{r[1]}" + (f", {r[2]:.3f} m" if r[2] is not None else "") +
                  f", {r[3]:.0f} s wall", flush=True)
    print(f"\n{len(jobs)} starts × paths, {a.rung} rung, {a.duration:g} s; position RMS "
          "after 20 s for the converged")
    two = "" if a.ratio_to is None else f" within 2×{a.ratio_to:g} m |"
    print("| path | in view | converged | lost | diverged | position RMS median / max (m) "
          "| re-acquisitions |" + two)
    print("|---|---|---|---|---|---|---|" + ("---|" if two else ""))
    for p in paths:
        rows = [r for r in res if r[0][1] == p and r[1] != "not in view"]
        c = [r for r in rows if r[1] == "converged"]
        rms = [r[2] for r in c if r[2] is not None]
        print(f"| {p} | {len(rows)} | {len(c)} | {sum(r[1] == 'lost' for r in rows)} | "
              f"{sum(r[1] == 'diverged' for r in rows)} | "
              + (f"{np.median(rms):.3f} / {np.max(rms):.3f}" if rms else "–") +
              f" | {sum(r[4] for r in rows)} |" +
              ("" if a.ratio_to is None else
               f" {sum(x <= 2 * a.ratio_to for x in rms)} |"))
    print("\nnot converged (path, height m, lateral m, yaw offset rad, tilt rad, seed → class):")
    for r in res:
        if r[1] in ("lost", "diverged") or r[1].startswith("error"):
            _, p, h, lat, y, tl, _dur, sd = r[0]
            print(f"  {p}, {h:g}, {lat:g}, {y:+.2f}, {tl:g}, {sd} → {r[1]}"
                  + (f" (RMS {r[2]:.3f} m)" if r[2] is not None else ""))
    print("\nall runs (path, height, lateral, yaw, tilt, seed: class, RMS m, wall s):")
    for r in res:
        _, p, h, lat, y, tl, _dur, sd = r[0]
        if r[1] != "not in view":
            print(f"  {p}, {h:g}, {lat:g}, {y:+.2f}, {tl:g}, {sd}: {r[1]}, "
                  + (f"{r[2]:.3f}" if r[2] is not None else "–") + f", {r[3]:.0f}")


if __name__ == "__main__":
    main()
