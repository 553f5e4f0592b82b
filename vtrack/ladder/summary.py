"""A run's ``summary.json``: the tracking figures from ground truth, the field list, a check.

``tracking(truth, sc)`` scores a leader-follow flight from its ``/truth`` samples
(``vtrack.logs.reader.load(path)["/truth"]``, the objects or ``(t, obj)`` pairs): over the
window [start, end], start = ``window_start_s`` (20 s) of simulation time, or half the
flight if it lasted less than twice that, end = the last sample, the position error
‖x_CL^C − x_CL*^C‖ (m) and the orientation error ‖log R_L^C (R_L*^C)ᵀ‖ (rad), for the
desired pose of the scenario: the leader d* = ``follow.desired_height_m`` straight below
the camera, aligned (x_CL* = [0, 0, d*], R_L*^C = I).  The poses are those of
``vtrack.geometry.camera.camera_pose``, ``vtrack.geometry.pantilt.R_F_C`` and
``vtrack.geometry.relative.leader_in_camera`` (docs/CONVENTIONS.md).  A flight is ``diverged``
when a sample in the window has a non-finite value or its position error exceeds 5 m.

``FIELDS`` documents every key of ``summary.json`` (docs/LOGS.md lists them, keep the two
in sync); ``validate(summary)`` returns its problems: missing required keys, wrong types.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["tracking", "desired_pose", "error_series", "window", "effort", "effort_from_series", "FIELDS", "REQUIRED", "validate",
           "velocity_estimate",
           "DIVERGED_POSITION_ERROR_M", "AT_LIMIT_TOLERANCE", "fields_table"]

DIVERGED_POSITION_ERROR_M = 5.0
AT_LIMIT_TOLERANCE = 1e-3  # a command within this fraction of its limit counts as at it


# --------------------------------------------------------------------------- errors

def _samples(truth) -> list[dict]:
    """Accept the objects themselves or the reader's ``(t_s, obj)`` pairs."""
    return [d[1] if isinstance(d, (tuple, list)) else d for d in truth]


def _finite(d: dict) -> bool:
    for v in d.values():
        if isinstance(v, bool) or v is None or isinstance(v, str):
            continue
        if isinstance(v, dict):
            if not _finite(v):
                return False
            continue
        try:
            if not np.all(np.isfinite(np.asarray(v, dtype=float))):
                return False
        except (TypeError, ValueError):
            return False
    return True


def desired_pose(sc):
    """``(x_CL*^C, R_L*^C, d*)`` of a leader-follow scenario: [0, 0, d*] and I for the
    seed's pose, the aimed view of ``follow.desired_offset_m`` otherwise
    (vtrack/geometry/formation.py)."""
    from vtrack.geometry.formation import desired_view

    d_star = float(sc.follow.desired_height_m)
    _p, _pan, _tilt, x, R = desired_view(sc.follow.desired_offset_m, d_star)
    return x, R, d_star


def _errors(d: dict, d_star: float, x_CLs=None, R_Ls=None) -> tuple[float, float]:
    """(‖x_CL − x_CL*‖ m, ‖log R_L^C (R_L*^C)ᵀ‖ rad) of one truth sample, as
    tests/test_companion.py ``_true_errors``; NaN for a sample whose poses are not finite.
    Default desired pose: x_CL* = [0, 0, d*], R_L*^C = I."""
    from vtrack.geometry.camera import camera_pose
    from vtrack.geometry.pantilt import R_F_C
    from vtrack.geometry.relative import leader_in_camera
    from vtrack.geometry.so3 import log_so3

    try:
        x_IF = np.asarray(d["x_IF_I"], dtype=float)
        R_IF = np.asarray(d["R_I_F"], dtype=float).reshape(3, 3)
        x_IL = np.asarray(d["x_IL_I"], dtype=float)
        R_IL = np.asarray(d["R_I_L"], dtype=float).reshape(3, 3)
        pan, tilt = float(d["pan"]), float(d["tilt"])
    except KeyError as e:
        raise ValueError(f"truth sample at t={d.get('t')} has no {e.args[0]!r} "
                         "(a leader-follow /truth carries x_IL_I and R_I_L)") from None
    if not (np.all(np.isfinite(x_IF)) and np.all(np.isfinite(R_IF)) and np.all(np.isfinite(x_IL))
            and np.all(np.isfinite(R_IL)) and math.isfinite(pan) and math.isfinite(tilt)):
        return math.nan, math.nan
    x_IC, R_IC = camera_pose(x_IF, R_IF, R_F_C(pan, tilt))
    x_CL, R_LC = leader_in_camera(x_IC, R_IC, x_IL, R_IL)
    x_s = np.array([0.0, 0.0, d_star]) if x_CLs is None else x_CLs
    R_s = np.eye(3) if R_Ls is None else R_Ls
    return (float(np.linalg.norm(x_CL - x_s)), float(np.linalg.norm(log_so3(R_LC @ R_s.T))))


