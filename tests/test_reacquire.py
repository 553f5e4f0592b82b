"""Re-acquire after a loss and the visibility-aware limits (issue 15; not in the seed):
vtrack/companion/reacquire.py, vtrack/companion/control/visibility.py."""

import dataclasses
import math
import os

import numpy as np
import pytest

from test_companion_core import (LOITER, OFFBOARD, Bench, make,  # the core's scripted vehicle
                                 reference_upload)
from vtrack import config as scenario
from vtrack.companion import reacquire
from vtrack.companion.control.visibility import image_velocity, limit_rates, visibility_scale
from vtrack.geometry.camera import Intrinsics, project
from vtrack.geometry.pantilt import R_F_C
from vtrack.geometry.so3 import exp_so3, rpy_to_R
from vtrack.companion.vision.result import VisionResult
from vtrack.wire.records import Event


class AtGoal(Bench):
    """test_companion_core's Bench, its vision measuring the desired pose (x̄_h = 0, so a
    search that sees the pattern again has settled at once)."""

    def step(self, deliver=True, control=True):
        was, self.vision = self.vision, False
        t = self.t
        data = super().step(deliver, control=False)
        self.vision = was
        if deliver and self.vision and (self.k - 1) % 8 == 0:
            self.c.on_vision(VisionResult(True, t_exposure_s=t, R_bar=np.eye(3),
                                          xbar_h=np.zeros(3), features_used=8,
                                          reproj_rms_px=0.1, path="detect"))
        if deliver and control:
            self.take(self.c.tick({"step": self.k - 1, "t_ns": int(round(t * 1e9))}))
        return data


def with_options(sc, reacq=None, vis=None):
    c = sc.controller
    return dataclasses.replace(sc, controller=dataclasses.replace(
        c, reacquire=dataclasses.replace(c.reacquire, **(reacq or {})),
        visibility=dataclasses.replace(c.visibility, **(vis or {}))))


@pytest.fixture(scope="module")
def sc_on():
    return with_options(scenario.load("leader-follow"), {"enabled": True, "timeout_s": 2.0,
                                                         "max_attempts": 2})


@pytest.fixture(scope="module")
def reference(sc_on):
    return reference_upload(sc_on)


def test_off_in_every_seed_scenario():
    for name in ("leader-follow", "track-circle", "leader-follow-ff", "track-circle-ff"):
        c = scenario.load(name).controller
        assert not c.reacquire.enabled and not c.visibility.enabled


@pytest.mark.parametrize("key,value", [("timeout_s", 0.0), ("max_attempts", 0),
                                       ("max_climb_m", -1.0), ("gimbal_gain", 0.0)])
def test_keys_are_validated(key, value):
    t, _ = scenario.load_table("leader-follow")
    t["controller"]["reacquire"] = {key: value}
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(t)
    assert e.value.key == f"controller.reacquire.{key}"


# --------------------------------------------------------------------------- pure parts


def test_prediction_is_the_leader_in_I():
    """predict_leader_I inverts (30): the relative position and velocity the estimator
    holds, rotated into I through the body and the gimbal (8)."""
    d = 10.0
    R_I_F, pan, tilt = rpy_to_R([0.05, -0.1, 0.7]), 0.3, -0.2
    R_I_C = R_I_F @ R_F_C(pan, tilt)
    Rb = exp_so3(np.array([0.02, -0.05, 0.3]))
    rel_C = np.array([1.5, -2.0, 9.0])  # the leader's plate centre in C (m)
    xh = (rel_C - Rb @ np.array([0.0, 0.0, d])) / d
    v_C = np.array([0.4, 0.1, 0.0])
    p, v = reacquire.predict_leader_I(Rb, xh, d, R_I_F, pan, tilt, v_C / d)
    np.testing.assert_allclose(p, R_I_C @ rel_C, atol=1e-12)
    np.testing.assert_allclose(v, R_I_C @ v_C, atol=1e-12)


