"""The companion on standard interfaces only against a real vehicle process: MAVLink over
real UDP (pymavlink ``udpin:``), the camera as RTP/H.264 decoded by FFmpeg (PyAV), no
zenoh in the companion.  Real time (the standard link has no lockstep): the assertions
are on counts and on the flight's ground truth, never on wall-clock times."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vehicle_helpers import ROOT, free_port, wait_until

pytest.importorskip("av")

PY = [sys.executable, "-m", "vtrack.cli"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
FORBIDDEN = ("SET_ATTITUDE_TARGET", "GIMBAL_MANAGER_SET_ATTITUDE", "GIMBAL_MANAGER_SET_PITCHYAW",
             "SET_POSITION_TARGET_LOCAL_NED", "SET_MODE", "COMMAND_LONG/MAV_CMD_DO_SET_MODE",
             "COMMAND_LONG/MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE",
             "COMMAND_LONG/MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW",
             "COMMAND_LONG/MAV_CMD_COMPONENT_ARM_DISARM")


def _reference(tmp: Path):
    from vtrack import config as scn
    from vtrack.gcs.run import _reference as render

    render(scn.load("leader-follow"), tmp)


@pytest.mark.slow
def test_dry_run_sends_no_setpoint_mode_or_gimbal_command(tmp_path):
    """--dry-run: the law runs on real frames and telemetry (setpoints computed, logged,
    counted as withheld) while the vehicle, counting every message that reaches it, gets
    only HEARTBEAT, TIMESYNC, PARAM_REQUEST_READ, SET_MESSAGE_INTERVAL and STATUSTEXT."""
    _reference(tmp_path)
    mport, vport = free_port(__import__("socket").SOCK_DGRAM), \
        free_port(__import__("socket").SOCK_DGRAM)
    from vtrack.vehicle.camera.stream import VideoStreamer
    VideoStreamer(640, 480, dest=("127.0.0.1", vport)).write_sdp(tmp_path / "s.sdp")
    ccmd = PY + ["companion", "--scenario", "leader-follow", "--mavlink",
                 f"udpin:127.0.0.1:{mport}", "--video", str(tmp_path / "s.sdp"),
                 "--calibration", str(tmp_path / "reference.yaml"),
                 "--reference", str(tmp_path / "reference.png"),
                 "--intrinsics", str(tmp_path / "reference.yaml"), "--follow", "--dry-run",
                 "--duration", "5", "--stats-out", str(tmp_path / "c.json")]
    clog = open(tmp_path / "c.log", "w")
    comp = subprocess.Popen(ccmd, stdout=clog, stderr=subprocess.STDOUT, env=ENV)
    veh = None
    try:
        wait_until(lambda: "sitl companion: MAVLink" in (tmp_path / "c.log").read_text()
                   or comp.poll() is not None, 90, "the companion listening")
        assert "DRY RUN" in (tmp_path / "c.log").read_text()
        veh = subprocess.Popen(PY + [
            "vehicle", "--scenario", "leader-follow", "--listen",
            f"tcp/127.0.0.1:{free_port()}", "--mavlink-udp", f"127.0.0.1:{mport}",
            "--video", f"udp://127.0.0.1:{vport}", "--start", "air", "--duration", "8",
            "--stats-out", str(tmp_path / "v.json")], stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, env=ENV, text=True)
        assert comp.wait(timeout=120) == 0, (tmp_path / "c.log").read_text()[-2000:]
        assert veh.wait(timeout=120) == 0, veh.stderr.read()[-2000:]
    finally:
        for p in (comp, veh):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        clog.close()
    c = json.loads((tmp_path / "c.json").read_text())
    v = json.loads((tmp_path / "v.json").read_text())
    got = v["mavlink_in_types"]
    # what reached the vehicle: the link works both ways, nothing commands it
    assert got.get("TIMESYNC", 0) > 0 and got.get("HEARTBEAT", 0) > 0
    assert got.get("PARAM_REQUEST_READ", 0) >= 1
    assert got.get("COMMAND_LONG/MAV_CMD_SET_MESSAGE_INTERVAL", 0) >= 2
    for name in FORBIDDEN:
        assert got.get(name, 0) == 0, (name, got)
    assert set(got) <= {"TIMESYNC", "HEARTBEAT", "PARAM_REQUEST_READ", "STATUSTEXT",
                        "COMMAND_LONG/MAV_CMD_SET_MESSAGE_INTERVAL"}, got
    assert v["mode"] != "OFFBOARD" and not any("OFFBOARD" in str(e[1]) for e in v["events"])
    assert v["mavlink_in_zenoh"] == 0
    # ... while the companion computed and withheld them
    s = c["standard_link"]
    # (the vehicle holds, its gimbal is not turned: the leader drives out of view, and the
    # companion ends holding, as it would in the hand of someone walking it on the ground)
    assert c["vision_ok"] > 0 and c["setpoints"] > 0 and c["mode"] in ("following", "holding")
    assert s["withheld"]["SET_ATTITUDE_TARGET"] == c["setpoints"]
    assert s["withheld"]["GIMBAL_MANAGER_SET_ATTITUDE"] == c["setpoints"]
    assert s["withheld"]["COMMAND_LONG/MAV_CMD_DO_SET_MODE"] >= 1
    assert c["exposure_to_command_ms"]["n"] > 0  # the law ran on mapped exposure times
    assert s["hover_source"] == "MPC_THR_HOVER"
    assert c["zenoh_loaded"] is False


@pytest.mark.slow
def test_standard_link_leader_follow_converges(tmp_path):
    """``sitl run --companion-link standard``, 12 s of sim in real time: on MAVLink/UDP +
    RTP alone the follower takes over, the leader drives off at 2 s and is followed, the
    orientation error closes and the position error stays at the seed law's level; the
    companion never loaded zenoh and everything the vehicle received came over UDP."""
    from vtrack import config as scn
    from vtrack.ladder.summary import error_series
    from vtrack.logs.reader import load

    out = tmp_path / "run"
    r = subprocess.run(PY + ["run", "leader-follow", "--companion-link", "standard",
                             "--duration", "12", "--out", str(out), "--no-progress",
                             "--no-report"], env=ENV, capture_output=True, text=True,
                       timeout=300)
    log = (out / "companion.log").read_text() if (out / "companion.log").exists() else ""
    assert (out / "summary.json").exists(), r.stderr[-3000:] + log[-2000:]
    veh = json.loads((out / "vehicle.json").read_text())
    summ = json.loads((out / "summary.json").read_text())
    comp = json.loads((out / "companion.json").read_text())
    # the wiring, whatever the machine's load: standard interfaces only
    assert summ["clock"] == "realtime"
    # the paused start (as the zenoh path's real time): the companion's link came up
    # against a stopped clock, and the clock ran from play, once
    vlog = (out / "vehicle.log").read_text()
    assert "no start within" not in vlog
    assert any("clock started" in e[1] for e in summ["gcs_events"]), summ["gcs_events"]
    ts = comp["standard_link"]["clock"]["timesync"]
    # (≥ 1 here: a vehicle starved by the box's load stalls > 5 ms and reads as stopped
    # again; once only, asserted below, when real time was kept)
    assert ts["stopped_answers"] >= 1 and ts["starts"] >= 1, ts
    assert "link ready" in log
    assert comp["zenoh_loaded"] is False and "--connect" not in log
    assert veh["mavlink_in_zenoh"] == 0 and veh["mavlink_in_types"]["SET_ATTITUDE_TARGET"] > 0
    sl = comp["standard_link"]
    assert sl["hover_initial"]["source"] == "MPC_THR_HOVER"
    assert sl["hover_source"] in ("MPC_THR_HOVER", "estimated")
    assert any("OFFBOARD" in str(e[1]) for e in veh["events"])
    clk = comp["standard_link"]["clock"]  # the clock mapping was measured and reported
    assert clk["timesync"]["samples"] > 50 and clk["uncertainty_ms"]["p50"] > 0
    assert comp["exposure_to_command_ms"]["n"] > 0
    assert sl["pace"] == "telemetry"  # a control period per new autopilot state
    assert comp["realtime"]["control_periods_for_vision"] == 0  # none early for a frame
    if r.returncode != 0 or summ["diverged"]:
        # a real-time flight on a machine that cannot keep real time says nothing about
        # the link: the vehicle ran slow, or the box is far above its two cores' worth
        # (the companion then stalls 0.3-0.5 s at a time: bench/standard_link.py)
        load1 = os.getloadavg()[0]
        rtf = veh.get("real_time_factor") or 0.0
        if rtf < 0.9 or load1 > 4.0:
            pytest.skip(f"real time not kept: vehicle at {rtf:.2f}x, load average {load1:.1f}")
    assert r.returncode == 0, r.stderr[-3000:] + log[-2000:]
    assert summ["diverged"] is False
    # real time kept: few periods without a new state (the fallback that keeps the
    # stream alive runs only when the vehicle's telemetry is late)
    assert sl["stale_periods"] < 0.1 * comp["ticks"], (sl["stale_periods"], comp["ticks"])
    assert ts["starts"] == 1, ts  # the clock ran from play, once
    assert comp["exposure_to_command_ms"]["n"] > 100  # the law ran on mapped frames
    # the hover thrust learnt in flight from HIGHRES_IMU: the airframe's m g / thrust_max
    est = sl["hover_estimate"]
    assert est["fused"] > 100 and est["valid"], est
    assert abs(est["hover_thrust"] - 0.6 * 9.81 / 20.0) < 0.01, est
    truth = [o for _t, o in load(out / "flight.mcap", ["/truth"])["/truth"]]
    t, pe, _oe = error_series(truth, scn.load(str(out / "scenario.toml")))
    t, pe = np.asarray(t), np.asarray(pe)
    early, late = t < t[0] + 1.0, t > t[-1] - 4.0
    assert np.all(np.isfinite(pe)) and pe[late].max() < 1.5, pe[late].max()
    assert np.sqrt(np.mean(pe[late] ** 2)) < 1.2
    assert _oe[late].mean() < 0.5 * _oe[early].mean(), (_oe[early].mean(), _oe[late].mean())


@pytest.mark.slow
def test_a_paused_vehicle_heartbeats_and_answers_timesync_with_its_stopped_time():
    """``sitl vehicle --paused`` on UDP, as a ``udpin:`` companion meets it: it sends its
    HEARTBEAT while paused (nothing else is scheduled: no ODOMETRY), answers TIMESYNC as
    PX4's mavlink_timesync does with tc1 = its time in ns, ≥ 1 at t = 0 (0 would read as
    a request) and the same while paused; once played (an ack of step 0 on clock/ack),
    its answers run with its clock."""
    from pymavlink import mavutil

    from vtrack.wire import keys
    from vtrack.wire.session import open_session
    from vehicle_helpers import VehicleProcess

    mport = free_port(__import__("socket").SOCK_DGRAM)
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mport}", source_system=1,
                                   source_component=191)
    with VehicleProcess("--scenario", "leader-follow", "--no-camera", "--mavlink-udp",
                        f"127.0.0.1:{mport}", "--paused", "--lockstep-timeout", "60",
                        "--duration", "3") as vp:
        seen: dict = {}
        wait_until(lambda: (msg := m.recv_match(blocking=True, timeout=0.1)) is not None
                   and seen.setdefault(msg.get_type(), msg) is not None
                   and "HEARTBEAT" in seen, 60, "a HEARTBEAT from the paused vehicle")
        answers = []

        def answer():
            m.mav.timesync_send(0, len(answers) + 1000)
            a = m.recv_match(type="TIMESYNC", blocking=True, timeout=0.5)
            if a is not None and a.ts1 == len(answers) + 1000:
                answers.append(a.tc1)
            return len(answers) >= 3
        wait_until(answer, 30, "three TIMESYNC answers while paused", step=0.05)
        assert answers[0] >= 1 and len(set(answers)) == 1, answers  # t = 0, stopped
        assert "ODOMETRY" not in seen and "ATTITUDE" not in seen, sorted(seen)
        s = open_session(connect=[vp.endpoint])
        try:
            ack = s.declare_publisher(keys.key("clock/ack", 1))

            def played():
                ack.put('{"step": 0, "client": "gcs"}')  # (until the session is matched)
                return m.recv_match(type="ODOMETRY", blocking=True, timeout=0.2)
            odo = wait_until(played, 30, "the clock to run after play")
            assert odo is not None
            wait_until(lambda: answer() and answers[-1] > answers[0], 30,
                       "an answer after play with the clock running", step=0.05)
        finally:
            s.close()
        assert vp.proc.wait(timeout=60) == 0