def error_series(truth, sc):
    """``(t, pos_err, ori_err)`` arrays (s, m, rad) for every truth sample of a
    leader-follow flight (NaN where a sample is not finite)."""
    if sc.mode != "leader-follow":
        raise ValueError(f"error_series: scenario mode {sc.mode!r}: only leader-follow "
                         "has a leader to score against")
    x_s, R_s, d_star = desired_pose(sc)
    rows = _samples(truth)
    t = np.array([float(d["t"]) for d in rows], dtype=float)
    e = np.array([_errors(d, d_star, x_s, R_s) for d in rows], dtype=float).reshape(-1, 2)
    return t, e[:, 0], e[:, 1]


def window(t_end: float, window_start_s: float = 20.0) -> list[float]:
    """[start, end]: start = ``window_start_s``, or half the flight when it lasted less
    than twice that; end = the last sample."""
    start = window_start_s if t_end >= 2.0 * window_start_s else 0.5 * t_end
    return [float(start), float(t_end)]


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else None


def _max(x):
    return float(np.max(x)) if len(x) else None


def tracking(truth, sc, window_start_s: float = 20.0) -> dict:
    """The ``tracking`` block of ``summary.json`` (see ``FIELDS``) from ground truth."""
    rows = _samples(truth)
    empty = {"window_s": None, "position_error_rms_m": None, "position_error_max_m": None,
             "orientation_error_rms_rad": None, "orientation_error_max_rad": None,
             "samples": 0, "nonfinite_samples": 0, "diverged": False}
    if not rows:
        return {**empty, "note": "no ground truth in the log"}
    t_all = np.array([float(d["t"]) for d in rows])
    t_end = float(np.nanmax(t_all)) if np.any(np.isfinite(t_all)) else 0.0
    win = window(t_end, window_start_s)
    sel = [d for d, t in zip(rows, t_all) if win[0] <= t <= win[1]]
    if sc.mode != "leader-follow":
        return {**empty, "window_s": win, "samples": len(sel),
                "note": f"tracking figures for this mode ({sc.mode}): not implemented"}
    t, pe, oe = error_series(sel, sc)
    finite_rows = np.array([_finite(d) for d in sel], dtype=bool)
    ok = finite_rows & np.isfinite(pe) & np.isfinite(oe)
    diverged = bool((~ok).any() or (pe[ok] > DIVERGED_POSITION_ERROR_M).any())
    return {"window_s": win,
            "position_error_rms_m": _rms(pe[ok]), "position_error_max_m": _max(pe[ok]),
            "orientation_error_rms_rad": _rms(oe[ok]), "orientation_error_max_rad": _max(oe[ok]),
            "samples": len(sel), "nonfinite_samples": int((~ok).sum()), "diverged": diverged}


def effort(truth, sc, window_start_s: float = 20.0, t_from: float | None = None) -> dict:
    """The ``effort`` block of ``summary.json`` (see ``FIELDS``): what the actuators were
    asked for, from the applied (saturated) ``u1`` (N, ≤ 0 lifts) and ``tau`` (N·m, body
    FRD) of the ``/truth`` samples in the scoring window of :func:`tracking` (or from
    ``t_from`` to the end).  See :func:`effort_from_series`."""
    rows = [d for d in _samples(truth) if "u1" in d and "tau" in d]
    if not rows:
        return {**_EFFORT_EMPTY, "note": "no u1/tau in the ground truth"}
    t = np.array([float(d["t"]) for d in rows])
    u1 = np.array([float(d["u1"]) for d in rows], dtype=float)
    tau = np.array([d["tau"] for d in rows], dtype=float).reshape(-1, 3)
    return effort_from_series(t, u1, tau, sc, window_start_s, t_from)


