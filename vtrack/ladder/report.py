"""``sitl report LOG [--out PNG]``: the seed's figures for a flight, from its log.

``draw_report(mcap_path, png_path, sc=None, title=None)`` reads ``/truth`` from a
``flight.mcap`` (docs/LOGS.md) and draws, in the manner of the seed's Figs. 3-6 (as
``vtrack.ladder.model_flight.plot_model_flight`` does for the model rung), a 2×3 figure:
the 3-D trajectories of leader and follower; the true position error x̄_h (30) and
orientation error e_θ (23) against time, from ground truth
(``vtrack.geometry.relative.leader_follow_errors``, desired pose: the leader d* below the
camera, aligned), with the scoring window of ``vtrack.ladder.summary.tracking`` shaded; the
control effort u1, τ applied; the pan-tilt rates; and the ideal image tracks of the
leader's eight features (``vtrack.geometry.camera.project``).  For a scenario that is not
leader-follow the error and feature panels give the follower's position instead.

The scenario comes from the log's metadata ("scenario") unless given.  ``main`` also
rewrites the ``tracking`` and ``effort`` blocks of a ``summary.json`` next to the log
(other keys kept).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["draw_report", "effort_panel", "main", "LogError", "resolve_log", "read_truth"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(Exception):
    """A log that cannot be reported on: missing, not MCAP, no /truth, unknown scenario."""


def resolve_log(path) -> Path:
    """A run folder (containing flight.mcap) or an .mcap file → the .mcap path."""
    p = Path(path)
    if p.is_dir():
        if not (p / "flight.mcap").is_file():
            raise LogError(f"{p}: a folder without flight.mcap")
        p = p / "flight.mcap"
    elif not p.exists():
        raise LogError(f"{p}: no such file or folder")
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise LogError(f"{p}: not an MCAP file (it does not start with the MCAP magic)")
    return p


def _salvage(mcap_path, topic: str):
    """Records of an unfinished log (a run that died before ``FlightRecorder.close``
    wrote the summary and footer), read front to back up to where it stops:
    ``(messages of topic, vtrack metadata)``.  The reader (``vtrack.logs.reader``) now
    recovers such logs itself; what it refuses is empty here."""
    from vtrack.logs.reader import load, metadata

    try:
        return ([obj for _, obj in load(mcap_path, topics=[topic]).get(topic, [])],
                metadata(mcap_path))
    except Exception:  # not readable at all
        return [], {}


def read_truth(mcap_path) -> list[dict]:
    """The ``/truth`` objects of a log, in write order; LogError if there are none.
    An unfinished log is read as far as it goes."""
    from vtrack.logs.reader import load

    try:
        truth = [obj for _, obj in load(mcap_path, topics=["/truth"]).get("/truth", [])]
    except Exception as e:  # truncated or corrupt: the MCAP library's own errors
        truth = _salvage(mcap_path, "/truth")[0]
        if not truth:
            raise LogError(f"{mcap_path}: cannot read the MCAP log: "
                           f"{type(e).__name__}: {e}") from None
        print(f"sitl report: warning: {mcap_path}: unfinished log ({type(e).__name__}), "
              f"read {len(truth)} /truth samples up to where it stops", file=sys.stderr)
    if not truth:
        raise LogError(f"{mcap_path}: the log has no /truth messages")
    return truth


def scenario_of(mcap_path):
    """The scenario named in the log's metadata."""
    from vtrack import config as scenario
    from vtrack.logs.reader import metadata

    try:
        meta = metadata(mcap_path)
    except Exception:  # unfinished log: no metadata index, read it front to back
        meta = _salvage(mcap_path, "/truth")[1]
    name = meta.get("scenario")
    if not name:
        raise LogError(f"{mcap_path}: the log's metadata names no scenario "
                       "(give one with --scenario)")
    try:
        return scenario.load(name)
    except scenario.ScenarioError as e:
        raise LogError(f"{mcap_path}: the log's scenario {name!r}: {e}") from None