@pytest.mark.parametrize("target", [[3.0, 0.0, 10.0], [0.0, -4.0, 8.0], [2.0, 2.5, 6.0]])
def test_aim_puts_the_optical_axis_on_the_target(target):
    R_I_F = rpy_to_R([0.1, 0.05, 1.2])
    pan, tilt = reacquire.aim_pan_tilt(np.array(target), R_I_F, 1.45, 1.45)
    axis = R_I_F @ R_F_C(pan, tilt) @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axis, np.array(target) / np.linalg.norm(target), atol=1e-9)


def test_aim_stays_inside_the_gimbal_limits():
    pan, tilt = reacquire.aim_pan_tilt(np.array([0.0, 50.0, 1.0]), np.eye(3), 1.0, 1.0)
    assert abs(pan) <= 0.95 and abs(tilt) <= 0.95


def test_level_and_climb_levels_damps_and_climbs():
    lim = reacquire.SearchLimits()
    R = rpy_to_R([0.2, -0.1, 0.5])  # rolled right, pitched down
    rates, thrust = reacquire.level_and_climb(R, np.zeros(3), 0.0, lim)
    assert rates[0] < 0 and rates[1] > 0 and rates[2] == 0.0  # back toward level
    assert thrust == pytest.approx(lim.mass_kg * lim.gravity_m_s2 * math.cos(0.2) *
                                   math.cos(0.1), rel=1e-6)
    _, t_climb = reacquire.level_and_climb(np.eye(3), np.zeros(3), 1.0, lim)
    assert t_climb > lim.mass_kg * lim.gravity_m_s2
    # level, flying north: tilt back (nose up, pitch rate > 0), never past max_tilt_rad
    rates, _ = reacquire.level_and_climb(np.eye(3), np.array([5.0, 0.0, 0.0]), 0.0, lim)
    assert rates[1] > 0 and abs(rates[1]) <= lim.attitude_gain * math.sin(lim.max_tilt_rad) + 1e-9


def test_search_aims_climbs_times_out_and_counts_attempts():
    lim = reacquire.SearchLimits(timeout_s=1.0, max_climb_m=0.5, max_attempts=2)
    s = reacquire.Search(lim)
    assert s.start(0.0, np.array([5.0, 0.0, 10.0]), np.zeros(3)) is None
    cmd = s.step(0.0, np.eye(3), np.zeros(3), 0.0, 0.0)
    assert cmd.tilt_rate > 0 and cmd.pan_rate == pytest.approx(0.0)  # north = tilt +
    assert cmd.thrust_n > lim.mass_kg * lim.gravity_m_s2  # climbing
    # climbed max_climb_m (from the velocity it integrates): holds height
    for k in range(1, 11):
        cmd = s.step(0.1 * k, np.eye(3), np.array([0.0, 0.0, -1.0]), 0.0, 0.0)
    assert s.climbed >= lim.max_climb_m
    assert cmd.thrust_n < lim.mass_kg * lim.gravity_m_s2  # stop the climb
    assert s.step(1.05, np.eye(3), np.zeros(3), 0.0, 0.0) is None and "1 s" in s.gave_up
    s.gave_up = None
    assert s.start(2.0, np.ones(3), np.zeros(3)) is None
    assert s.found(2.5) == pytest.approx(0.5) and not s.active
    assert "2 of 2" in s.start(3.0, np.ones(3), np.zeros(3))


def test_search_follows_the_predicted_leader():
    """The prediction moves with the leader's velocity and against the follower's."""
    s = reacquire.Search(reacquire.SearchLimits())
    s.start(0.0, np.array([0.0, 0.0, 10.0]), np.array([1.0, 0.0, 0.0]))
    s.step(0.0, np.eye(3), np.zeros(3), 0.0, 0.0)
    s.step(2.0, np.eye(3), np.array([0.5, 0.0, 0.0]), 0.0, 0.0)
    np.testing.assert_allclose(s.p, [1.0, 0.0, 10.0])


# --------------------------------------------------------------------------- visibility