_EFFORT_EMPTY = {"window_s": None, "samples": 0, "at_limit_fraction": None,
                 "any_torque_at_limit_fraction": None, "torque_rms_n_m": None,
                 "torque_max_abs_n_m": None, "u1_mean_n": None, "u1_rms_dev_n": None,
                 "torque_sign_changes_per_s": None}


def effort_from_series(t, u1, tau, sc, window_start_s: float = 20.0,
                       t_from: float | None = None) -> dict:
    """Effort figures of applied inputs sampled at times ``t`` (s): ``u1`` (N,),
    ``tau`` (N, 3) N·m.  Limits are the scenario's: u1 in [−thrust_max, 0], each torque
    ±torque_max (seed section 5); a sample is at a limit within ``AT_LIMIT_TOLERANCE`` of
    it.  Sign changes are counted between successive samples, per second of the window:
    at 50 Hz truth a period-2 oscillation at the 250 Hz control rate shows as a sign
    change at every sample, 50/s, so compare rungs at the same sampling rate."""
    t = np.asarray(t, dtype=float)
    u1 = np.asarray(u1, dtype=float)
    tau = np.asarray(tau, dtype=float).reshape(-1, 3)
    if not len(t):
        return {**_EFFORT_EMPTY, "note": "no samples"}
    t_end = float(np.nanmax(t))
    win = window(t_end, window_start_s) if t_from is None else [float(t_from), t_end]
    sel = (t >= win[0]) & (t <= win[1]) & np.isfinite(u1) & np.all(np.isfinite(tau), axis=1)
    u1, tau, ts = u1[sel], tau[sel], t[sel]
    if not len(ts):
        return {**_EFFORT_EMPTY, "window_s": win, "note": "no finite samples in the window"}
    v = sc.vehicle
    f_max, t_max = float(v.thrust_max_n), float(v.torque_max_n_m)
    u1_lim = (u1 <= -f_max * (1 - AT_LIMIT_TOLERANCE)) | (u1 >= -f_max * AT_LIMIT_TOLERANCE)
    tau_lim = np.abs(tau) >= t_max * (1 - AT_LIMIT_TOLERANCE)
    span = float(ts[-1] - ts[0]) if len(ts) > 1 else 0.0
    changes = (tau[1:] * tau[:-1] < 0).sum(axis=0)
    hover = float(v.mass_kg) * float(v.gravity_m_s2)
    return {"window_s": win, "samples": int(len(ts)),
            "at_limit_fraction": {"u1": float(u1_lim.mean()),
                                  "tau_x": float(tau_lim[:, 0].mean()),
                                  "tau_y": float(tau_lim[:, 1].mean()),
                                  "tau_z": float(tau_lim[:, 2].mean())},
            "any_torque_at_limit_fraction": float(tau_lim.any(axis=1).mean()),
            "torque_rms_n_m": [float(x) for x in np.sqrt(np.mean(tau ** 2, axis=0))],
            "torque_max_abs_n_m": [float(x) for x in np.max(np.abs(tau), axis=0)],
            "u1_mean_n": float(np.mean(u1)),
            "u1_rms_dev_n": float(np.sqrt(np.mean((u1 + hover) ** 2))),
            "torque_sign_changes_per_s": ([float(c / span) for c in changes] if span > 0
                                          else None)}