def _arrays(truth: list[dict], sc) -> dict:
    """Per-sample arrays for the figure (leader and errors only for leader-follow)."""
    from vtrack.geometry.camera import camera_pose, project
    from vtrack.geometry.pantilt import R_F_C
    from vtrack.geometry.relative import leader_follow_errors, leader_in_camera
    from vtrack.vehicle.camera.sensor import intrinsics_from_scenario

    def col(key, n=None):
        vals = [d.get(key, math.nan if n is None else [math.nan] * n) for d in truth]
        return np.array(vals, dtype=float)

    a = {"t": col("t"), "x_F": col("x_IF_I", 3), "u1": col("u1"), "tau": col("tau", 3),
         "rates": np.column_stack((col("pan_rate"), col("tilt_rate"))),
         "mode": [str(d.get("mode", "")) for d in truth]}
    if sc.mode != "leader-follow" or "x_IL_I" not in truth[0]:
        return a
    from vtrack.vehicle.world.leader import Leader

    K = intrinsics_from_scenario(sc.camera)
    feats = Leader.from_scenario(sc).pattern.features_L()
    from vtrack.ladder.summary import desired_pose
    x_CLs, R_Ls, d_star = desired_pose(sc)
    n = len(truth)
    xh, eth = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    uv, vis = np.full((n, len(feats), 2), np.nan), np.zeros(n, dtype=bool)
    x_L = col("x_IL_I", 3)
    for i, d in enumerate(truth):
        try:
            R_IF = np.asarray(d["R_I_F"], dtype=float).reshape(3, 3)
            R_IL = np.asarray(d["R_I_L"], dtype=float).reshape(3, 3)
            x_IF = np.asarray(d["x_IF_I"], dtype=float)
            pan, tilt = float(d["pan"]), float(d["tilt"])
        except (KeyError, TypeError, ValueError):
            continue
        if not (np.all(np.isfinite(R_IF)) and np.all(np.isfinite(R_IL))
                and np.all(np.isfinite(x_IF)) and np.all(np.isfinite(x_L[i]))
                and math.isfinite(pan) and math.isfinite(tilt)):
            continue
        x_IC, R_IC = camera_pose(x_IF, R_IF, R_F_C(pan, tilt))
        x_CL, R_LC = leader_in_camera(x_IC, R_IC, x_L[i], R_IL)
        _, xh[i], eth[i] = leader_follow_errors(x_CL, R_LC, x_CLs, R_Ls, d_star)
        p, z = project(K, x_IC, R_IC, x_L[i] + feats @ R_IL.T)
        inside = np.all(z > 0) and np.all((p >= -0.5) & (p <= [K.width - 0.5, K.height - 0.5]))
        if inside:
            uv[i], vis[i] = p, True
    v_L = col("v_IL_I", 3) if all("v_IL_I" in d for d in truth) else np.full((n, 3), np.nan)
    a.update({"x_L": x_L, "v_L": v_L, "xbar_h": xh, "e_theta": eth, "uv": uv, "in_view": vis,
              "size": (K.width, K.height)})
    return a


def _series(ax, t, Y, labels, title, ylabel=None):
    for i, lab in enumerate(labels):
        ax.plot(t, Y[:, i], label=lab, lw=1.0)
    ax.set_xlabel("t (s)")
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def effort_panel(ax, t, u1, tau, sc, eff: dict | None = None):
    """Control effort applied (cf. seed Fig. 5), readable at both scales: τ_x, τ_y, τ_z
    (N·m, body FRD) on the left axis with the ±torque_max limits dashed, u1 (N, ≤ 0
    lifts) on its own right axis (twinx); ``eff`` (:func:`vtrack.ladder.summary.effort`)
    puts the share of samples at a limit and the torque RMS in the title."""
    tau = np.asarray(tau, dtype=float).reshape(-1, 3)
    lim = float(sc.vehicle.torque_max_n_m)
    for i, lab in enumerate(("τ_x (u2)", "τ_y (u3)", "τ_z (u4)")):
        ax.plot(t, tau[:, i], lw=0.8, label=lab)
    for y in (-lim, lim):
        ax.axhline(y, color="r", lw=0.6, ls="--")
    ax.set_ylim(-1.15 * lim, 1.15 * lim)
    ax.set_ylabel("torque (N·m)")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(t, u1, color="k", lw=1.0, label="u1 (N)")
    ax2.axhline(-float(sc.vehicle.thrust_max_n), color="k", lw=0.6, ls=":")
    ax2.set_ylabel("u1 (N)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower right", ncol=2)
    title = "Control effort applied (cf. Fig. 5)"
    if eff and eff.get("torque_rms_n_m") is not None:
        title += (f"\nin window: any τ at ±{lim:g} N·m {100 * eff['any_torque_at_limit_fraction']:.1f} %"
                  f", τ rms {' / '.join(f'{v:.3g}' for v in eff['torque_rms_n_m'])} N·m")
    ax.set_title(title, fontsize=9)
    return ax2


def _shade(ax, win):
    if win:
        ax.axvspan(win[0], win[1], color="0.85", alpha=0.4, lw=0, zorder=0)


def _mode_changes(ax, t, modes):
    last = None
    for ti, m in zip(t, modes):
        if m != last and last is not None:
            ax.axvline(ti, color="0.5", lw=0.6, ls=":")
            ax.annotate(m, (ti, 1.0), xycoords=("data", "axes fraction"), fontsize=6,
                        rotation=90, va="top", ha="right", color="0.4")
        last = m