def test_image_velocity_matches_the_projection():
    """The interaction matrix against a finite difference of geometry.camera.project."""
    K = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    P = np.array([[1.0, -2.0, 10.0], [-3.0, 1.0, 12.0], [0.5, 0.5, 8.0]])
    v, w, h = np.array([0.3, -0.2, 0.5]), np.array([0.1, -0.2, 0.3]), 1e-6
    uv0, z = project(K, np.zeros(3), np.eye(3), P)
    uv1, _ = project(K, v * h, exp_so3(w * h), P)  # the camera moved by its twist in C
    tr, rot = image_velocity(uv0, z, 500.0, (319.5, 239.5), v, w)
    np.testing.assert_allclose(tr + rot, (uv1 - uv0) / h, rtol=1e-4, atol=1e-3)


def test_visibility_scale_bounds_the_rotation():
    """controller.visibility.limiter = "scale" (roa8); "project": test_visibility_limiter.py."""
    uv = np.array([[600.0, 240.0], [320.0, 240.0]])
    Z = np.full(2, 10.0)
    f, c, size = 500.0, (319.5, 239.5), (640, 480)
    # a yaw-free rotation about C's y moves features toward −u: harmless for 600 px...
    assert visibility_scale(uv, Z, f, c, size, np.zeros(3), [0.0, 0.2, 0.0], 0.2, 10) == 1.0
    # ...toward +u: the 600 px feature may move ≤ 629 − 600 px in 0.2 s
    w = np.array([0.0, -1.0, 0.0])
    s = visibility_scale(uv, Z, f, c, size, np.zeros(3), w, 0.2, 10)
    assert 0.0 < s < 1.0
    _, rot = image_velocity(uv, Z, f, c, np.zeros(3), w)
    assert uv[0, 0] + 0.2 * s * rot[0, 0] == pytest.approx(640 - 1 - 10)
    # the scaled command, through (8)-(9): Ū_n's rotational part only
    Un = np.array([-6.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # tilt rate: C rotates about x_F
    out, s2 = limit_rates(Un, uv, Z, f, c, size, 0.0, 0.0, np.zeros(3), 0.2, 10, "scale")
    assert out[0] == Un[0] and s2 <= 1.0
    np.testing.assert_allclose(out[1:], s2 * Un[1:])


# --------------------------------------------------------------------------- the core


def lose_and_find(sc_on, reference, lost_s, found=True):
    c = make(sc_on, reference)
    b = AtGoal(c)
    assert c.command("follow").ok
    b.run(3.0)
    assert c.mode == "following" and b.mode == OFFBOARD
    b.vision = False
    b.run(lost_s)
    return c, b


def test_lost_then_searching_then_reacquired(sc_on, reference):
    c, b = lose_and_find(sc_on, reference, 1.5)
    assert c.mode == "searching" and c.streaming and c.state().mode == "searching"
    names = [Event.of(e) for _t, e in c.events]
    assert Event.LEADER_LOST in names and Event.SEARCHING in names
    assert Event.HOLDING not in names
    n0 = len(b.offboard_requests())
    sp = b.setpoints(after=b.t - 0.3)
    assert sp, "the search streams setpoints (OFFBOARD is kept, not asked for again)"
    b.vision = True
    b.run(0.5)
    assert c.mode == "following"
    assert any(Event.of(e) == Event.REACQUIRED for _t, e in c.events)
    assert any(t.startswith("re-acquired") for t in b.texts())
    assert len(b.offboard_requests()) == n0  # never re-asked


def test_search_gives_up_after_its_timeout(sc_on, reference):
    c, b = lose_and_find(sc_on, reference, 1.0 + 2.0 + 0.3)  # hold 1 s, timeout 2 s
    assert c.mode == "stopped" and not c.streaming
    assert any(Event.of(e) == Event.SEARCH_GAVE_UP for _t, e in c.events)
    assert "Vision lost: stopping setpoints" in b.texts()


def test_attempts_are_bounded(sc_on, reference):
    c, b = lose_and_find(sc_on, reference, 1.3)
    for _ in range(2):
        b.vision = True
        b.run(0.5)  # settle_frames (10) frames first
        assert c.mode == "following"
        b.vision = False
        b.run(1.3)
    # the third loss: 2 of 2 searches used → the core's hold, then stop
    assert c.mode == "holding"
    assert sum(Event.of(e) == Event.SEARCHING for _t, e in c.events) == 2
    b.run(2.0)
    assert c.mode == "stopped"


def test_the_pilot_wins_over_a_search(sc_on, reference):
    """Issue 13: the pilot takes the vehicle during a search: preempted, never re-taken,
    even when the pattern comes back."""
    c, b = lose_and_find(sc_on, reference, 1.5)
    assert c.mode == "searching"
    n0 = len(b.offboard_requests())
    b.pilot(LOITER)  # an RC switch: seen at the next heartbeat
    b.run(1.2)
    assert c.mode == "preempted" and not c.streaming
    b.vision = True
    b.run(2.0)
    assert c.mode == "preempted" and len(b.offboard_requests()) == n0
    t_pre = next(t for t, e in c.events if Event.of(e) == Event.PREEMPTED)
    assert not b.setpoints(after=t_pre + 0.01)


def test_no_search_before_offboard(sc_on, reference):
    """Lost while still engaging (OFFBOARD never granted): the core's own rules, no
    search."""
    c = make(sc_on, reference)
    b = AtGoal(c, grant=False)
    assert c.command("follow").ok
    b.run(0.5)
    b.vision = False
    b.run(1.5)
    assert c.mode != "searching"
    assert not any(Event.of(e) == Event.SEARCHING for _t, e in c.events)


# --------------------------------------------------------------------------- a rung


@pytest.mark.slow  # ~5 s of 1 kHz physics, twice (single process)
def test_model_rung_leader_leaves_the_view_and_is_found_again():
    """The model rung with the companion's loss rules (ladder/model_flight.py, loss=True):
    15 m above a leader circling at 1 m/s, yawed 0.78 rad, the law as printed swings the
    pattern out of view within ~2 s (issue 15's report).  Without re-acquire the follow
    ends (stopped); with it the search finds the pattern again and the law re-engages."""
    from vtrack.ladder.model_flight import _run_seed

    base = scenario.load("leader-follow")
    lp = dataclasses.replace(base.leader.path, radius_m=10.0, speed_m_s=1.0)
    v = dataclasses.replace(base.vehicle, initial_position_m=[0.0, 0.0, -15.0],
                            initial_rpy_rad=[0.0, 0.0, 0.78])
    sc = dataclasses.replace(base, vehicle=v,
                             leader=dataclasses.replace(base.leader, path=lp))
    off = _run_seed(sc, 2.6, loss=True)
    assert off.mode[-1] == 1 and not off.in_view[-1]  # holding (stops 2 s later)
    on = _run_seed(with_options(sc, {"enabled": True}), 5.5, loss=True)  # settles ≤ 3 s
    texts = [e[1] for e in on.events]
    assert any(x.startswith("searching") for x in texts), texts
    assert any(x.startswith("re-acquired") for x in texts), texts
    assert 2 in on.mode and 0 in on.mode[list(on.mode).index(2):]  # following again


def test_leader_yaw_error():
    """The leader's heading from R̄ (14): a leader yawed 0.3 rad from the body, seen by a
    camera straight down."""
    R_I_F = rpy_to_R([0.0, 0.0, 1.0])
    R_I_L = rpy_to_R([0.0, 0.0, 1.3])
    R_bar = (R_I_F @ R_F_C(0.0, 0.0)).T @ R_I_L  # R_L^C with R_L*^C = I
    assert reacquire.leader_yaw_error(R_bar, R_I_F, 0.0, 0.0) == pytest.approx(0.3)


@pytest.mark.slow
def test_sitl_camera_lost_then_found_again_and_reconverges(tmp_path):
    """SITL rung, lockstep, 16 s of sim (as tests/test_companion.py): `sitl vehicle` and
    `sitl companion` over zenoh, leader-follow-ff (the leader circling at 0.5 m/s) with
    controller.reacquire on; the camera delivers nothing (SIM_CAM_FAIL = 1, PARAM_SET on
    mavlink/in) from 4 s to 6 s of sim time.  The companion reports the loss, searches
    while it keeps streaming (OFFBOARD stays ours: no offboard-loss failsafe), sees the
    pattern again, re-engages without asking for OFFBOARD a second time, and
    **re-converges** (ground truth): ‖x_CL − x_CL*‖ never above 1.5 m after the
    re-engagement and under 0.2 m from 5 s after it (the law as configured holds
    0.02 m here, docs/FEEDFORWARD.md; before engage_ramp_s it re-diverged to > 8 m,
    docs/REACQUIRE.md)."""
    import json
    import signal
    import subprocess
    import sys
    import time

    import cv2
    import zenoh

    from vehicle_helpers import ROOT, VehicleProcess
    from vtrack.companion.vision.reference import save_intrinsics
    from vtrack.ladder.summary import error_series
    from vtrack.vehicle.camera.reference import leader_reference_view
    from vtrack.wire import keys
    from vtrack.wire.mav import Codec, mavlink
    from vtrack.wire.session import open_session

    t, _ = scenario.load_table("leader-follow-ff")
    t["controller"]["reacquire"] = {"enabled": True, "timeout_s": 4.0}
    path = tmp_path / "s.toml"
    path.write_text(scenario.dumps(t))
    sc = scenario.load(path)
    img, K = leader_reference_view(sc)
    cv2.imwrite(str(tmp_path / "ref.png"), img)
    save_intrinsics(tmp_path / "ref.yaml", K.A, (K.width, K.height))
    fail_at, back_at, duration = 4.0, 6.0, 16.0
    truth = []
    # the faults go in at exact ticks: this test is a lockstep client of the vehicle (as
    # tests/test_companion_preemption.py), acknowledging each tick after it has sent what
    # is due there; a packet sent on seeing the truth lands wherever the wall clock puts
    # it, and 20 ms of difference in the outage changes the re-engagement (1.03 m or
    # more than 1.5 m after it, from 4.00 or 4.02 s)
    with VehicleProcess("--scenario", str(path), "--clock", "lockstep", "--start", "air",
                        "--lockstep-clients", "2", "--no-udp", "--duration", str(duration),
                        stats=tmp_path / "veh.json") as vp:
        s = open_session(connect=[vp.endpoint])
        tr = s.declare_subscriber(keys.key("truth", 1), zenoh.handlers.FifoChannel(10 ** 5))
        clk = s.declare_subscriber(keys.key("clock", 1), zenoh.handlers.FifoChannel(10 ** 5))
        ack = s.declare_publisher(keys.key("clock/ack", 1), express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        env = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1")
        comp = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "companion", "--scenario",
                                 str(path), "--reference", str(tmp_path / "ref.png"),
                                 "--follow", "--intrinsics", str(tmp_path / "ref.yaml"),
                                 "--lockstep", "--connect", vp.endpoint, "--stats-out",
                                 str(tmp_path / "comp.json"),
                                 # the vehicle ends first (--duration): not a lost vehicle
                                 # however slow its exit on a busy machine
                                 "--vehicle-timeout", "120"],
                                env=env, stderr=subprocess.PIPE, text=True)
        sent = []  # the faults injected, in sim time order
        t0 = time.time()
        try:
            last = -1
            while vp.proc.poll() is None and time.time() - t0 < 600:
                while (smp := tr.try_recv()) is not None:
                    truth.append(json.loads(smp.payload.to_bytes()))
                smp = clk.try_recv() if len(sent) < 2 else None
                if smp is None:
                    time.sleep(0.001)
                    continue
                tick = json.loads(smp.payload.to_bytes())
                if tick["step"] <= last:
                    continue  # a tick re-published while the vehicle waits
                last, now = tick["step"], tick["t_ns"] * 1e-9
                packet = None
                for at, v in ((fail_at, 1.0), (back_at, 0.0)):
                    if now >= at - 1e-9 and at not in sent:
                        sent.append(at)
                        packet = Codec(255, 190).pack(mavlink.MAVLink_param_set_message(
                            1, 1, b"SIM_CAM_FAIL", v, mavlink.MAV_PARAM_TYPE_REAL32))
                # the packet rides on the ack, applied as the ack is taken (as the
                # companion's commands); after the last fault the clock is released
                ack.put(json.dumps({"step": last, "client": "test"} |
                                   ({"until": 2 ** 62} if len(sent) == 2 else {})),
                        attachment=packet)
            while (smp := tr.try_recv()) is not None:
                truth.append(json.loads(smp.payload.to_bytes()))
        finally:
            comp.send_signal(signal.SIGINT)
            _, err = comp.communicate(timeout=60)
            s.close()
        assert vp.stop() == 0 and comp.returncode == 0, err[-2000:]
    (tmp_path / "truth.json").write_text(json.dumps(truth))  # for a look when it fails
    assert sent == [fail_at, back_at]
    veh = json.loads((tmp_path / "veh.json").read_text())
    ev = json.loads((tmp_path / "comp.json").read_text())["events"]
    kinds = [Event.of(e[1]) for e in ev]
    for k in (Event.LEADER_LOST, Event.SEARCHING, Event.REACQUIRED):
        assert k in kinds, ev
    t_lost = next(e[0] for e in ev if Event.of(e[1]) == Event.LEADER_LOST)
    t_back = next(e[0] for e in ev if Event.of(e[1]) == Event.REACQUIRED)
    assert fail_at < t_lost < back_at < t_back, ev
    assert kinds.count(Event.OFFBOARD_REQUESTED) == 1  # asked once, at the start
    assert kinds.count(Event.LEADER_LOST) == 1, ev  # not lost again after re-engaging
    assert Event.STOPPED_STREAMING not in kinds and Event.HOLDING not in kinds
    modes = [e[1] for e in veh["events"]]
    assert "mode OFFBOARD" in modes
    assert not any("offboard lost" in m.lower() for m in modes), modes
    # re-convergence, from ground truth
    tt, pos, _ori = error_series(truth, sc)
    assert tt[-1] >= duration - 0.5
    after = pos[tt >= t_back]
    late = pos[tt >= t_back + 5.0]
    assert len(late) >= 10 and np.all(np.isfinite(after)), (len(late), after)
    assert after.max() < 1.5, f"re-engaged, then {after.max():.2f} m away"
    # the τ_y burst that once came at ≈ 14 s (±5 N·m, 0.8 m of x_CL error in the camera
    # frame) was the feed-forward's fade dithering with fresh frames at 2 m/s²
    # (FadeLimits.accel_down_seen_m_s2, docs/FEEDFORWARD.md); measured since: 0.036 m
    assert late.max() < 0.2, (f"not re-converged: {late.max():.3f} m in "
                              f"[{t_back + 5:.1f}, {tt[-1]:.1f}] s")
    print(f"re-engaged at {t_back:.2f} s; max after {after.max():.3f} m, late max {late.max():.3f} m")


# --------------------------------------------------------------------------- re-engagement


def test_engage_ramp_zeroes_r_then_fades_out():
    """EngageRamp: the law's r = [r_p; e_θ] (35) is zero at the re-engagement, half the
    true one halfway through the ramp (for a still state), the law's own inputs after."""
    from vtrack.companion.control.leader_follower import Gains, LFState, auxiliary
    g = Gains.from_scenario(scenario.load("leader-follow"))
    Rb = exp_so3(np.array([0.01, -0.03, 0.05]))
    xh, v, pan, tilt = np.array([0.04, 0.0, 0.03]), np.array([0.3, 0.05, -0.2]), 0.02, 0.05

    def r_of(Rb_, xh_):
        return auxiliary(LFState(Rb_, xh_, v, np.zeros(3), pan, tilt), g, False)[4]

    ramp = reacquire.EngageRamp(10.0, 2.0)
    Rb0, xh0, done = ramp.apply(g, 10.0, Rb, xh, v, pan, tilt, None)
    assert not done
    np.testing.assert_allclose(r_of(Rb0, xh0), 0.0, atol=1e-12)
    Rb1, xh1, _ = ramp.apply(g, 11.0, Rb, xh, v, pan, tilt, None)
    np.testing.assert_allclose(r_of(Rb1, xh1), 0.5 * r_of(Rb, xh), atol=2e-3)
    Rb2, xh2, done = ramp.apply(g, 12.0, Rb, xh, v, pan, tilt, None)
    assert done and Rb2 is Rb and xh2 is xh


def test_engage_ramp_with_a_position_error_limit():
    from vtrack.companion.control.leader_follower import Gains, LFState, auxiliary
    g = dataclasses.replace(Gains.from_scenario(scenario.load("leader-follow")),
                            position_error_limit=0.05)
    xh, v = np.array([0.3, 0.0, -0.2]), np.array([0.2, 0.0, 0.0])
    Rb, xh0, _ = reacquire.EngageRamp(0.0, 3.0).apply(g, 0.0, np.eye(3), xh, v, 0.0, 0.0, None)
    r = auxiliary(LFState(Rb, xh0, v, np.zeros(3), 0.0, 0.0), g, False)[4]
    np.testing.assert_allclose(r, 0.0, atol=1e-12)


def test_warm_start_puts_the_predicted_leader_velocity_in_the_drift():
    from vtrack.companion.estimator.relative_pose import RelativePoseEstimator
    est = RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005)
    R_I_C = rpy_to_R([0.1, -0.05, 1.0]) @ R_F_C(0.2, -0.1)
    v_L = np.array([0.5, -0.2, 0.0])
    reacquire.warm_start(est, v_L, R_I_C)
    np.testing.assert_allclose(R_I_C @ (est.d_star * est.x_drift), v_L, atol=1e-12)
    off = RelativePoseEstimator(10.0, gain=0.04)  # no drift rates learnt: nothing to start
    reacquire.warm_start(off, v_L, R_I_C)
    assert not off.x_drift.any()