def velocity_estimate(states, truth, sc, window_start_s: float = 20.0,
                      desired_truth=None, t0: float | None = None) -> dict:
    """The ``estimator`` block of ``summary.json`` (see ``FIELDS``): the velocity the
    companion reports in ``/companion/state``'s ``feedforward`` block against the truth,
    over the tracking window.  Leader-follow: ``leader_velocity_m_s`` (the estimator's
    v̂_L^I, vtrack/companion/estimator/leader_velocity.py) against /truth's ``v_IL_I`` at
    the nearest truth sample; track: ``desired_velocity_m_s`` (from the recorded
    sequence) against the recording flight's velocity at t − ``t0`` (central difference
    of its ``x_IF_I``)."""
    key = "desired_velocity_m_s" if sc.mode == "track" else "leader_velocity_m_s"
    empty = {"window_s": None, "velocity_error_rms_m_s": None, "velocity_error_max_m_s": None,
             "samples": 0}
    st = [d for d in _samples(states) if isinstance(d.get("feedforward"), dict)
          and d["feedforward"].get(key) is not None]
    rows = _samples(truth)
    if not st or not rows:
        return {**empty, "note": "no velocity estimate in /companion/state" if not st else
                "no ground truth in the log"}
    t_end = max(float(d["t"]) for d in rows)
    win = window(t_end, window_start_s)
    if sc.mode == "track":
        ref = _samples(desired_truth or [])
        if not ref or t0 is None:
            return {**empty, "window_s": win, "note": "no recording truth to compare with"}
        tr = np.array([float(d["t"]) for d in ref])
        tr = tr - tr[0]
        xr = np.array([d["x_IF_I"] for d in ref], dtype=float).reshape(-1, 3)
        vr = np.gradient(xr, tr, axis=0)

        def truth_v(t):
            return np.array([np.interp(t - t0, tr, vr[:, i]) for i in range(3)])
    else:
        tt = np.array([float(d["t"]) for d in rows])
        vt = [d.get("v_IL_I") for d in rows]

        def truth_v(t):
            v = vt[int(np.argmin(np.abs(tt - t)))]
            return None if v is None else np.asarray(v, dtype=float)
    err = []
    for d in st:
        t = float(d["t"])
        if not (win[0] <= t <= win[1]):
            continue
        v = truth_v(t)
        if v is not None:
            err.append(float(np.linalg.norm(np.asarray(d["feedforward"][key], float) - v)))
    err = np.array(err)
    err = err[np.isfinite(err)]
    return {"window_s": win, "velocity_error_rms_m_s": _rms(err),
            "velocity_error_max_m_s": _max(err), "samples": int(len(err))}


def track_errors(truth, desired_truth, t0: float):
    """Trajectory tracking (Appendix I) from ground truth: for each sample of ``truth``
    at t ≥ t0, ‖x_IF − x_IF_d(t − t0)‖ (m) against the recording flight's truth
    ``desired_truth`` (its time origin its first sample), and the camera's orientation
    error ‖log(R_I^Cd R_C^I)‖ (rad) against the desired camera.  Returns (t, pos, ori)."""
    from vtrack.geometry.pantilt import R_F_C
    from vtrack.geometry.so3 import log_so3

    des = _samples(desired_truth)
    td = np.array([float(d["t"]) for d in des])
    td = td - td[0]
    xd = np.array([d["x_IF_I"] for d in des], dtype=float)
    Rcd = [np.array(d["R_I_F"]).reshape(3, 3) @ R_F_C(d["pan"], d["tilt"]) for d in des]
    out_t, pos, ori = [], [], []
    for d in _samples(truth):
        t = float(d["t"]) - t0
        if t < 0 or t > td[-1]:
            continue
        k = int(min(max(np.searchsorted(td, t) - 1, 0), len(td) - 2))
        a = (t - td[k]) / max(td[k + 1] - td[k], 1e-9)
        x_d = (1 - a) * xd[k] + a * xd[k + 1]
        Rc = np.array(d["R_I_F"]).reshape(3, 3) @ R_F_C(d["pan"], d["tilt"])
        out_t.append(float(d["t"]))
        pos.append(float(np.linalg.norm(np.array(d["x_IF_I"], dtype=float) - x_d)))
        ori.append(float(np.linalg.norm(log_so3(Rcd[k if a < 0.5 else k + 1].T @ Rc))))
    return np.array(out_t), np.array(pos), np.array(ori)


