"""Single-process model flight: the first rung of the fidelity ladder (docs/DESIGN.md).

One process, ideal feature geometry (exact projections of the leader's eight features,
no pixels), physics at the scenario's rate.  Until the seed's controller exists (the
control issue), the follower is flown by the vehicle's own position hold: it climbs from
its start to ``follow.desired_height_m`` above the leader's *starting* point, yaw
aligned with the leader's starting heading, and holds there while the leader drives
away.  The log carries the true error signals x̄_h and e_θ of (23), (30) and the ideal
image coordinates of the features, so the plumbing from scenario file to figure exists
for the controller to plug into.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vtrack.geometry.camera import camera_pose, project
from vtrack.geometry.relative import leader_follow_errors, leader_in_camera
from vtrack.geometry.so3 import R_to_rpy
from vtrack.vehicle.camera.sensor import intrinsics_from_scenario
from vtrack.vehicle.flight_control.control import RateController, position_control
from vtrack.vehicle.physics.gimbal import gimbal_step
from vtrack.vehicle.physics.from_scenario import gimbal_params, initial_state, quad_params
from vtrack.vehicle.physics.quadrotor import saturate, step
from vtrack.vehicle.world.leader import Leader

__all__ = ["quad_params", "gimbal_params", "initial_state", "run_model_flight", "ModelLog",
           "plot_model_flight"]  # the first three re-exported from vtrack.vehicle.physics


@dataclass
class ModelLog:
    t: np.ndarray  # (N,) s, at camera rate
    x_F: np.ndarray  # (N,3) follower position, I
    rpy_F: np.ndarray  # (N,3) follower roll, pitch, yaw
    x_L: np.ndarray  # (N,3) leader plate centre, I
    u1: np.ndarray  # (N,) thrust applied (N)
    tau: np.ndarray  # (N,3) torques applied (N·m)
    gimbal: np.ndarray  # (N,2) pan, tilt (rad)
    gimbal_rate: np.ndarray  # (N,2) pan, tilt rates (rad/s)
    xbar_h: np.ndarray  # (N,3) true x̄_h (30)
    e_theta: np.ndarray  # (N,3) true e_θ (23), rad
    uv: np.ndarray  # (N,8,2) ideal image coordinates of the features (px)
    in_view: np.ndarray  # (N,) all eight features inside the image and in front
    scenario: str = ""
    vision_ok: np.ndarray | None = None  # per frame, vision rung only
    vision_reasons: list | None = None  # per frame: None if measured, else the reason
    estimate_error: np.ndarray | None = None  # per logged step: (rotation rad, ‖x̄_h‖)
    # controller.feedforward ≠ none, per logged step: [c, v̂_L^I (3), v_L^I truth (3)]
    feedforward: np.ndarray | None = None
    # loss=True (_run_seed): per logged step the companion's mode (LOSS_MODES index), and
    # its events as (t, text)
    mode: np.ndarray | None = None
    events: list | None = None

    def save(self, path):
        np.savez_compressed(path, **{k: np.asarray(v) for k, v in self.__dict__.items()
                                     if v is not None and k not in ("vision_reasons", "events")})


def run_model_flight(sc, duration: float | None = None, controller: str = "hold") -> ModelLog:
    """``controller``: "hold" (the vehicle's position hold over the leader's start),
    "seed" (ladder rung 1: the seed's (23)-(58) exactly, at the physics rate, on ideal
    features: R̄ and x̄_h from the true poses, v and ω from the true state) or
    "seed-vision" (rung 2: the same controller, R̄ and x̄_h from rendered JPEG frames at
    the camera rate through the companion's vision, applied 20 ms after exposure and
    propagated between frames from 250 Hz telemetry by the estimator, whose frame
    correction gain is 0.12: measured stable for 0.08-0.15 and divergent from 0.2 up,
    from the seed's start, where even ideal features leave the view for ~0.4 s)."""
    if controller == "seed":
        return _run_seed(sc, duration)
    if controller == "seed-vision":
        return _run_seed(sc, duration, vision=True)
    duration = sc.duration_s if duration is None else duration
    p = quad_params(sc)
    gp = gimbal_params(sc)
    leader = Leader.from_scenario(sc)
    q, g = initial_state(sc, leader)
    K = intrinsics_from_scenario(sc.camera)
    d_star = sc.follow.desired_height_m
    L0 = leader.state(0.0)
    x_sp = L0.x_IL_I + np.array([0.0, 0.0, -d_star])
    yaw_sp = float(R_to_rpy(L0.R_I_L)[2])
    x_CLs = np.array([0.0, 0.0, d_star])  # desired: leader d* below the camera, aligned
    R_Ls = np.eye(3)
    rate = RateController(p.inertia, sc.controller.k_eta, sc.controller.eps2,
                          sc.controller.zeta2_v_gain, sc.controller.zeta2_w_gain)
    dt = 1.0 / sc.vehicle.physics_rate_hz
    n_steps = int(round(duration / dt))
    log_every = max(1, int(round(sc.vehicle.physics_rate_hz / sc.camera.rate_hz)))
    rows = []
    feats = leader.pattern.features_L()
    for k in range(n_steps + 1):
        t = k * dt
        v_I = q.R @ q.v
        u1, w_n = position_control(q.x, v_I, q.R, x_sp, np.zeros(3), yaw_sp, p.mass,
                                   p.gravity, p.thrust_max)
        tau = rate.torque(w_n, q.w, q.v, dt)
        if k % log_every == 0:
            L = leader.state(t)
            x_IC, R_I_C = camera_pose(q.x, q.R, g.R_F_C)
            x_CL, R_LC = leader_in_camera(x_IC, R_I_C, L.x_IL_I, L.R_I_L)
            _, xh, eth = leader_follow_errors(x_CL, R_LC, x_CLs, R_Ls, d_star)
            uv, z = project(K, x_IC, R_I_C, L.x_IL_I + feats @ L.R_I_L.T)
            vis = bool(np.all(z > 0) and np.all((uv >= -0.5) & (uv <= [K.width - 0.5,
                                                                     K.height - 0.5])))
            u1s, taus = saturate(u1, tau, p)
            rows.append((t, q.x.copy(), R_to_rpy(q.R), L.x_IL_I.copy(), u1s, taus,
                         (g.pan, g.tilt), (g.pan_rate, g.tilt_rate), xh, eth, uv, vis))
        if k == n_steps:
            break
        q = step(q, u1, tau, dt, p)
        g = gimbal_step(g, 0.0, 0.0, dt, gp)  # gimbal held at its start angles
    cols = list(zip(*rows))
    return ModelLog(*(np.array(c) for c in cols), scenario=sc.name)


def _run_seed(sc, duration, vision: bool = False, latency: float = 0.02,
              telemetry_hz: float = 250.0, estimator_gain: float | None = None,
              ideal_frames: bool = False, d_star_scale: float = 1.0, loss: bool = False):
    """``d_star_scale``: the estimator's d* is the reference's times this (how wrong
    d* may be: the bench's --d-star-scale).  ``loss``: the companion's loss rules
    (core.py) apply — the law only while the pattern was measured within
    ``companion.loss_hold_s`` (the model rung: all eight ideal features in view), then
    the hold (zero rates, hover thrust, gimbal still, through the vehicle's rate loop)
    and, after ``loss_stop_s``, "stopped" (the follow has ended; the hold goes on as the
    vehicle's failsafe would); or, with ``controller.reacquire.enabled``, the search of
    vtrack/companion/reacquire.py.  ``controller.visibility`` applies either way."""
    from vtrack.companion.control.leader_follower import (Gains, LFState, check_remark6,
                                                   control_inputs, torque)
    from vtrack.companion.control.visibility import limit_rates
    from vtrack.ladder.vision_rung import VisionRung

    duration = sc.duration_s if duration is None else duration
    p, gp = quad_params(sc), gimbal_params(sc)
    g = Gains.from_scenario(sc)
    check_remark6(g.delta, gp.pan_limit)
    leader = Leader.from_scenario(sc)
    q, gim = initial_state(sc, leader)
    K = intrinsics_from_scenario(sc.camera)
    d_star = sc.follow.desired_height_m
    x_CLs, R_Ls = np.array([0.0, 0.0, d_star]), np.eye(3)
    dt = 1.0 / sc.vehicle.physics_rate_hz
    n_steps = int(round(duration / dt))
    log_every = max(1, int(round(sc.vehicle.physics_rate_hz / sc.camera.rate_hz)))
    feats = leader.pattern.features_L()
    rows = []
    if vision:
        from vtrack.companion.vision.pipeline import LeaderVision
        from vtrack.ladder.vision_rung import scenario_leader_reference
        from vtrack.vehicle.camera.render import Scene
        from vtrack.vehicle.camera.sensor import CameraSensor

        scene = Scene.from_scenario(sc, with_leader=True)
        cam = CameraSensor.from_scenario(sc, scene)
        ref = scenario_leader_reference(sc, scene)
        Lc = sc.leader
        vision_pipe = LeaderVision(ref, inner_ratio=Lc.pattern_inner_m / Lc.pattern_outer_m)
        c = sc.companion  # the companion's own tuning, as the SITL companion reads it
        rung = VisionRung(ref.d_star * d_star_scale, sc.camera.rate_hz, dt, latency,
                          telemetry_hz, c.estimator_gain if estimator_gain is None else
                          estimator_gain, c.estimator_drift_gain, c.estimator_spread_frames)
    est_log = []
    loss_st = _LossRules(sc, g, p, d_star, dt, latency, telemetry_hz) if loss else None
    ff_src, ff_rung, ff_log = None, None, []
    if g.feedforward != "none" or g.disturbance_observer_tau > 0:
        from vtrack.companion.control.ff_sources import LeaderFeedForward
        ff_src = LeaderFeedForward(dob_tau=g.disturbance_observer_tau)
        if not vision and loss_st is None:  # the model rung: the companion's estimator,
            c = sc.companion                  # fed ideal frames (in view)
            ff_rung = VisionRung(d_star, sc.camera.rate_hz, dt, latency, telemetry_hz,
                                 c.estimator_gain, c.estimator_drift_gain,
                                 c.estimator_spread_frames)
        # with the loss rules the feed-forward reads their estimator, the one a search
        # restarts and warm-starts, as the SITL companion's one estimator (a second one,
        # not fed telemetry during a search, came back with a drift of 10^3 m/s)
    for k in range(n_steps + 1):
        t = k * dt
        L = leader.state(t)
        x_IC, R_I_C = camera_pose(q.x, q.R, gim.R_F_C)
        x_CL, R_LC = leader_in_camera(x_IC, R_I_C, L.x_IL_I, L.R_I_L)
        Rb, xh, eth = leader_follow_errors(x_CL, R_LC, x_CLs, R_Ls, d_star)
        if vision:
            def measure():
                if ideal_frames:  # diagnostic: the truth at the frame's exposure, no FOV
                    from vtrack.companion.vision.result import VisionResult
                    return VisionResult(True, R_bar=Rb.copy(), xbar_h=xh.copy(),
                                        t_exposure_s=t)
                fr = cam.capture(t, q.x, q.R, gim, L)
                return vision_pipe.process(fr.jpeg, fr.meta)

            rung.step(k, t, q, gim, measure)
            # no frame yet: nothing to servo on, hold the start (zero errors)
            Rb_c, xh_c = rung.estimate(t, (np.eye(3), np.zeros(3)))
            st = LFState(Rb_c, xh_c, q.v, q.w, gim.pan, gim.tilt, R_I_F=q.R)
            if k % log_every == 0:
                est_log.append((log_rotation_error(Rb_c, Rb), float(np.linalg.norm(xh_c - xh))))
        else:
            st = LFState(Rb, xh, q.v, q.w, gim.pan, gim.tilt, R_I_F=q.R)
        if loss_st is not None:
            if not vision:
                loss_st.rung.step(k, t, q, gim, lambda: _ideal_result(K, x_IC, R_I_C, L, feats,
                                                                      Rb, xh, t))
            cmd = loss_st.step(t, q, gim, rung if vision else loss_st.rung)
            if vision and loss_st.reset_vision:  # a search starts: as reacquire.control
                vision_pipe.reset()
                loss_st.reset_vision = False
            if cmd is not None:  # hold or search: the vehicle's rate loop flies it
                if ff_src is not None and loss_st.restart_ff:
                    ff_src = type(ff_src)(dob_tau=g.disturbance_observer_tau)
                u1s, taus = saturate(-cmd.thrust_n, loss_st.rate.torque(cmd.rates, q.w, q.v,
                                                                          dt), p)
                if k % log_every == 0:
                    uv, z = project(K, x_IC, R_I_C, L.x_IL_I + feats @ L.R_I_L.T)
                    vis = bool(np.all(z > 0) and np.all((uv >= -0.5) & (uv <= [
                        K.width - 0.5, K.height - 0.5])))
                    rows.append((t, q.x.copy(), R_to_rpy(q.R), L.x_IL_I.copy(), u1s, taus,
                                 (gim.pan, gim.tilt), (cmd.pan_rate, cmd.tilt_rate), xh, eth,
                                 uv, vis))
                    loss_st.log_mode()
                if k == n_steps:
                    break
                q = step(q, u1s, taus, dt, p)
                gim = gimbal_step(gim, cmd.pan_rate, cmd.tilt_rate, dt, gp)
                continue
            if loss_st.restart_ff and ff_src is not None:
                ff_src = type(ff_src)(dob_tau=g.disturbance_observer_tau)
            loss_st.restart_ff = False
            if vision:
                Rb_c, xh_c = rung.estimate(t, (np.eye(3), np.zeros(3)))
                st = LFState(Rb_c, xh_c, q.v, q.w, gim.pan, gim.tilt, R_I_F=q.R)
        if ff_src is not None:
            if ff_rung is not None:
                ff_rung.step(k, t, q, gim, lambda: _ideal_result(K, x_IC, R_I_C, L, feats,
                                                                 Rb, xh, t))
            est = ff_rung.est if ff_rung is not None else \
                rung.est if vision else loss_st.rung.est
            st.ff = ff_src.step(g, t, est, q.R, gim.pan, gim.tilt, q.v, q.w)  # (36'), (57')
            if k % log_every == 0:
                v_hat = ff_src.vel.v_L_I if st.ff is not None else np.zeros(3)
                ff_log.append(np.concatenate(([ff_src.vel.weight], v_hat, L.v_IL_I)))
        if loss_st is not None and loss_st.ramp is not None:  # reacquire.EngageRamp
            st.R_bar, st.xbar_h, done = loss_st.ramp.apply(g, t, st.R_bar, st.xbar_h, st.v,
                                                           st.pan, st.tilt, st.ff, st.R_I_F)
            if done:
                loss_st.ramp = None
        Un, U, r, Bbar = control_inputs(st, g)  # (50)
        if sc.controller.visibility.enabled:  # not in the seed: control/visibility.py
            uv_v, z_v = project(K, x_IC, R_I_C, L.x_IL_I + feats @ L.R_I_L.T)
            if vision and rung.results and rung.results[-1].ok and \
                    rung.results[-1].points is not None:
                uv_v = rung.results[-1].points  # what the companion would use
            vis_c = sc.controller.visibility
            v_L_C = None if ff_src is None or vis_c.leader_motion == "none" else \
                ff_src.leader_velocity_C(vis_c.leader_motion, q.R @ gim.R_F_C)
            reserve = vis_c.leader_speed_max_m_s if ff_src is None else \
                ff_src.reserve_m_s(vis_c.leader_motion, vis_c.leader_speed_max_m_s)
            Un, _s = limit_rates(Un, uv_v, np.full(len(uv_v), max(float(np.mean(z_v)), 0.1)),
                                 K.fx, (K.cx, K.cy), (K.width, K.height), gim.pan, gim.tilt,
                                 q.v, vis_c.horizon_s, vis_c.margin_px, vis_c.limiter, v_L_C,
                                 reserve)
        Ft, _ = torque(st, g, Un, Bbar, r)  # (58)
        u1s, taus = saturate(Un[0], Ft, p)
        if ff_src is not None:
            ff_src.dob.applied(u1s)
        if k % log_every == 0:
            uv, z = project(K, x_IC, R_I_C, L.x_IL_I + feats @ L.R_I_L.T)
            vis = bool(np.all(z > 0) and np.all((uv >= -0.5) & (uv <= [K.width - 0.5,
                                                                     K.height - 0.5])))
            rows.append((t, q.x.copy(), R_to_rpy(q.R), L.x_IL_I.copy(), u1s, taus,
                         (gim.pan, gim.tilt), (Un[4], Un[5]), xh, eth, uv, vis))
            if loss_st is not None:
                loss_st.log_mode()
        if k == n_steps:
            break
        q = step(q, u1s, taus, dt, p)
        gim = gimbal_step(gim, float(Un[4]), float(Un[5]), dt, gp)
    cols = list(zip(*rows))
    res = rung.results if vision else []
    return ModelLog(*(np.array(c) for c in cols), scenario=sc.name,
                    vision_ok=np.array([r.ok for r in res], dtype=bool),
                    vision_reasons=[r.reason for r in res], estimate_error=np.array(est_log),
                    feedforward=np.array(ff_log) if ff_log else None,
                    mode=None if loss_st is None else np.array(loss_st.modes),
                    events=None if loss_st is None else loss_st.events)


LOSS_MODES = ("following", "holding", "searching", "stopped")


class _LossRules:
    """The companion's loss rules on a rung (_run_seed ``loss``): core.py's hold/stop
    times and, with controller.reacquire, reacquire.Search — the same pure logic the
    SITL companion runs, fed the rung's estimator."""

    def __init__(self, sc, g, p, d_star, dt, latency, telemetry_hz):
        from vtrack.companion import reacquire
        from vtrack.ladder.vision_rung import VisionRung
        c = sc.companion
        self.hold_s, self.stop_s = c.loss_hold_s, c.loss_stop_s
        self.search = reacquire.new_session(sc)
        self.lim = reacquire.SearchLimits.from_scenario(sc)
        # the model rung's estimator, fed ideal frames (the vision rung brings its own)
        self.rung = VisionRung(d_star, sc.camera.rate_hz, dt, latency, telemetry_hz,
                               c.estimator_gain, c.estimator_drift_gain,
                               c.estimator_spread_frames)
        self.rate = RateController(p.inertia, sc.controller.k_eta, sc.controller.eps2,
                                   sc.controller.zeta2_v_gain, sc.controller.zeta2_w_gain)
        self.last_ok, self.n_seen = 0.0, 0
        self.mode, self.modes, self.events = "following", [], []
        self.restart_ff = self.reset_vision = False
        self.ramp = None  # reacquire.EngageRamp after a re-acquisition, while it runs

    def log_mode(self):
        self.modes.append(LOSS_MODES.index(self.mode))

    def _hold(self):
        from vtrack.companion.reacquire import SearchCommand
        return SearchCommand(np.zeros(3), self.lim.mass_kg * self.lim.gravity_m_s2, 0.0, 0.0)

    def step(self, t, q, gim, rung):
        """The command while not following (None: the law runs)."""
        from vtrack.companion.reacquire import EngageRamp, fresh_estimator
        res = rung.results
        for r in res[self.n_seen:]:
            if r.ok:
                self.last_ok = max(self.last_ok, r.t_exposure_s)
        self.n_seen = len(res)
        if self.mode == "stopped":
            return self._hold()
        lost_for = t - self.last_ok
        s = self.search
        if lost_for <= (self.hold_s if s is None or s.gave_up is not None else
                        s.lim.lost_after(self.hold_s)):
            if s is not None and s.active:
                if rung.est.valid:  # settle first, as reacquire.control
                    s.observe(t, rung.est, q.R, gim.pan, gim.tilt)
                if not s.ready(t, q.R @ q.v):
                    return s.step(t, q.R, q.v, gim.pan, gim.tilt) or self._hold()
                self.events.append((t, f"re-acquired after {s.found(t):.1f} s"))
                self.restart_ff = True
                if s.lim.engage_ramp_s > 0:
                    self.ramp = EngageRamp(t, s.lim.engage_ramp_s)
            self.mode = "following"
            return None
        if s is not None and s.gave_up is None:
            if not s.active:
                e = rung.est
                if not e.valid:
                    self.mode = "holding"
                    return self._hold()
                self.events.append((t, "Vision: leader lost"))
                if s.begin(t, e, q.R, gim.pan, gim.tilt)[0] is None:
                    self.events.append((t, f"searching: attempt {s.attempts}"))
                    self.reset_vision = True
                    rung.est = fresh_estimator(e)
            if s.active:
                cmd = s.step(t, q.R, q.v, gim.pan, gim.tilt)
                if cmd is not None:
                    self.mode = "searching"
                    return cmd
                self.events.append((t, f"search gave up: {s.gave_up}"))
                self.mode = "stopped"  # timed out: streaming stops at once
                return self._hold()
            self.events.append((t, f"search gave up: {s.gave_up}"))  # attempts used: as core
        if lost_for > self.stop_s:
            self.events.append((t, "stopped streaming"))
            self.mode = "stopped"
        else:
            self.mode = "holding"
        return self._hold()


def _ideal_result(K, x_IC, R_I_C, L, feats, Rb, xh, t):
    """The model rung's "frame": the true R̄, x̄_h when all eight features are in view."""
    from vtrack.companion.vision.result import VisionResult
    uv, z = project(K, x_IC, R_I_C, L.x_IL_I + feats @ L.R_I_L.T)
    if not (np.all(z > 0) and np.all((uv >= -0.5) & (uv <= [K.width - 0.5, K.height - 0.5]))):
        return VisionResult(False, reason="out of view")
    return VisionResult(True, R_bar=Rb.copy(), xbar_h=xh.copy(), t_exposure_s=t)


def log_rotation_error(Ra, Rb) -> float:
    from vtrack.geometry.so3 import log_so3
    return float(np.linalg.norm(log_so3(Ra @ Rb.T)))


def _series(ax, t, Y, labels, title, ylabel=None):
    for i, lab in enumerate(labels):
        ax.plot(t, Y[:, i], label=lab)
    ax.set_xlabel("t (s)")
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def _trajectories(fig, curves, title):
    """Panel 1 of the seed's figures: 3-D paths (NED positions drawn as altitude)."""
    ax = fig.add_subplot(2, 3, 1, projection="3d")
    for X, style, label in curves:
        ax.plot(X[:, 0], X[:, 1], -X[:, 2], style, ms=2, markevery=30, label=label)
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")
    ax.set_title(title)
    ax.legend(fontsize=8)


def _effort_and_rates(fig, log, effort_title, rates_title):
    """Panels 4 and 5: u1 and the torques applied, the pan-tilt rate commands."""
    _series(fig.add_subplot(2, 3, 4), log.t, np.column_stack((log.u1, log.tau)),
            ["u1 (N)", "u2 (N·m)", "u3 (N·m)", "u4 (N·m)"], effort_title)
    _series(fig.add_subplot(2, 3, 5), log.t, log.gimbal_rate, ["θ̇_p", "θ̇_t"], rates_title,
            "rad/s")


def plot_model_flight(log: ModelLog, path, title: str | None = None):
    """Figures in the manner of the seed's Figs. 3-6 for a model flight; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(14, 9))
    _trajectories(fig, [(log.x_L, "s-", "leader (□)"), (log.x_F, "^-", "follower (△)")],
                  "Trajectories (cf. seed Fig. 3)")
    _series(fig.add_subplot(2, 3, 2), log.t, log.xbar_h, ["x̄_h,x", "x̄_h,y", "x̄_h,z"],
            "True position error x̄_h (dimensionless, cf. Fig. 4)")
    _series(fig.add_subplot(2, 3, 3), log.t, 1e3 * log.e_theta, ["e_θ,x", "e_θ,y", "e_θ,z"],
            "True orientation error e_θ (cf. Fig. 4)", "mrad")
    _effort_and_rates(fig, log, "Control effort (cf. Fig. 5)",
                      "Pan-tilt rate commands θ̇_c (cf. Fig. 6)")
    ax = fig.add_subplot(2, 3, 6)
    vis = log.in_view
    for i in range(8):
        ax.plot(np.where(vis, log.uv[:, i, 0], np.nan), np.where(vis, log.uv[:, i, 1], np.nan),
                lw=0.8)
    ax.set_xlim(0, 640)
    ax.set_ylim(480, 0)
    ax.set_aspect("equal")
    ax.set_title("Ideal feature tracks in the image (px)")
    fig.suptitle(title or f"Model flight: {log.scenario} — position hold (controller pending)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
