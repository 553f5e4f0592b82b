"""A fleet: several followers of one leader in one world (issue 16).

Fast: the ``[[followers]]`` schema and each follower's own scenario, the aimed desired view
and its reference image, the separation monitor, one leader for every airframe.  Slow:
``sitl fleet`` in lockstep with two vehicles, each reachable on its own key space with its
own sysid, and the same bytes on a second run; ``sitl run`` of a two-follower fleet."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from vehicle_helpers import ROOT, free_port

ENV = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1")


def _formation_table(n=None, **top):
    from vtrack import config as scn
    table, _ = scn.load_table("formation")
    if n is not None:
        table["followers"] = table["followers"][:n]
    table.update(top)
    return table


# --------------------------------------------------------------------------- fast

def test_formation_gives_each_follower_its_own_complete_scenario():
    from vtrack import config as scn
    from vtrack.config.fleet import follower_scenarios, instance

    table = _formation_table()
    sc = scn.parse(table)
    assert [f.sysid for f in sc.followers] == [1, 2, 3] and sc.min_separation_m == 3.0
    fs = dict(follower_scenarios(table))
    assert sorted(fs) == [1, 2, 3] and [instance(s) for s in fs] == [0, 1, 2]
    assert fs[1].follow.desired_offset_m == [0.0, 0.0] and fs[1].gimbal.initial_pan_rad == 0.0
    for s, dy in ((2, 6.0), (3, -6.0)):
        assert fs[s].follow.desired_offset_m == [0.0, dy]
        assert fs[s].follow.desired_height_m == 10.0
        # the gimbal starts aimed at the leader from the desired offset: atan(6/10)
        assert fs[s].gimbal.initial_pan_rad == pytest.approx(np.sign(dy) * np.arctan(0.6))
        assert fs[s].vehicle.initial_position_m == [0.0, dy, -8.0]
        assert not fs[s].followers  # a follower's scenario is a one-follower scenario
    assert fs[2].leader == fs[3].leader == sc.leader  # one world


def test_a_follower_key_overrides_only_that_follower():
    from vtrack.config.fleet import follower_scenarios

    table = _formation_table()
    table["followers"][1]["camera"] = {"focal_px": 400.0}
    table["followers"][2]["controller"] = {"kp": 15.0}
    fs = dict(follower_scenarios(table))
    assert fs[2].camera.focal_px == 400.0 and fs[1].camera.focal_px == fs[3].camera.focal_px == 500.0
    assert fs[3].controller.kp == 15.0 and fs[2].controller.kp == 20.0
    assert fs[2].camera.width_px == 640  # merged key by key, the rest the scenario's


@pytest.mark.parametrize("edit, key", [
    (lambda t: t["followers"][1].update(sysid=1), "followers[1].sysid"),
    (lambda t: t["followers"][0].update(desired_offset_m=[1.0]), "followers[0].desired_offset_m"),
    (lambda t: t["followers"][2].update(camera={"focal_px": -1.0}), "followers[2].camera.focal_px"),
    (lambda t: t["followers"][0].update(wings=2), "followers[0].wings"),
    (lambda t: t.update(mode="track"), "followers"),
    (lambda t: t.update(min_separation_m=-1.0), "min_separation_m"),
])
def test_a_bad_fleet_scenario_names_the_key(edit, key):
    from vtrack import config as scn

    table = _formation_table()
    edit(table)
    with pytest.raises(scn.ScenarioError) as e:
        scn.parse(table)
    assert e.value.key == key, str(e.value)


def test_the_desired_view_looks_at_the_leader_and_its_reference_image_says_so():
    """Rendered at the follower's own desired pose, the reference image shows the pattern
    at the image centre, d* = the desired height, and the plane normal of R_L*^C."""
    from vtrack.companion.vision.reference import leader_reference
    from vtrack.config.fleet import follower_scenarios
    from vtrack.ladder.summary import desired_pose
    from vtrack.vehicle.camera.reference import leader_reference_view

    fs = dict(follower_scenarios(_formation_table()))
    for s in (1, 2):
        x_s, R_s, d_star = desired_pose(fs[s])
        assert x_s[:2] == pytest.approx([0.0, 0.0], abs=1e-12)  # on the optical axis
        img, K = leader_reference_view(fs[s])
        ref = leader_reference(img, K.A)
        assert ref.d_star == pytest.approx(d_star, rel=0.01)
        assert ref.n_star @ (R_s @ [0.0, 0.0, 1.0]) == pytest.approx(1.0, abs=0.01)
        centre = ref.points.mean(axis=0)
        assert np.linalg.norm(centre - [K.cx, K.cy]) < 15.0, centre
    assert desired_pose(fs[2])[0][2] == pytest.approx(np.hypot(6.0, 10.0))


def test_a_follower_at_its_desired_pose_scores_zero_error():
    from vtrack.config.fleet import follower_scenarios
    from vtrack.geometry.formation import desired_view
    from vtrack.ladder.summary import error_series
    from vtrack.vehicle.world.leader import Leader

    sc = dict(follower_scenarios(_formation_table()))[3]
    L = Leader.from_scenario(sc).state(7.0)
    p, pan, tilt, _x, _R = desired_view(sc.follow.desired_offset_m, 10.0)
    d = {"t": 7.0, "x_IF_I": (L.x_IL_I + L.R_I_L @ p).tolist(), "R_I_F": L.R_I_L.ravel().tolist(),
         "x_IL_I": L.x_IL_I.tolist(), "R_I_L": L.R_I_L.ravel().tolist(), "pan": pan, "tilt": tilt}
    _t, pe, oe = error_series([d], sc)
    assert pe[0] == pytest.approx(0.0, abs=1e-9) and oe[0] == pytest.approx(0.0, abs=1e-9)
    d["pan"] = 0.0  # camera straight down: the 0.54 rad of the aim is the error
    _t, pe, oe = error_series([d], sc)
    assert oe[0] == pytest.approx(np.arctan(0.6), abs=1e-6) and pe[0] > 5.0


def test_separation_events_when_a_pair_closes_in_and_when_it_opens_again():
    from vtrack.vehicle.fleet import SeparationMonitor

    m = SeparationMonitor(3.0)
    a = np.zeros(3)
    assert m.check(0.0, {1: a, 2: a + [0, 6, 0], 3: a + [0, -6, 0]}) == []
    ev = m.check(1.0, {1: a, 2: a + [0, 2.5, 0], 3: a + [0, -6, 0]})
    assert len(ev) == 1 and ev[0][0] == 1.0 and "vehicles 1 and 2 2.50 m" in ev[0][1]
    assert m.check(1.5, {1: a, 2: a + [0, 2.0, 0], 3: a + [0, -6, 0]}) == []  # still close
    ev = m.check(2.0, {1: a, 2: a + [0, 4.0, 0], 3: a + [0, -6, 0]})
    assert len(ev) == 1 and "apart again" in ev[0][1]
    d = m.as_dict()
    assert d["closest_m"] == pytest.approx(2.0) and d["closest_pair"] == [1, 2]
    assert d["closest_at_s"] == 1.5 and len(d["events"]) == 2


def test_real_time_lateness_percentiles_and_max_from_the_histogram():
    from vtrack.vehicle.fleet import Lateness

    late = Lateness()
    for k in range(1000):  # 980 steps on time (early), 19 at 1-2 ms, one stall of 42 ms
        late.add(-0.5 if k < 980 else (1.0 + (k - 980) * 0.05 if k < 999 else 42.0), k * 1e-3)
    d = late.as_dict()
    assert d["steps"] == 1000 and d["late_p50_ms"] == 0.0
    assert 1.0 <= d["late_p99_ms"] <= 2.0  # the 990th step: one of the 1-2 ms ones
    assert d["late_max_ms"] == 42.0 and d["late_max_at_s"] == pytest.approx(0.999)
    assert d["steps_late_over_5ms"] == 1
    late.add(250.0, 1.0)  # beyond the histogram's 100 ms: the max is still exact
    assert late.as_dict()["late_max_ms"] == 250.0 and late.percentile(100) == 250.0
    assert Lateness().as_dict()["late_p50_ms"] is None


def test_separation_in_one_call_for_many_airframes_as_pair_by_pair():
    from vtrack.vehicle.fleet import SeparationMonitor

    rng = np.random.default_rng(3)
    pos = {s: rng.uniform(-10, 10, 3) for s in range(1, 17)}
    mon = SeparationMonitor(4.0)
    mon.check(0.5, pos)
    pairs = [(a, b, float(np.linalg.norm(pos[a] - pos[b]))) for a in pos for b in pos if a < b]
    d, a, b = min((d, a, b) for a, b, d in pairs)
    assert mon.closest[1] == (a, b) and mon.closest[0] == pytest.approx(d)
    close = sorted((a, b) for a, b, d in pairs if d < 4.0)
    assert sorted(mon.below) == close and len(mon.events) == len(close)


def test_one_leader_for_every_airframe_and_each_its_own_identity():
    from vtrack.config.fleet import follower_scenarios
    from vtrack.vehicle.fleet import FleetSim

    fl = FleetSim(follower_scenarios(_formation_table()), start="air", camera=False)
    assert fl.sims[0].leader is fl.sims[1].leader is fl.sims[2].leader
    assert [s.sysid for s in fl.sims] == [1, 2, 3]
    assert [s.codecs[1].mav.srcSystem for s in fl.sims] == [1, 2, 3]
    pos = fl.positions()
    assert pos[2][1] - pos[1][1] == pytest.approx(6.0) and pos[3][1] - pos[1][1] == pytest.approx(-6.0)
    cams = FleetSim(follower_scenarios(_formation_table()), start="air")
    assert cams.scenes == 1 and cams.sims[0].camera.scene is cams.sims[2].camera.scene
    assert cams.sims[1].camera_mav is not None and cams.sims[1].camera_mav.sysid == 2
    with pytest.raises(ValueError, match="sysids must differ"):
        FleetSim([(1, fl.sims[0].sc), (1, fl.sims[1].sc)], camera=False)


def test_status_table_has_one_row_per_vehicle():
    from vtrack.gcs.fleet_status import format_table

    rows = [{"sysid": 1, "vehicle": {"mode": "OFFBOARD", "armed": True,
                                     "position_ned_m": [0.0, -10.0, -10.5], "time_s": 3.0},
             "companion": {"mode": "following", "streaming": True, "vision": {"ok": True},
                           "frames": 90, "vision_ok": 88}},
            {"sysid": 2, "vehicle": None, "companion": None}]
    out = format_table(rows).splitlines()
    assert out[0].split()[:3] == ["sysid", "mode", "armed"] and len(out) == 4
    assert out[2].split()[:3] == ["1", "OFFBOARD", "ARMED"] and "following" in out[2]
    assert out[3].split()[:2] == ["2", "no"] and "not answering" in out[3]
    assert format_table([]) == "no vehicle heard"


# --------------------------------------------------------------------------- slow

def _fly_fleet_lockstep(scen, ticks=150):
    """Run ``sitl fleet`` (2 camera-less vehicles, lockstep, this test its only client);
    at tick 20 ask vehicle 2 (over its own key) for AUTOPILOT_VERSION.  Returns
    ({key: [payload bytes]}, {sysid: set of source sysids heard on its key}, acks seen)."""
    import zenoh

    from vtrack.wire import keys
    from vtrack.wire.lockstep import parse_tel_stamp, parse_tick
    from vtrack.wire.mav import Codec, Parser, mavlink
    from vtrack.wire.session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "fleet", "--scenario", str(scen),
                          "--no-camera", "--clock", "lockstep", "--lockstep-clients", "1",
                          "--lockstep-period", "0.01", "--start", "air", "--no-udp",
                          "--listen", ep, "--duration", f"{ticks * 0.01:g}"],
                         env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got = {k: [] for k in ("1/truth", "2/truth", "1/out", "2/out")}
    # lockstep: each tick's attachment and each mavlink/out sample's stamp, by step
    on_tick = {1: {}, 2: {}}
    stamped = {1: {}, 2: {}}
    try:
        s = open_session(connect=[ep])
        clocks = {i: s.declare_subscriber(keys.key("clock", i), zenoh.handlers.FifoChannel(10000))
                  for i in (1, 2)}
        outs = {i: s.declare_subscriber(keys.key("mavlink/out", i),
                                        zenoh.handlers.FifoChannel(100000)) for i in (1, 2)}
        truths = {i: s.declare_subscriber(keys.key("truth", i),
                                          zenoh.handlers.FifoChannel(100000)) for i in (1, 2)}
        acks = {i: s.declare_publisher(keys.key("clock/ack", i)) for i in (1, 2)}
        cmd_in = s.declare_publisher(keys.key("mavlink/in", 2))
        gcs = Codec(255, 190)
        done = {1: -1, 2: -1}
        asked = False

        def drain():
            for i in (1, 2):
                while (m := outs[i].try_recv()) is not None:
                    got[f"{i}/out"].append(m.payload.to_bytes())
                    st = parse_tel_stamp(m.attachment.to_bytes() if m.attachment else None)
                    if st is not None:
                        stamped[i][st] = stamped[i].get(st, b"") + m.payload.to_bytes()
                while (m := truths[i].try_recv()) is not None:
                    got[f"{i}/truth"].append(m.payload.to_bytes())

        while p.poll() is None:
            drain()
            for i in (1, 2):
                m = clocks[i].try_recv()
                if m is None:
                    continue
                tick = parse_tick(m.payload.to_bytes())
                if tick.step <= done[i]:
                    # a republished tick already answered: the same telemetry on it
                    att = m.attachment.to_bytes() if m.attachment else b""
                    if tick.step in on_tick[i]:
                        assert att == on_tick[i][tick.step], (i, tick.step)
                    continue
                assert tick.telemetry
                on_tick[i][tick.step] = m.attachment.to_bytes() if m.attachment else b""
                if i == 2 and tick.step == 20 and not asked:
                    cmd_in.put(gcs.pack(mavlink.MAVLink_command_long_message(
                        2, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)))
                    asked = True
                acks[i].put(json.dumps({"step": tick.step, "client": "test"}))
                done[i] = tick.step
            time.sleep(0.0005)
        time.sleep(0.2)
        drain()
        s.close()
    finally:
        if p.poll() is None:
            p.kill()
        _out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err[-3000:]
    src = {}
    for i in (1, 2):
        parser = Parser()
        msgs = [m for b in got[f"{i}/out"] for m in parser.feed(b)]
        src[i] = {m.get_srcSystem() for m in msgs}
        got[f"{i}/types"] = [m.get_type() for m in msgs]
        got[f"{i}/on_tick"], got[f"{i}/stamped"] = on_tick[i], stamped[i]
    return got, src, done


@pytest.mark.slow
def test_fleet_lockstep_two_vehicles_own_sysids_same_bytes(tmp_path):
    from vtrack import config as scn

    scen = tmp_path / "pair.toml"
    scen.write_text(scn.dumps(_formation_table(2)))
    a, src, done = _fly_fleet_lockstep(scen)
    # every tick of both vehicles answered (pipelined, the default: the last tick, 149,
    # needs only the ack of 148, and the fleet may exit before this client reads it)
    assert done[1] >= 148 and done[2] >= 148
    assert src == {1: {1}, 2: {2}}  # each key space carries only its own vehicle
    assert "HEARTBEAT" in a["1/types"] and "HEARTBEAT" in a["2/types"]
    # the request went to vehicle 2 only, and vehicle 2 answered it
    assert "AUTOPILOT_VERSION" in a["2/types"] and "AUTOPILOT_VERSION" not in a["1/types"]
    assert "COMMAND_ACK" in a["2/types"]
    # each tick carries exactly the MAVLink stamped for it, as sitl vehicle's (the reply
    # to the request among them: a client may read its telemetry from the ticks alone)
    for i in (1, 2):
        # (this client may join after tick 0's first publication: its re-publication
        # carries the same bytes, and no mavlink/out sample is stamped 0 for it)
        ticks = a[f"{i}/on_tick"]
        assert len(ticks) >= 148 and all(ticks.values())
        ticks = {k: v for k, v in ticks.items() if k > 0}
        assert ticks == {k: v for k, v in a[f"{i}/stamped"].items() if k in ticks}
    from vtrack.wire.mav import Parser
    tick_msgs = [m.get_type() for b in a["2/on_tick"].values() for m in Parser().feed(b)]
    assert "AUTOPILOT_VERSION" in tick_msgs and "HEARTBEAT" in tick_msgs
    t1 = [json.loads(b) for b in a["1/truth"]]
    t2 = [json.loads(b) for b in a["2/truth"]]
    assert len(t1) == len(t2) >= 70 and t1[-1]["t"] == pytest.approx(1.5)
    assert t1[-1]["x_IL_I"] == t2[-1]["x_IL_I"]  # one leader
    b, _src, _done = _fly_fleet_lockstep(scen)
    assert a["1/truth"] == b["1/truth"] and a["2/truth"] == b["2/truth"]  # same bytes


@pytest.mark.slow
def test_sitl_run_flies_and_scores_a_two_follower_fleet(tmp_path):
    from vtrack import config as scn

    scen = tmp_path / "pair.toml"
    # followers 1 and 2 are 6 m apart: a min_separation_m of 7 m makes that an event
    scen.write_text(scn.dumps(_formation_table(2, min_separation_m=7.0, name="pair")))
    run = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", str(scen), "--duration",
                        "3", "--out", str(run), "--no-progress"], env=ENV,
                       capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    summ = json.loads((run / "summary.json").read_text())
    assert sorted(summ["vehicles"]) == ["1", "2"] and summ["clock"] == "lockstep"
    assert summ["sim_time_s"] == pytest.approx(3.0, abs=0.05)
    from vtrack.ladder.summary import validate
    rms = {}
    for s in ("1", "2"):
        v = summ["vehicles"][s]
        assert validate(v) == [], validate(v)
        assert v["sysid"] == int(s) and v["frames"]["processed"] > 60
        rms[s] = v["tracking"]["position_error_rms_m"]
        assert rms[s] is not None and rms[s] < 3.0, v["tracking"]
        # its own MAVLink, recorded by its own companion: only its own sysid
        from pymavlink import mavutil
        mlog = mavutil.mavlink_connection(str(run / f"vehicle-{s}" / "flight.tlog"))
        srcs = set()
        while (m := mlog.recv_match(type="HEARTBEAT")) is not None:
            if m.get_srcComponent() == 1:
                srcs.add(m.get_srcSystem())
        mlog.close()
        assert srcs == {int(s)}
    w = summ["fleet"]["worst"]
    assert w["position_error_rms_m"] == max(rms.values())
    # the one-follower keys hold the fleet's worst: sitl sweep and validate() read them
    assert validate(summ) == [] and summ["tracking"]["position_error_rms_m"] == max(rms.values())
    assert summ["frames"]["processed"] == sum(summ["vehicles"][s]["frames"]["processed"]
                                              for s in ("1", "2"))
    assert str(w["position_error_rms_sysid"]) == max(rms, key=rms.get)
    sep = summ["separation"]
    assert sep["closest_pair"] == [1, 2] and 5.0 < sep["closest_m"] < 7.0
    assert sep["events"] and "closer than 7 m" in sep["events"][0][1]
    assert (run / "report.png").stat().st_size > 10000
    assert "2 followers" in p.stdout


@pytest.mark.slow
def test_sitl_run_of_the_formation_in_pipelined_lockstep_repeats_exactly(tmp_path):
    """The formation (3 followers with vision, one world), twice from the same seed in
    pipelined lockstep (the default): every follower's ground truth the same, sample for
    sample, and the same figures (as test_sitl_run.py's one-follower test).  Each vehicle
    runs a period ahead of its companion and up to a period ahead of the others
    (--lockstep-lead 1): this catches a companion reading the next period's telemetry
    early (unstamped mavlink/out), a vehicle taking an ack at the wrong tick, or the
    ground station's commands landing while one vehicle is a tick behind.  It once split
    under load (one follower from the OFFBOARD switch at 1.22 s on): a companion that
    came up before its vehicle's first tick had the t = 0 telemetry, one that came up
    after did not; re-published ticks now carry it (docs/FLEET.md)."""
    from vtrack.logs.reader import load

    truths, summaries = [], []
    for k in (1, 2):
        run = tmp_path / f"run{k}"
        p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "formation",
                            "--duration", "2.5", "--seed", "2", "--out", str(run),
                            "--no-progress", "--no-report"], env=ENV, capture_output=True,
                           text=True, timeout=400)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
        assert json.loads((run / "fleet.json").read_text())["lockstep_pipeline"] is True
        per = {}
        for s in (1, 2, 3):
            truth = [o for _t, o in load(run / f"vehicle-{s}" / "flight.mcap",
                                         ["/truth"])["/truth"]]
            per[s] = [json.dumps(o, sort_keys=True) for o in truth if o["t"] <= 2.0]
        truths.append(per)
        summ = json.loads((run / "summary.json").read_text())
        summaries.append({s: v["tracking"] for s, v in summ["vehicles"].items()})
    for s in (1, 2, 3):
        assert len(truths[0][s]) > 90 and truths[0][s] == truths[1][s], s
    assert truths[0][2] != truths[0][3]  # three airframes, not one thrice
    assert summaries[0] == summaries[1]


@pytest.mark.slow
def test_each_vehicle_on_its_own_udp_ports_and_in_one_status_table():
    """PX4's multi-instance ports (instance i = sysid − 1 → 14550 + i and 14540 + i, as
    MAVProxy and MAVSDK expect) and ``gcs status --all`` / ``gcs --sysid N`` on a fleet.
    Sysids 201-202 keep the ports clear of other vehicles on this machine."""
    import signal

    from pymavlink import mavutil

    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "fleet", "--scenario",
                          "leader-follow", "--count", "2", "--first-sysid", "201", "--no-camera",
                          "--start", "air", "--clock", "realtime", "--duration", "120",
                          "--listen", ep], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        # all four ports listened to at once: a 1 Hz HEARTBEAT waited for once, not
        # once per port in turn
        links = {(sysid, base): mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + sysid - 1}")
                 for sysid in (201, 202) for base in (14550, 14540)}
        try:
            for (sysid, base), m in links.items():
                hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
                assert hb is not None and hb.get_srcSystem() == sysid, (sysid, base)
        finally:
            for m in links.values():
                m.close()
        gcs = [sys.executable, "-m", "vtrack.gcs.cli", "--connect", ep]
        r = subprocess.run(gcs + ["status", "--all", "--json"], env=ENV, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        rows = json.loads(r.stdout)
        assert [x["sysid"] for x in rows] == [201, 202]
        assert all(x["vehicle"]["armed"] and x["vehicle"]["sysid"] == x["sysid"] for x in rows)
        r = subprocess.run(gcs + ["status", "--all"], env=ENV, capture_output=True, text=True,
                           timeout=60)
        lines = r.stdout.splitlines()
        assert r.returncode == 0 and lines[0].startswith("sysid") and len(lines) == 4, r.stdout
        r = subprocess.run(gcs + ["--sysid", "202", "status", "--json"], env=ENV,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and json.loads(r.stdout)["vehicle"]["sysid"] == 202, r.stderr
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        _out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err[-2000:]


@pytest.mark.parametrize("argv, words", [
    (["--scenario", "leader-follow"], "no [[followers]]"),
    (["--count", "300"], "sysids are 1..255"),
    (["--scenario", "nonesuch"], "no scenario named"),
    (["--lockstep-period", "0"], "--lockstep-period 0"),
    (["--count", "2", "--rt-priority", "5", "--clock", "lockstep"], "goes with --clock realtime"),
    (["--count", "2", "--rt-priority", "100"], "must be 1..99"),
    (["--count", "2", "--render-threads", "-1"], "--render-threads -1"),
])
def test_sitl_fleet_bad_input_is_one_line_and_exit_2(argv, words, capsys):
    from vtrack.vehicle.fleet import main

    assert main(argv + ["--no-udp"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sitl fleet: ") and words in err[0], err


def test_a_vehicles_input_and_acks_wake_the_worlds_wait_and_are_served():
    """The world's one wait (_AckHub: every vehicle's ``clock/ack`` on one wildcard
    subscriber into a HandoffChannel) is woken by a vehicle's ``clock/ack`` and by its
    ``mavlink/in`` (so it need not poll every 1 ms), both delivered by zenoh's receiving
    thread; the input is then drained and applied, and the ack reaches its own vehicle's
    queue only (sorted by the sample's key)."""
    from pymavlink.dialects.v20 import common as mavlink

    from vtrack.config.fleet import follower_scenarios
    from vtrack.vehicle.fleet import FleetSim, _AckHub, _Port
    from vtrack.wire import keys
    from vtrack.wire.session import open_session

    fl = FleetSim(follower_scenarios(_formation_table(2)), start="air", camera=False)
    ep = f"tcp/127.0.0.1:{free_port()}"
    world = open_session([ep])
    client = open_session(connect=[ep])
    wake = _AckHub(world, keys.DEFAULT_FLEET, [s.sysid for s in fl.sims])
    try:
        ports = [_Port(world, sim, keys.DEFAULT_FLEET, [], wake) for sim in fl.sims]
        assert all(p.frames_due() == 0 for p in ports)
        ports[1].open_tick(0, time.perf_counter())
        pub_in = client.declare_publisher(keys.key("mavlink/in", 2))
        pub_ack = client.declare_publisher(keys.key("clock/ack", 2))
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        ping = mav.command_long_encode(2, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                       0, 0, 0, 0, 0, 0).pack(mav)
        for _ in range(200):  # until the client's route to the world is up (sim-free)
            pub_in.put(ping)
            if wake.wait(0.05):
                break
        assert wake.is_set(), "a mavlink/in sample did not wake the world's wait"
        wake.clear()
        assert ports[1].drain() >= 1 and ports[0].drain() == 0
        assert ports[1].stats["mavlink_in_zenoh"] >= 1
        assert any(b"\xfd" == r[:1] for r in fl.sims[1].replies())  # answered (COMMAND_ACK)
        pub_ack.put(json.dumps({"step": 0, "client": "companion"}))
        assert wake.wait(10.0), "an ack did not wake the world's wait"
        assert ports[0].acks.try_recv() is None  # vehicle 2's ack is not vehicle 1's
        assert ports[1].poll_acks(1, 30.0) is True  # tick 0 answered by its one client
        # a latched wake: set while nobody waits, the next wait returns at once
        wake.clear()
        wake.set()
        t0 = time.perf_counter()
        assert wake.wait(5.0) and time.perf_counter() - t0 < 1.0
        wake.clear()
        assert not wake.is_set()
    finally:
        wake.close()
        client.close()
        world.close()


def test_cameras_on_one_shared_render_thread_give_the_frames_of_a_thread_each():
    """``sitl fleet --render-threads 1``: the three followers' cameras on one render thread
    (a single-worker pool: each camera's frames in order, so its noise draws too) give the
    same JPEG bytes, frame for frame, as a render thread per vehicle (the default); and
    every finished render sets the world's wake event (_RenderPool), which the lockstep
    wait would otherwise poll for."""
    import threading

    from vtrack.config.fleet import follower_scenarios
    from vtrack.vehicle.fleet import FleetSim, _RenderPool

    got = {}
    for n_threads in (1, 3):
        fl = FleetSim(follower_scenarios(_formation_table(3)), start="air", camera=True,
                      camera_rate=50.0)
        wake = threading.Event()
        pools = [_RenderPool(wake, f"render{j}") for j in range(n_threads)]
        for i, sim in enumerate(fl.sims):
            sim.start_render_thread(hold=True, pool=pools[i % n_threads])
        for _ in range(60):  # 60 ms of simulated time: 3 frames a camera at 50 Hz
            for sim in fl.sims:
                sim.step()
        frames = {sim.sysid: sim.take_frames() for sim in fl.sims}
        assert wake.is_set(), "a finished render did not set the wake event"
        for sim in fl.sims:
            sim.stop_render_thread()
        for pool in pools:
            pool.shutdown()
        got[n_threads] = {s: [(f.meta.seq, f.jpeg) for f in fr] for s, fr in frames.items()}
    assert all(len(v) == 3 for v in got[1].values()), {s: len(v) for s, v in got[1].items()}
    assert [seq for seq, _ in got[1][1]] == [0, 1, 2]
    assert got[1] == got[3]
    assert got[1][1][0][1] != got[1][2][0][1]  # each camera its own view