def test_settle_needs_frames_and_the_keys_reach_the_limits():
    t, _ = scenario.load_table("leader-follow")
    t["controller"]["reacquire"] = {"enabled": True, "settle_frames": 4, "settle_s": 5.0,
                                    "settle_position_m": 0.2, "engage_ramp_s": 1.5}
    lim = reacquire.SearchLimits.from_scenario(scenario.parse(t))
    assert (lim.settle_frames, lim.settle_s, lim.settle_position_m, lim.engage_ramp_s) == \
        (4, 5.0, 0.2, 1.5)
    s = reacquire.Search(lim)
    s.start(0.0, np.array([0.0, 0.0, 10.0]), np.zeros(3))
    for k in range(4):  # at the goal, still: ready once 4 distinct frames were measured
        assert not s.ready(0.1 * k, np.zeros(3))
        for _ in range(3):  # several control periods per frame count once
            s.seen(0.1 * k, np.array([0.0, 0.0, 10.0]), 10.0, 0.0, None, t_meas=0.1 * k)
    assert s.ready(0.35, np.zeros(3))
    s2 = reacquire.Search(lim)
    s2.start(0.0, np.array([0.0, 0.0, 10.0]), np.zeros(3))
    s2.seen(1.0, np.array([3.0, 0.0, 10.0]), 10.0, 0.0, None, t_meas=1.0)  # 3 m off
    assert not s2.ready(5.9, np.zeros(3)) and s2.ready(6.0, np.zeros(3))  # settle_s