def tracking_track(truth, desired_truth, t0: float, window_start_s: float = 20.0) -> dict:
    """The ``tracking`` block for a trajectory-tracking run (see :func:`track_errors`);
    the window starts ``window_start_s`` after the tracker engaged (or at half the
    tracked time when that is shorter than twice it)."""
    t, pe, oe = track_errors(truth, desired_truth, t0)
    if not len(t):
        return {"window_s": None, "position_error_rms_m": None, "position_error_max_m": None,
                "orientation_error_rms_rad": None, "orientation_error_max_rad": None,
                "samples": 0, "nonfinite_samples": 0, "diverged": False,
                "note": "no tracked samples"}
    w = window(float(t[-1] - t0), window_start_s)
    sel = (t - t0 >= w[0]) & (t - t0 <= w[1])
    ok = sel & np.isfinite(pe) & np.isfinite(oe)
    return {"window_s": [w[0] + t0, w[1] + t0], "engaged_at_s": t0,
            "position_error_rms_m": _rms(pe[ok]), "position_error_max_m": _max(pe[ok]),
            "orientation_error_rms_rad": _rms(oe[ok]), "orientation_error_max_rad": _max(oe[ok]),
            "samples": int(sel.sum()), "nonfinite_samples": int((sel & ~ok).sum()),
            "diverged": bool((sel & ~ok).any() or (pe[ok] > 3 * DIVERGED_POSITION_ERROR_M).any())}


# --------------------------------------------------------------------------- fields

