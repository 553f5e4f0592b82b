"""Model rung of trajectory tracking (Appendix I): one process, ideal features, (104)
exactly at the physics rate.

The desired trajectory is the scenario's ``[trajectory]`` circle flown level at
``altitude_m`` with the yaw along the path and the pan-tilt unit at nadir (pan = tilt =
0): the pose the recording flight (``record-circle``) is asked to fly; a recorded
sequence differs from it by that flight's own tracking error.  R̄, x̄_h, R̄_d, x̄_dh
come from the true poses against the reference camera F* (``[reference]``, the nadir
survey: d* is its height above the ground), exactly as vision would measure them with
ideal features (trajectory_tracker.truth_signals).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtrack.geometry.so3 import R_to_rpy, rot_z
from vtrack.vehicle.physics.from_scenario import gimbal_params, initial_state, quad_params
from vtrack.vehicle.physics.gimbal import gimbal_step
from vtrack.vehicle.physics.quadrotor import saturate, step
from vtrack.vehicle.world.paths import Circle

__all__ = ["desired_pose", "TrackLog", "run_track_model", "plot_track"]


def desired_path(sc) -> Circle:
    tr = sc.trajectory
    return Circle(tuple(tr.center_m), tr.radius_m, tr.speed_m_s, tr.start_angle_rad,
                  tr.clockwise)


def desired_pose(path: Circle, sc, t: float):
    """(x_IF_d, R_I^F_d as body → inertial, pan_d, tilt_d, ẋ_IF_d) at time t."""
    s = path(t)
    x = np.array([s.xy[0], s.xy[1], -sc.trajectory.altitude_m])
    return x, rot_z(s.heading), 0.0, 0.0, np.array([s.vxy[0], s.vxy[1], 0.0])


@dataclass
class TrackLog:
    t: np.ndarray
    x_F: np.ndarray  # (N,3) actual position, I
    x_d: np.ndarray  # (N,3) desired position, I
    rpy_F: np.ndarray
    e_p_m: np.ndarray  # (N,3) d* e_p = R_I^F (x − x_d), metres in F (83)
    e_theta: np.ndarray  # (N,3) rad (88)
    u1: np.ndarray
    tau: np.ndarray
    gimbal: np.ndarray
    gimbal_rate: np.ndarray
    scenario: str = ""
    # controller.feedforward ≠ none, per logged step: [c, ẋ_IF_d fed (3, I), truth (3, I)]
    feedforward: np.ndarray | None = None


def _vision_rung_setup(sc, duration, path):
    """(camera, GroundVision on the survey F*, DesiredTrack) for the vision rung: the
    desired sequence is the desired pose rendered at the camera rate and measured by the
    same vision against F*, as a recorded sequence would be."""
    from vtrack.companion.vision.markers import GroundVision, marker_reference
    from vtrack.companion.vision.sequence import DesiredSequence, desired_track
    from vtrack.vehicle.camera.reference import survey_reference_view
    from vtrack.vehicle.camera.render import Scene
    from vtrack.vehicle.camera.sensor import CameraSensor
    from vtrack.vehicle.physics.gimbal import GimbalState

    scene = Scene.from_scenario(sc)
    cam = CameraSensor.from_scenario(sc, scene)
    img, Kr, _x, _R = survey_reference_view(sc, scene)
    vis = GroundVision(marker_reference(img, Kr.A, source="survey"))
    rec = CameraSensor.from_scenario(sc, scene)
    ts = np.arange(0.0, duration + 1.0, 1.0 / sc.camera.rate_hz)
    frames = []
    for t in ts:
        xd, Rd, pd, td, _ = desired_pose(path, sc, t)
        frames.append(rec.capture(t, xd, Rd, GimbalState(pd, td)).jpeg)
    seq = DesiredSequence("rendered desired poses", ts, rec.K.A, (rec.K.width, rec.K.height),
                          frames)
    return cam, vis, desired_track(seq, vis)


def run_track_model(sc, duration: float | None = None, vision: bool = False,
                    latency: float = 0.02, telemetry_hz: float = 250.0,
                    estimator_gain: float | None = None) -> TrackLog:
    """``vision=False``: the model rung (ideal features).  ``vision=True``: the vision
    rung: R̄, x̄_h from rendered JPEG frames at the camera rate through GroundVision,
    applied ``latency`` s after exposure and propagated between frames from telemetry by
    the same estimator as leader-following (the features are static, so its "leader
    terms zero" is exact here); R̄_d, x̄_dh from the desired poses rendered and measured
    the same way, interpolated in time (DesiredTrack.at)."""
    from vtrack.companion.control.leader_follower import Gains, check_remark6
    from vtrack.companion.control.trajectory_tracker import (TTState, control_inputs, errors,
                                                      tracking_torque, truth_signals)
    from vtrack.ladder.vision_rung import VisionRung

    duration = sc.duration_s if duration is None else duration
    p, gp = quad_params(sc), gimbal_params(sc)
    g = Gains.from_scenario(sc)
    check_remark6(g.delta, gp.pan_limit)
    q, gim = initial_state(sc)
    path = desired_path(sc)
    x_Cs = np.array(sc.reference.position_m, dtype=float)
    R_Cs = rot_z(sc.reference.yaw_rad)  # nadir survey camera → inertial
    d_star = -float(x_Cs[2])  # the ground plane z = 0 below F*
    dt = 1.0 / sc.vehicle.physics_rate_hz
    n = int(round(duration / dt))
    log_every = max(1, int(round(sc.vehicle.physics_rate_hz / sc.camera.rate_hz)))
    rows = []
    if vision:
        cam, vis, desired = _vision_rung_setup(sc, duration, path)
        c = sc.companion  # the companion's own tuning, as the SITL companion reads it
        rung = VisionRung(d_star, sc.camera.rate_hz, dt, latency, telemetry_hz,
                          c.estimator_gain if estimator_gain is None else estimator_gain,
                          c.estimator_drift_gain, c.estimator_spread_frames)
    ff_src, ff_track, ff_log = None, None, []
    if g.feedforward != "none" or g.disturbance_observer_tau > 0:
        from vtrack.companion.control.ff_sources import TrackFeedForward
        ff_src = TrackFeedForward(dob_tau=g.disturbance_observer_tau)
        # the desired camera's motion from the desired frames (camera rate), as from a
        # recorded sequence: the vision rung's measured track, the model rung's ideal one
        ff_track = desired if vision else _ideal_track(path, sc, duration, x_Cs, R_Cs, d_star)
    for k in range(n + 1):
        t = k * dt
        xd, Rd, pd, td, _vd = desired_pose(path, sc, t)
        Rb, xh, Rbd, xdh = truth_signals(q.x, q.R, gim.pan, gim.tilt, xd, Rd, pd, td,
                                         x_Cs, R_Cs, d_star)
        if vision:
            def measure():
                fr = cam.capture(t, q.x, q.R, gim)
                return vis.process(fr.jpeg, fr.meta)

            rung.step(k, t, q, gim, measure)
            Rbd, xdh = desired.at(t)
            # before the first frame: nothing to servo on, zero errors (hold)
            Rb, xh = rung.estimate(t, (Rbd, xdh))
        st = TTState(Rb, xh, Rbd, xdh, q.v, q.w, gim.pan, gim.tilt, q.R)
        if ff_src is not None:
            age = rung.est.age(t) if vision else 0.0
            st.ff = ff_src.step(g, t, ff_track, d_star, Rb, Rbd, gim.pan, gim.tilt, q.R,
                                age, q.v, q.w)  # (93'), (103')
            if k % log_every == 0:
                fed = ff_src.fed.v if ff_src.fed.v is not None else np.zeros(3)
                ff_log.append(np.concatenate(([ff_src.last.weight if ff_src.last else 0.0],
                                              fed, _vd)))
        truth = st if not vision else TTState(*truth_signals(
            q.x, q.R, gim.pan, gim.tilt, xd, Rd, pd, td, x_Cs, R_Cs, d_star), q.v, q.w,
            gim.pan, gim.tilt, q.R)
        Un, _U, r, Bbar = control_inputs(st, g)
        Ft, _ = tracking_torque(st, g, Un, Bbar, r)  # (104)
        u1s, taus = saturate(Un[0], Ft, p)
        if ff_src is not None:
            ff_src.dob.applied(u1s)
        if k % log_every == 0:
            _, e_p, e_th = errors(truth)  # the true errors, at every rung
            rows.append((t, q.x.copy(), xd, R_to_rpy(q.R), d_star * e_p, e_th, u1s, taus,
                         (gim.pan, gim.tilt), (Un[4], Un[5])))
        if k == n:
            break
        q = step(q, u1s, taus, dt, p)
        gim = gimbal_step(gim, float(Un[4]), float(Un[5]), dt, gp)
    cols = list(zip(*rows))
    return TrackLog(*(np.array(c) for c in cols), scenario=sc.name,
                    feedforward=np.array(ff_log) if ff_log else None)


def _ideal_track(path, sc, duration, x_Cs, R_Cs, d_star):
    """The desired frames' R̄_d, x̄_dh at the camera rate from the desired poses (ideal
    features): a DesiredTrack as a perfect recording would give."""
    from vtrack.companion.control.trajectory_tracker import truth_signals
    from vtrack.companion.vision.sequence import DesiredTrack

    ts = np.arange(0.0, duration + 1.0, 1.0 / sc.camera.rate_hz)
    Rs, xs = [], []
    for t in ts:
        xd, Rd, pd, td, _ = desired_pose(path, sc, t)
        _, _, Rbd, xdh = truth_signals(xd, Rd, pd, td, xd, Rd, pd, td, x_Cs, R_Cs, d_star)
        Rs.append(Rbd)
        xs.append(xdh)
    return DesiredTrack(ts, np.array(Rs), np.array(xs))


def plot_track(log: TrackLog, path, title: str | None = None):
    """The seed's Figures 8-11 for a tracking flight; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vtrack.ladder.model_flight import _effort_and_rates, _series, _trajectories

    fig = plt.figure(figsize=(14, 9))
    _trajectories(fig, [(log.x_d, "--", "desired"), (log.x_F, "-", "UAV")],
                  "Desired and actual trajectory (cf. seed Fig. 8)")
    _series(fig.add_subplot(2, 3, 2), log.t, log.e_p_m, ["x", "y", "z"],
            "Position error d* e_p = R_I^F (x − x_d) (cf. Fig. 9)", "m")
    _series(fig.add_subplot(2, 3, 3), log.t, 1e3 * log.e_theta, ["e_θ,x", "e_θ,y", "e_θ,z"],
            "Orientation error e_θ of the camera vs desired (cf. Fig. 9)", "mrad")
    _effort_and_rates(fig, log, "Control effort (cf. Fig. 10)",
                      "Pan-tilt rate commands (cf. Fig. 11)")
    err = np.linalg.norm(log.x_F - log.x_d, axis=1)
    ax = fig.add_subplot(2, 3, 6)
    ax.semilogy(log.t, np.maximum(err, 1e-4))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.set_title("‖x_IF − x_IF_d(t)‖")
    ax.grid(alpha=0.3)
    fig.suptitle(title or f"Model rung: {log.scenario}, the seed's tracker (83)-(104), "
                 "ideal features")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