def test_settle_on_the_law_errors_waits_for_x_bar_h_and_e_theta():
    """controller.reacquire.settle_xbar_h / settle_e_theta_rad (0 = off): the camera at
    the settling target is not enough while the law's own errors are large (a camera turned
    0.3 rad with x̄_h making up for it, roa7's model-rung figure); settle_s still ends it."""
    t, _ = scenario.load_table("leader-follow")
    t["controller"]["reacquire"] = {"enabled": True, "settle_frames": 2, "settle_s": 3.0,
                                    "settle_xbar_h": 0.02, "settle_e_theta_rad": 0.05}
    lim = reacquire.SearchLimits.from_scenario(scenario.parse(t))
    assert (lim.settle_xbar_h, lim.settle_e_theta_rad) == (0.02, 0.05)
    off = dataclasses.replace(lim, settle_xbar_h=0.0, settle_e_theta_rad=0.0)
    p = np.array([0.0, 0.0, 10.0])  # the leader d* straight below: the camera at its target
    turned = (exp_so3(np.array([0.3, 0.0, 0.0])), np.array([0.0, -0.3, 0.0]))
    for lims, ready_when_turned in ((lim, False), (off, True)):
        s = reacquire.Search(lims)
        s.start(0.0, p, np.zeros(3))
        for k in range(3):
            assert s.law_errors(*turned)[1] == pytest.approx(0.3)
            s.seen(0.1 * k, p, 10.0, 0.0, None, t_meas=0.1 * k)
        assert s.ready(0.25, np.zeros(3)) is ready_when_turned
        assert s.ready(3.0, np.zeros(3))  # settle_s after the sighting, either way
    s = reacquire.Search(lim)
    s.start(0.0, p, np.zeros(3))
    for k in range(3):
        s.law_errors(exp_so3(np.array([0.01, 0.0, 0.0])), np.array([0.005, 0.0, 0.0]))
        s.seen(0.1 * k, p, 10.0, 0.0, None, t_meas=0.1 * k)
    assert s.ready(0.25, np.zeros(3))  # both within their keys
    s.law_errors(np.eye(3), np.array([0.03, 0.0, 0.0]))
    assert not s.ready(0.26, np.zeros(3))  # x̄_h 0.03 from x̄_h,ref = 0