FIELDS: dict[str, str] = {
    "scenario": "a shipped scenario's name, or the TOML path the run was started with",
    "seed": "random seed of the run (the scenario's seed unless overridden); null if unknown",
    "sim_time_s": "simulated time flown (s): the last /truth sample's t",
    "wall_time_s": "wall-clock duration of the flight (s), from the clock's start (sitl run's "
                   "t = 0 commands done) to its end",
    "startup_wall_s": "wall seconds from the children's start to the clock's start: imports, "
                      "sessions, the scene, the t = 0 commands (a reference loaded, a desired "
                      "sequence measured) while the clock is held at 0; not in wall_time_s; "
                      "null if the clock never started",
    "real_time_factor": "sim_time_s / wall_time_s (> 1: faster than real time); null if wall_time_s is 0",
    "diverged": "true if the flight diverged: tracking.diverged, or the run stopped on a non-finite state",
    "frames": "camera frames (object)",
    "frames.published": "frames the vehicle's camera published",
    "frames.processed": "frames the companion's vision processed",
    "frames.dropped": "frames published but never processed (late, skipped or lost on the way)",
    "vision": "the companion's vision (object)",
    "vision.ok": "processed frames that gave a measurement",
    "vision.lost": "processed frames that did not (pattern not found, rejected, corrupt JPEG)",
    "vision.latency_ms": "wall time the companion's vision took per frame, in ms (object); in lockstep a result is used --vision-latency (20 ms) of sim time after exposure regardless",
    "vision.latency_ms.p50": "median (ms); null if no frame was processed",
    "vision.latency_ms.p90": "90th percentile (ms); null if no frame was processed",
    "vision.latency_ms.p99": "99th percentile (ms); null if no frame was processed",
    "vision.exposure_to_command_ms": "from a frame's exposure to the first setpoint computed with it, in ms of the vehicle's clock (object; in real time at --speed 1, wall ms; in lockstep --vision-latency plus the wait for the next tick)",
    "vision.exposure_to_command_ms.p50": "median (ms); null if no setpoint used a frame",
    "vision.exposure_to_command_ms.p90": "90th percentile (ms); null if no setpoint used a frame",
    "vision.exposure_to_command_ms.p99": "99th percentile (ms); null if no setpoint used a frame",
    "realtime": "a real-time run's timing, as the companion measured it against its own monotonic clock (object; null in lockstep): vtrack/companion/realtime.py",
    "realtime.exposure_to_command_wall_ms": "from a frame's exposure to the moment the first setpoint computed with it was sent, wall ms (object: p50, p90, p99, max): the vehicle's sim time of exposure mapped to the companion's clock by the fastest telemetry arrival over 2 s (standard link: the TIMESYNC-mapped exposure to the TIMESYNC-mapped send, late by the video pipeline's least delay); null if no setpoint used a frame",
    "realtime.exposure_to_command_wall_ms.p50": "median (wall ms)",
    "realtime.exposure_to_command_wall_ms.p99": "99th percentile (wall ms)",
    "realtime.control_late_ms": "how late each control period started after its deadline, wall ms (object: p50, p90, p99, max)",
    "realtime.control_periods_skipped": "control periods skipped because a stall made the loop miss their deadline (never run back to back)",
    "realtime.control_stalls_over_50ms": "control periods that started more than 50 ms late",
    "tracking": "tracking figures from ground truth (object): vtrack.ladder.summary.tracking() for leader-follow, tracking_track() for track (errors ‖x_IF − x_IF_d(t − engaged_at_s)‖ against the recording flight's truth, and the camera's orientation against the desired camera's)",
    "tracking.engaged_at_s": "track mode: sim time the tracker engaged, the desired sequence's time origin",
    "tracking.window_s": "[start, end] of the scoring window, sim time (s): start 20 s, or half the flight if shorter than 40 s; end the last sample",
    "tracking.position_error_rms_m": "RMS over the window of ‖x_CL − x_CL*‖ (m), x_CL* = [0, 0, d*] in C; null if not computed",
    "tracking.position_error_max_m": "maximum over the window of ‖x_CL − x_CL*‖ (m); null if not computed",
    "tracking.orientation_error_rms_rad": "RMS over the window of ‖log R_L^C‖ (rad), R_L*^C = I; null if not computed",
    "tracking.orientation_error_max_rad": "maximum over the window of ‖log R_L^C‖ (rad); null if not computed",
    "tracking.samples": "/truth samples in the window",
    "tracking.nonfinite_samples": "samples in the window with a non-finite value (left out of the figures)",
    "tracking.diverged": "(moved to the top-level diverged) a non-finite sample, or a position error above 5 m (15 m in track mode), in the window",
    "tracking.note": "present when the figures are not computed, and why (e.g. trajectory-tracking mode)",
    "effort": "what the actuators were asked for, from /truth's applied u1 and tau in the scoring window (object): vtrack.ladder.summary.effort()",
    "effort.window_s": "[start, end] of the window, sim time (s): the tracking window",
    "effort.samples": "/truth samples in the window with finite u1 and tau",
    "effort.at_limit_fraction": "fraction of the samples at a limit, per input (object: u1, tau_x, tau_y, tau_z); u1 is at a limit at −thrust_max or 0 N, a torque at ±torque_max (within 0.1 %)",
    "effort.any_torque_at_limit_fraction": "fraction of the samples with at least one torque at ±torque_max",
    "effort.torque_rms_n_m": "RMS of τ_x, τ_y, τ_z over the window (N·m), body FRD",
    "effort.torque_max_abs_n_m": "largest |τ_x|, |τ_y|, |τ_z| over the window (N·m)",
    "effort.u1_mean_n": "mean u1 over the window (N, ≤ 0 lifts)",
    "effort.u1_rms_dev_n": "RMS of u1 + m g (N): the thrust's deviation from hover",
    "effort.torque_sign_changes_per_s": "sign changes of τ_x, τ_y, τ_z between successive samples, per second of the window; null if the window holds one sample",
    "effort.note": "present when the figures are not computed, and why",
    "estimator": "the companion's velocity estimate against the truth, from /companion/state's feedforward block in the tracking window (object): vtrack.ladder.summary.velocity_estimate()",
    "estimator.window_s": "[start, end] of the window, sim time (s): the tracking window",
    "estimator.velocity_error_rms_m_s": "RMS of ‖v̂ − v‖ (m/s): leader-follow the leader's estimated velocity (NED) against /truth's v_IL_I, track the desired velocity from the recorded sequence against the recording flight's; null if not computed",
    "estimator.velocity_error_max_m_s": "maximum of ‖v̂ − v‖ over the window (m/s); null if not computed",
    "estimator.samples": "/companion/state samples compared (10 Hz)",
    "estimator.note": "present when the figures are not computed, and why (e.g. no estimate: companion.estimator_drift_gain = 0)",
    "lockstep": "the vehicle's lockstep clock (object; null in real time)",
    "lockstep.ticks": "ticks the vehicle published and had acknowledged",
    "lockstep.timeouts": "waits for acks that ran out (--lockstep-timeout of silence): the vehicle stopped there",
    "lockstep.late_answers": "ticks answered only by a later tick's ack (an ack lost on the way; vtrack.wire.lockstep.AckGate.latest)",
    "lockstep.acks_ignored": "acks refused (malformed, or from a name beyond the --lockstep-clients first heard)",
    "failsafe_events": "failsafe and mode events as [t_s, text] pairs, in time order",
    "interrupted": "true if the run was stopped early (Ctrl-C, a process died, timeout)",
    "files": "the files written in the run folder (names relative to it)",
    "clock": "lockstep or realtime",
    "companion_events": "the companion's events as [t_s, text] (follow requested, vision acquired, OFFBOARD requested, holding, stopped streaming, ...)",
    "gcs_events": "the ground-station steps sitl run issued, as [t_s, 'gcs <command>: <answer>']",
    "stop_reason": "why the run stopped early (the signal, or the error); null if it did not",
    "exit_codes": "exit status of each child process ({vehicle, companion})",
    "cpu_s": "CPU seconds (user + sys, all threads) per process: {vehicle, companion} their "
             "whole run, sitl_run this process from the children's start to their end, "
             "sitl_run_summary this summary (reading flight.mcap); per simulated second the "
             "figure the machine's load moves least (bench/sitl_run.py)",
    "startup_cpu_s": "of cpu_s, the CPU seconds {vehicle, companion} spent before the clock "
                     "left step 0 (lockstep; the vehicle's also in real time); a value is "
                     "null if not known",
}