def draw_report(mcap_path, png_path, sc=None, title=None) -> dict:
    """Draw the flight's figures into ``png_path``; returns its tracking block
    (``vtrack.ladder.summary.tracking``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vtrack.ladder.summary import effort, tracking

    truth = read_truth(mcap_path)
    if sc is None:
        sc = scenario_of(mcap_path)
    tr = tracking(truth, sc)
    a = _arrays(truth, sc)
    t, win = a["t"], tr.get("window_s")
    lf = "xbar_h" in a
    vel = _velocity_estimates(mcap_path, sc)
    nc = 4 if vel is not None else 3
    at = {1: 1, 2: 2, 3: 3, 4: nc + 1, 5: nc + 2, 6: nc + 3}  # the seed's six panels

    fig = plt.figure(figsize=(14 if nc == 3 else 18, 9))
    ax = fig.add_subplot(2, nc, at[1], projection="3d")
    every = max(1, len(t) // 20)
    if lf:
        ax.plot(a["x_L"][:, 0], a["x_L"][:, 1], -a["x_L"][:, 2], "s-", ms=2, markevery=every,
                label="leader (□)")
    ax.plot(a["x_F"][:, 0], a["x_F"][:, 1], -a["x_F"][:, 2], "^-", ms=2, markevery=every,
            label="follower (△)")
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")
    ax.set_title("Trajectories (cf. seed Fig. 3)", fontsize=10)
    ax.legend(fontsize=8)

    if lf:
        ax = fig.add_subplot(2, nc, at[2])
        _series(ax, t, a["xbar_h"], ["x̄_h,x", "x̄_h,y", "x̄_h,z"],
                "True position error x̄_h (dimensionless, cf. Fig. 4)")
        _shade(ax, win)
        ax = fig.add_subplot(2, nc, at[3])
        _series(ax, t, 1e3 * a["e_theta"], ["e_θ,x", "e_θ,y", "e_θ,z"],
                "True orientation error e_θ (cf. Fig. 4)", "mrad")
        _shade(ax, win)
    else:
        ax = fig.add_subplot(2, nc, at[2])
        _series(ax, t, a["x_F"][:, :2], ["x north", "y east"], "Follower position", "m")
        ax = fig.add_subplot(2, nc, at[3])
        _series(ax, t, -a["x_F"][:, 2:3], ["altitude"], "Follower altitude", "m")
    ax = fig.add_subplot(2, nc, at[4])
    effort_panel(ax, t, a["u1"], a["tau"], sc, effort(truth, sc, t_from=win[0] if win else None))
    _shade(ax, win)
    _mode_changes(ax, t, a["mode"])
    _series(fig.add_subplot(2, nc, at[5]), t, a["rates"], ["θ̇_p", "θ̇_t"],
            "Pan-tilt rates (cf. Fig. 6)", "rad/s")
    ax = fig.add_subplot(2, nc, at[6])
    if lf:
        w, h = a["size"]
        for i in range(a["uv"].shape[1]):
            ax.plot(a["uv"][:, i, 0], a["uv"][:, i, 1], lw=0.8)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title("Ideal feature tracks in the image (px, from truth)", fontsize=10)
    else:
        ax.plot(a["x_F"][:, 1], a["x_F"][:, 0], lw=1.0)
        ax.set_xlabel("y east (m)")
        ax.set_ylabel("x north (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("Follower ground track", fontsize=10)
        ax.grid(alpha=0.3)

    if vel is not None:  # the feed-forward's velocity (issue 15) against the truth
        ax = fig.add_subplot(2, nc, 4)
        tv, V, label = vel
        for i, (name, style) in enumerate((("north", "C0"), ("east", "C1"))):
            ax.plot(tv, V[:, i], "--", color=style, lw=1.0, label=f"{label} {name} (estimate)")
        if lf:
            for i, (name, style) in enumerate((("north", "C0"), ("east", "C1"))):
                ax.plot(t, a["v_L"][:, i], "-", color=style, lw=0.8, alpha=0.6,
                        label=f"leader {name} (truth)")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("m/s")
        ax.set_title("Velocity fed forward: estimate vs truth", fontsize=10)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        _shade(ax, win)

    if title is None:
        title = f"Flight {Path(mcap_path).parent.name or mcap_path}: {sc.name} ({sc.mode})"
        if tr.get("position_error_rms_m") is not None:
            title += (f" — over {win[0]:.0f}-{win[1]:.0f} s: ‖x_CL − x_CL*‖ rms "
                      f"{tr['position_error_rms_m']:.3f} m, max {tr['position_error_max_m']:.3f} m; "
                      f"‖e_θ‖ rms {tr['orientation_error_rms_rad']:.4f} rad")
        if tr.get("diverged"):
            title += " — DIVERGED"
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
    return tr


def _velocity_estimates(mcap_path, sc):
    """(t, (N,3) velocity, label) from /companion/state's feedforward block: the leader's
    estimated velocity (leader-follow) or the desired velocity (track); None if absent."""
    try:
        from vtrack.logs.reader import load
        st = load(mcap_path, ["/companion/state"]).get("/companion/state", [])
    except Exception:
        return None
    key = "desired_velocity_m_s" if sc.mode == "track" else "leader_velocity_m_s"
    rows = [(float(o["t"]), o["feedforward"][key]) for _t, o in st
            if isinstance(o.get("feedforward"), dict) and o["feedforward"].get(key)]
    if len(rows) < 2:
        return None
    return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows], dtype=float),
            "desired" if sc.mode == "track" else "leader")


def _update_summary(path: Path, tr: dict, eff: dict | None = None) -> str | None:
    """Rewrite the tracking (and effort) block of ``path``; returns a warning, or None."""
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        return f"{path}: not rewritten, not readable JSON ({e})"
    if not isinstance(summary, dict):
        return f"{path}: not rewritten, not a JSON object"
    summary["tracking"] = tr
    if eff is not None:
        summary["effort"] = eff
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="sitl report",
        description="Redraw report.png from a flight log (and the tracking block of the "
                    "summary.json next to it, if there is one).")
    ap.add_argument("log", metavar="LOG", help="a run folder containing flight.mcap, or an .mcap file")
    ap.add_argument("--out", metavar="PNG", help="output image (default: report.png next to the log)")
    ap.add_argument("--scenario", metavar="S",
                    help="scenario name or TOML path (default: the one in the log's metadata)")
    ap.add_argument("--title", help="figure title")
    args = ap.parse_args(argv)
    try:
        mcap_path = resolve_log(args.log)
        sc = None
        if args.scenario:
            from vtrack import config as scenario
            try:
                sc = scenario.load(args.scenario)
            except scenario.ScenarioError as e:
                raise LogError(f"--scenario: {e}") from None
        out = Path(args.out) if args.out else mcap_path.parent / "report.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        tr = draw_report(mcap_path, out, sc=sc, title=args.title)
        from vtrack.ladder.summary import effort
        win = tr.get("window_s")
        eff = effort(read_truth(mcap_path), sc or scenario_of(mcap_path),
                     t_from=win[0] if win else None)
    except LogError as e:
        print(f"sitl report: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"sitl report: {e}", file=sys.stderr)
        return 2
    print(f"report: {out}")
    summary = mcap_path.parent / "summary.json"
    if summary.is_file():
        warn = _update_summary(summary, tr, eff)
        if warn:
            print(f"sitl report: warning: {warn}", file=sys.stderr)
        else:
            print(f"summary: {summary} (tracking and effort rewritten)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def draw_track_report(mcap_path, desired_path, t0: float, png_path, title=None):
    """The seed's Figures 8-11 for a trajectory-tracking flight: this flight's truth
    against the recording flight's truth (the desired trajectory), time origin ``t0``
    (when the tracker engaged); the same plot as the model rung's (simulator/
    model_tracking.py)."""
    import numpy as np

    from vtrack.logs.reader import load
    from vtrack.geometry.pantilt import R_F_C
    from vtrack.geometry.so3 import R_to_rpy, log_so3
    from vtrack.ladder.model_tracking import TrackLog, plot_track

    def truth_of(p):
        p = Path(p)
        p = p / "flight.mcap" if p.is_dir() else p
        return [o for _t, o in load(p, ["/truth"]).get("/truth", [])]

    cur, des = truth_of(mcap_path), truth_of(desired_path)
    td = np.array([d["t"] for d in des]) - des[0]["t"]
    xd = np.array([d["x_IF_I"] for d in des], dtype=float)
    rows = []
    for d in cur:
        t = d["t"] - t0
        k = int(np.clip(np.searchsorted(td, t), 0, len(td) - 1))
        R = np.array(d["R_I_F"]).reshape(3, 3)
        Rc = R @ R_F_C(d["pan"], d["tilt"])
        Rcd = np.array(des[k]["R_I_F"]).reshape(3, 3) @ R_F_C(des[k]["pan"], des[k]["tilt"])
        x = np.array(d["x_IF_I"], dtype=float)
        x_d = xd[k] if t >= 0 else xd[0]
        rows.append((d["t"], x, x_d, R_to_rpy(R), R.T @ (x - x_d), log_so3(Rc.T @ Rcd),
                     d["u1"], d["tau"], (d["pan"], d["tilt"]), (d["pan_rate"], d["tilt_rate"])))
    cols = list(zip(*rows))
    log = TrackLog(*(np.array(c) for c in cols), scenario="track")
    plot_track(log, png_path, title)
    return log