@pytest.mark.parametrize("key,value", [("settle_frames", 0), ("settle_s", 0.0),
                                       ("engage_ramp_s", -1.0), ("settle_position_m", 0.0),
                                       ("settle_xbar_h", -0.1), ("settle_e_theta_rad", 4.0)])
def test_settle_keys_are_validated(key, value):
    t, _ = scenario.load_table("leader-follow")
    t["controller"]["reacquire"] = {key: value}
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(t)
    assert e.value.key == f"controller.reacquire.{key}"


def test_search_after_s_starts_the_search_before_the_core_would_hold(sc_on, reference):
    """controller.reacquire.search_after_s: the search takes over 0.3 s after the last
    measured frame instead of after companion.loss_hold_s (1 s), so the law does not run
    blind on the propagated estimate for a second; 0 keeps loss_hold_s."""
    assert reacquire.SearchLimits(search_after_s=0.0).lost_after(1.0) == 1.0
    assert reacquire.SearchLimits(search_after_s=0.3).lost_after(1.0) == 0.3
    assert reacquire.SearchLimits(search_after_s=5.0).lost_after(1.0) == 1.0  # ≤ hold
    early = with_options(sc_on, {"search_after_s": 0.3})
    assert reacquire.SearchLimits.from_scenario(early).search_after_s == 0.3
    c, b = lose_and_find(early, reference, 0.5)
    assert c.mode == "searching"
    t_lost = next(t for t, e in c.events if Event.of(e) == Event.LEADER_LOST)
    t_last = c.last_ok
    assert 0.3 <= t_lost - t_last <= 0.3 + 0.02  # one control period late at most
    b.vision = True
    b.run(0.5)
    assert c.mode == "following"
    c2, _ = lose_and_find(sc_on, reference, 0.5)  # the default: still following, blind
    assert c2.mode == "following"
    assert not any(Event.of(e) == Event.LEADER_LOST for _t, e in c2.events)


@pytest.mark.parametrize("value", [-0.1, 11.0])
def test_search_after_s_is_validated(value):
    t, _ = scenario.load_table("leader-follow")
    t.setdefault("controller", {})["reacquire"] = {"search_after_s": value}
    with pytest.raises(scenario.ScenarioError, match="search_after_s"):
        scenario.parse(t)