REQUIRED = ("scenario", "seed", "sim_time_s", "wall_time_s", "real_time_factor", "diverged",
            "frames.published", "frames.processed", "frames.dropped", "tracking.window_s",
            "tracking.position_error_rms_m", "tracking.position_error_max_m",
            "tracking.orientation_error_rms_rad")

_NUM, _INT, _STR, _BOOL, _OBJ, _LIST, _NULL = "number", "int", "str", "bool", "obj", "list", "null"

_TYPES = {
    "scenario": (_STR,), "seed": (_INT, _NULL), "sim_time_s": (_NUM,),
    "wall_time_s": (_NUM,), "real_time_factor": (_NUM, _NULL), "diverged": (_BOOL,),
    "frames": (_OBJ,), "frames.published": (_INT,), "frames.processed": (_INT,),
    "frames.dropped": (_INT,), "vision": (_OBJ,), "vision.ok": (_INT,), "vision.lost": (_INT,),
    "vision.latency_ms": (_OBJ,), "vision.latency_ms.p50": (_NUM, _NULL),
    "vision.latency_ms.p90": (_NUM, _NULL), "vision.latency_ms.p99": (_NUM, _NULL),
    "vision.exposure_to_command_ms": (_OBJ,),
    "vision.exposure_to_command_ms.p50": (_NUM, _NULL),
    "vision.exposure_to_command_ms.p90": (_NUM, _NULL),
    "vision.exposure_to_command_ms.p99": (_NUM, _NULL),
    "realtime": (_OBJ, _NULL), "realtime.exposure_to_command_wall_ms": (_OBJ, _NULL),
    "realtime.exposure_to_command_wall_ms.p50": (_NUM,),
    "realtime.exposure_to_command_wall_ms.p99": (_NUM,),
    "realtime.control_late_ms": (_OBJ, _NULL), "realtime.control_periods_skipped": (_INT,),
    "realtime.control_stalls_over_50ms": (_INT,),
    "tracking": (_OBJ,), "tracking.window_s": (_LIST, _NULL),
    "tracking.position_error_rms_m": (_NUM, _NULL),
    "tracking.position_error_max_m": (_NUM, _NULL),
    "tracking.orientation_error_rms_rad": (_NUM, _NULL),
    "tracking.orientation_error_max_rad": (_NUM, _NULL), "tracking.samples": (_INT,),
    "tracking.nonfinite_samples": (_INT,), "tracking.diverged": (_BOOL,),
    "tracking.note": (_STR,), "failsafe_events": (_LIST,), "interrupted": (_BOOL,),
    "files": (_LIST,), "clock": (_STR,), "companion_events": (_LIST,),
    "gcs_events": (_LIST,), "stop_reason": (_STR, _NULL), "exit_codes": (_OBJ,),
    "cpu_s": (_OBJ,), "startup_cpu_s": (_OBJ,), "startup_wall_s": (_NUM, _NULL),
    "tracking.engaged_at_s": (_NUM, _NULL),
    "effort": (_OBJ,), "effort.window_s": (_LIST, _NULL), "effort.samples": (_INT,),
    "effort.at_limit_fraction": (_OBJ, _NULL), "effort.any_torque_at_limit_fraction": (_NUM, _NULL),
    "effort.torque_rms_n_m": (_LIST, _NULL), "effort.torque_max_abs_n_m": (_LIST, _NULL),
    "effort.u1_mean_n": (_NUM, _NULL), "effort.u1_rms_dev_n": (_NUM, _NULL),
    "effort.torque_sign_changes_per_s": (_LIST, _NULL), "effort.note": (_STR,),
    "estimator": (_OBJ,), "estimator.window_s": (_LIST, _NULL),
    "estimator.velocity_error_rms_m_s": (_NUM, _NULL),
    "estimator.velocity_error_max_m_s": (_NUM, _NULL), "estimator.samples": (_INT,),
    "estimator.note": (_STR,),
    "lockstep": (_OBJ, _NULL), "lockstep.ticks": (_INT,), "lockstep.timeouts": (_INT,),
    "lockstep.late_answers": (_INT,), "lockstep.acks_ignored": (_INT,),
}
assert set(_TYPES) == set(FIELDS)

_NAMES = {_NUM: "a number", _INT: "an integer", _STR: "a string", _BOOL: "true or false",
          _OBJ: "an object", _LIST: "a list", _NULL: "null"}


def _is(v, kind) -> bool:
    if kind == _NULL:
        return v is None
    if kind == _BOOL:
        return isinstance(v, bool)
    if kind == _INT:
        return isinstance(v, int) and not isinstance(v, bool)
    if kind == _NUM:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind == _STR:
        return isinstance(v, str)
    if kind == _OBJ:
        return isinstance(v, dict)
    return isinstance(v, list)


_MISSING = object()


def _get(d, dotted):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return _MISSING
        d = d[part]
    return d


def fields_table() -> str:
    """The Markdown table of docs/LOGS.md's summary.json section, from ``FIELDS``,
    the types and ``REQUIRED`` (regenerate it with ``python -m vtrack.ladder.summary``;
    tests/test_flightlog.py checks the file holds it)."""
    rows = ["| key | type | required | what |", "|---|---|---|---|"]
    for key, what in FIELDS.items():
        kinds = " or ".join(_NAMES[k] for k in _TYPES[key])
        rows.append(f"| `{key}` | {kinds} | {'yes' if key in REQUIRED else ''} | {what} |")
    return "\n".join(rows) + "\n"


def validate(summary: dict) -> list[str]:
    """Problems of a ``summary.json`` object, as ``"key: problem"`` strings (none: [])."""
    if not isinstance(summary, dict):
        return [f"summary: must be an object, got {type(summary).__name__}"]
    problems = []
    for key in REQUIRED:
        if _get(summary, key) is _MISSING:
            problems.append(f"{key}: missing")
    for key, kinds in _TYPES.items():
        v = _get(summary, key)
        if v is _MISSING:
            continue
        if not any(_is(v, k) for k in kinds):
            want = " or ".join(_NAMES[k] for k in kinds)
            problems.append(f"{key}: must be {want}, got {type(v).__name__} {v!r:.60}")
            continue
        if _is(v, _INT) and key.startswith(("frames.", "vision.", "tracking.", "effort.", "realtime.")) and v < 0:
            problems.append(f"{key}: must be >= 0, got {v}")
        if _is(v, _NUM) and not math.isfinite(v):
            problems.append(f"{key}: must be finite, got {v}")
    win = _get(summary, "tracking.window_s")
    if isinstance(win, list) and not (len(win) == 2 and all(_is(x, _NUM) for x in win)):
        problems.append(f"tracking.window_s: must be [start, end] in s, got {win!r:.60}")
    ev = _get(summary, "failsafe_events")
    if isinstance(ev, list):
        for i, e in enumerate(ev):
            if not (isinstance(e, list) and len(e) == 2 and _is(e[0], _NUM) and _is(e[1], _STR)):
                problems.append(f"failsafe_events[{i}]: must be [t_s, text], got {e!r:.60}")
    files = _get(summary, "files")
    if isinstance(files, list) and not all(isinstance(f, str) for f in files):
        problems.append("files: must be a list of strings")
    return problems


if __name__ == "__main__":  # print the docs/LOGS.md table
    print(fields_table(), end="")
