"""The companion's core in-process (no zenoh, no processes): modes, loss-hold/stop, every
command's reply, the typed records, the config's sources and the preemption rule ("the
pilot always wins").  A scripted PX4-like vehicle (:class:`Bench`) runs on sim time, in
4 ms steps, so nothing here depends on how fast the machine is."""

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from vtrack import config as scenario  # noqa: E402
from vtrack.companion.command_api import TABLE, serve  # noqa: E402
from vtrack.companion.config import CompanionConfig  # noqa: E402
from vtrack.companion.core import COMP_COMPANION, Companion, Engagement  # noqa: E402
from vtrack.companion.vision.result import VisionResult  # noqa: E402
from vtrack.wire.mav import PX4, Codec, Parser, mavlink  # noqa: E402
from vtrack.wire.records import (COMMANDS, CommandError, CompanionCommand,  # noqa: E402
                                 CompanionReply, CompanionState, Event, px4_mode_name)

LOITER = PX4.custom_mode(PX4.MAIN_AUTO, PX4.AUTO_LOITER)
LAND = PX4.custom_mode(PX4.MAIN_AUTO, PX4.AUTO_LAND)
RTL = PX4.custom_mode(PX4.MAIN_AUTO, PX4.AUTO_RTL)
POSCTL = PX4.custom_mode(PX4.MAIN_POSCTL)
OFFBOARD = PX4.custom_mode(PX4.MAIN_OFFBOARD)
DT = 0.004  # s of sim time per step (one ODOMETRY, one control period)


@pytest.fixture(scope="module")
def sc():
    return scenario.load("leader-follow")


def reference_upload(sc):
    """The scenario's own reference view F* as the file pair a user uploads:
    (PNG bytes, reference.load arguments)."""
    import tempfile

    import cv2

    from vtrack.companion.vision.reference import save_intrinsics
    from vtrack.vehicle.camera.reference import leader_reference_view

    img, K = leader_reference_view(sc)
    ok, png = cv2.imencode(".png", img)
    assert ok
    with tempfile.TemporaryDirectory() as d:
        save_intrinsics(f"{d}/ref.yaml", K.A, (K.width, K.height))
        intr = open(f"{d}/ref.yaml").read()
    return png.tobytes(), {"intrinsics": intr, "image_name": "ref.png",
                           "intrinsics_name": "ref.yaml"}


@pytest.fixture(scope="module")
def reference(sc):
    return reference_upload(sc)


def make(sc, reference=None, **cfg):
    c = Companion(sc, None, CompanionConfig.from_scenario(sc, **cfg))
    if reference is not None:
        blob, args = reference
        assert c.command("reference.load", args, blob).ok
    return c


class Bench:
    """A scripted PX4-like vehicle around the core: ODOMETRY every step, HEARTBEAT at 1 Hz,
    OFFBOARD granted (COMMAND_ACK to the companion, then the mode) when ``grant``; vision
    results at ~30 Hz while ``vision``.  ``mode`` is what the pilot last chose."""

    def __init__(self, comp, grant=True, mode=LOITER):
        self.c, self.grant, self.mode, self.vision = comp, grant, mode, True
        self.codec, self.parser = Codec(1, 1), Parser()
        self.k = 0
        self.replies: list = []
        self.log: list = []  # (t, message from the companion)
        self.modes: list = []  # (t, mode) each time the vehicle's mode changed

    @property
    def t(self):
        return self.k * DT

    def set_mode(self, mode):
        self.mode = mode
        self.modes.append((self.t, mode))

    def pilot(self, mode, command=None):
        """The pilot changes mode: by a ground-station ``command`` (the vehicle acks it
        to the ground station, 255/190), or, with None, by an RC switch (no ack)."""
        self.set_mode(mode)
        if command is not None:
            self.replies.append(self.codec.pack(mavlink.MAVLink_command_ack_message(
                command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190)))

    def heartbeat(self):
        return self.codec.pack(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, self.mode, 4, 3))

    def telemetry(self, with_heartbeat):
        t = self.t
        pk = self.replies + [self.codec.pack(mavlink.MAVLink_odometry_message(
            int(round(t * 1e6)), 1, 1, 0, 0, -5, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
            [float("nan")] * 21, [float("nan")] * 21))]
        self.replies = []
        if with_heartbeat:
            pk.append(self.heartbeat())
        return b"".join(pk)

    def step(self, deliver=True, control=True):
        """One physics step: telemetry to the companion (unless ``deliver`` is False, as
        when it is stopped), its control period (unless ``control`` is False)."""
        t = self.t
        data = self.telemetry(self.k % 250 == 0)
        self.k += 1
        if not deliver:
            return data
        self.c.feed_mavlink(data)
        if self.vision and (self.k - 1) % 8 == 0:
            self.c.on_vision(VisionResult(True, t_exposure_s=t, R_bar=np.eye(3),
                                          xbar_h=np.array([0.0, 0.0, 1.0]), features_used=8,
                                          reproj_rms_px=0.1, path="detect"))
        if control:
            self.take(self.c.tick({"step": self.k - 1, "t_ns": int(round(t * 1e9))}))
        return data

    def take(self, packets):
        for m in self.parser.feed(b"".join(packets)):
            self.log.append((self.t, m))
            if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE:
                want = PX4.custom_mode(int(m.param2), int(m.param3)
                                       if int(m.param2) == PX4.MAIN_AUTO else 0)
                ok = want != OFFBOARD or self.grant
                if ok:
                    self.set_mode(want)
                self.replies.append(self.codec.pack(mavlink.MAVLink_command_ack_message(
                    m.command, mavlink.MAV_RESULT_ACCEPTED if ok else
                    mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, 1, COMP_COMPANION)))

    def run(self, seconds, **kw):
        for _ in range(int(round(seconds / DT))):
            self.step(**kw)

    def offboard_requests(self, after=-1.0):
        return [t for t, m in self.log if m.get_type() == "COMMAND_LONG" and
                m.command == mavlink.MAV_CMD_DO_SET_MODE and int(m.param2) == PX4.MAIN_OFFBOARD
                and t > after]

    def setpoints(self, after=-1.0):
        return [t for t, m in self.log if m.get_type() == "SET_ATTITUDE_TARGET" and t > after]

    def texts(self):
        return [m.text for _t, m in self.log if m.get_type() == "STATUSTEXT"]


def following(sc, reference, **cfg):
    c = make(sc, reference, **cfg)
    b = Bench(c)
    assert c.command("follow").ok
    b.run(3.0)
    assert c.mode == "following" and b.mode == OFFBOARD
    assert len(b.offboard_requests()) == 1
    return c, b


# --------------------------------------------------------------------------- modes


def test_idle_until_follow_then_engaging_then_following(sc, reference):
    c = make(sc, reference)
    b = Bench(c)
    b.run(0.5)
    assert c.mode == "idle" and not b.setpoints()
    # the first control period asks for telemetry at the scenario's [run] rate
    iv = [m for _t, m in b.log if m.get_type() == "COMMAND_LONG" and
          m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [m.param2 for m in iv] == [1e6 / sc.run.telemetry_rate_hz] * 2
    assert c.command("follow").ok
    b.run(0.5)
    assert c.mode == "engaging" and c.streaming and b.setpoints() and not b.offboard_requests()
    b.run(1.0)  # offboard_after_s = 1.2 s of streaming
    req = b.offboard_requests()
    assert len(req) == 1 and req[0] == pytest.approx(0.5 + 1.2, abs=2 * DT)
    b.run(0.2)
    assert c.mode == "following" and c.state().mode == "following"
    assert c.command("follow").reason == "already following"


def test_loss_hold_then_stop_hands_over_to_the_failsafe(sc, reference):
    c, b = following(sc, reference)
    b.vision = False
    t_lost = b.t
    b.run(1.2)
    assert c.mode == "holding" and c.streaming
    assert any(e[1] == Event.HOLDING.value for e in c.events)
    b.run(2.0)
    assert c.mode == "stopped" and not c.streaming
    t_stop = next(t for t, e in c.events if e == Event.STOPPED_STREAMING.value)
    assert t_stop - t_lost == pytest.approx(3.0, abs=0.05)
    assert "Vision lost: stopping setpoints" in b.texts()
    n = len(b.setpoints())
    b.set_mode(LOITER)  # the vehicle's offboard-loss failsafe
    b.vision = True
    b.run(3.0)
    assert len(b.setpoints()) == n and not b.offboard_requests(after=t_lost)
    assert c.mode == "stopped"


def test_follow_without_vision_stops_after_loss_stop(sc, reference):
    c = make(sc, reference)
    b = Bench(c)
    b.vision = False
    c.command("follow")
    b.run(2.0)
    # the hold setpoint is streamed and OFFBOARD granted, but the law never runs
    assert c.mode == "waiting" and b.mode == OFFBOARD
    b.run(1.2)
    assert c.mode == "stopped" and not c.streaming


# --------------------------------------------------------------------------- preemption


GCS = {LOITER: mavlink.MAV_CMD_DO_SET_MODE, LAND: mavlink.MAV_CMD_NAV_LAND,
       RTL: mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, POSCTL: mavlink.MAV_CMD_DO_SET_MODE}


@pytest.mark.parametrize("by", ["gcs", "rc"])
@pytest.mark.parametrize("mode", [LOITER, LAND, RTL, POSCTL],
                         ids=["hold", "land", "rtl", "posctl"])
def test_the_pilot_always_wins(sc, reference, mode, by):
    """gcs hold / gcs land / RTL / any non-OFFBOARD mode, by a ground-station command (the
    vehicle's COMMAND_ACK to it: seen within a step) or an RC switch (seen in the next
    1 Hz HEARTBEAT): the companion stops streaming, says why, never asks for OFFBOARD."""
    c, b = following(sc, reference)
    b.pilot(mode, GCS[mode] if by == "gcs" else None)
    t_pilot = b.t
    b.run(4.0)
    assert not b.offboard_requests(after=t_pilot)
    assert b.mode == mode and [m for _t, m in b.modes][-1] == mode
    assert c.mode == "preempted" and not c.streaming
    t_seen = next(t for t, e in c.events if Event.of(e) is Event.PREEMPTED)
    if by == "gcs":
        assert c.preempted.endswith(" by 255/190") and t_seen - t_pilot <= 2 * DT
    else:
        assert c.preempted == f"vehicle left OFFBOARD for {px4_mode_name(mode)}"
        assert t_seen - t_pilot <= 1.0 + 2 * DT
    assert c.state().preempted == c.preempted and c.state().mode == "preempted"
    assert f"Preempted: {c.preempted}"[:50] in b.texts()
    assert not b.setpoints(after=t_seen + DT)
    # stop: nothing to stop; a new follow engages again
    assert c.command("stop").reason == "not following"
    assert c.command("follow").ok and c.preempted is None
    b.run(2.0)
    assert len(b.offboard_requests(after=t_pilot)) == 1 and c.mode == "following"


def test_a_stopped_and_resumed_companion_does_not_reengage(sc, reference):
    """SIGSTOP for 3 s: the vehicle's failsafe holds after COM_OF_LOSS_T; on SIGCONT the
    companion reads the queued telemetry (heartbeats in AUTO.LOITER) and gives up."""
    c, b = following(sc, reference, loss_stop_s=10.0)  # so vision loss does not stop it first
    queued = []
    t_stop = b.t
    for _ in range(int(3.0 / DT)):
        if b.mode == OFFBOARD and b.t - t_stop > 1.0:
            b.set_mode(LOITER)  # failsafe: offboard lost
        queued.append(b.step(deliver=False))
    for data in queued:  # SIGCONT: the backlog first, then control periods again
        c.feed_mavlink(data)
    b.run(5.0)
    assert not b.offboard_requests(after=t_stop)
    assert c.mode == "preempted" and "AUTO.LOITER" in c.preempted
    assert not b.setpoints(after=b.t - 4.0)


def test_resumed_with_the_backlog_lost_preempts_at_the_next_heartbeat(sc, reference):
    """As above, but the vehicle's samples during the stop were dropped: the companion
    streams (to a vehicle that ignores them) until the next heartbeat, never asking."""
    c, b = following(sc, reference, loss_stop_s=10.0)
    t_stop = b.t
    for _ in range(int(3.0 / DT)):
        if b.mode == OFFBOARD and b.t - t_stop > 1.0:
            b.set_mode(LOITER)
        b.step(deliver=False)
    b.run(3.0)
    assert not b.offboard_requests(after=t_stop)
    assert c.mode == "preempted"


def test_a_mode_change_while_engaging_preempts(sc, reference):
    c = make(sc, reference)
    b = Bench(c)
    b.run(0.1)
    c.command("follow")
    b.run(1.0)  # engaging: streaming, OFFBOARD not asked yet
    assert c.mode == "engaging"
    b.pilot(LAND, mavlink.MAV_CMD_NAV_LAND)
    b.run(3.0)
    assert not b.offboard_requests() and c.mode == "preempted"
    assert c.preempted == "land by 255/190"


def test_an_rc_mode_change_while_engaging_preempts(sc, reference):
    c = make(sc, reference, offboard_after_s=3.0)
    b = Bench(c)
    b.run(0.1)
    c.command("follow")
    b.run(1.0)  # the 1 Hz heartbeat has shown AUTO.LOITER since
    b.pilot(POSCTL)
    b.run(3.0)
    assert not b.offboard_requests() and c.mode == "preempted"
    assert c.preempted == "mode changed to POSCTL while engaging"


def test_offboard_never_granted_gives_up_after_its_bound(sc, reference):
    c = make(sc, reference, offboard_timeout_s=3.0)
    b = Bench(c, grant=False)
    c.command("follow")
    b.run(10.0)
    req = b.offboard_requests()
    assert len(req) == 3 and req[-1] - req[0] <= 3.0  # once a second, then no more
    assert c.mode == "preempted" and c.preempted == "OFFBOARD not granted within 3 s"
    assert not b.setpoints(after=req[0] + 3.0 + 2 * DT)


def test_engagement_is_pure(sc):
    e = Engagement(CompanionConfig.from_scenario(sc))
    e.on_heartbeat(0.0, LOITER)
    assert not e.should_request(1.0, 0.0) and e.should_request(1.2, 0.0)
    e.on_ack(1.21)
    assert e.in_offboard and not e.should_request(3.0, 0.0)
    e.on_heartbeat(2.0, OFFBOARD)
    e.on_heartbeat(3.0, LOITER)
    assert not e.in_offboard and "AUTO.LOITER" in e.preempted
    e.on_heartbeat(4.0, OFFBOARD)  # someone else's OFFBOARD does not make it ours again
    assert not e.in_offboard and not e.should_request(5.0, 0.0)


def test_an_ack_for_someone_elses_mode_command_is_no_grant_but_a_takeover(sc, reference):
    c = make(sc, reference)
    b = Bench(c, grant=False)
    c.command("follow")
    b.run(0.5)
    # the ground station's own DO_SET_MODE accepted (its ack is addressed to it)
    c.feed_mavlink(b.codec.pack(mavlink.MAVLink_command_ack_message(
        mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 0, 255, 190)))
    b.run(2.0)
    assert c.mode == "preempted" and not b.offboard_requests()


# --------------------------------------------------------------------------- commands


def test_every_command_has_a_handler_and_a_reply(sc, reference, tmp_path):
    assert set(TABLE) == set(COMMANDS)
    c = make(sc)
    r = c.command("state")
    assert r.ok and CompanionState.from_dict(r["state"]).mode == "idle"
    assert "no reference image loaded" in c.command("follow").reason
    assert "no desired image sequence" in c.command("track").reason
    assert c.command("stop").to_dict() == {"ok": True, "reason": "not following"}
    assert c.command("reference.load", reference[1]).reason == "no image uploaded"
    bad = c.command("reference.load", reference[1], b"\x89PNG\r\n\x1a\n" + b"\0" * 100)
    assert not bad.ok and bad.reason.startswith("reference rejected")
    assert "no intrinsics uploaded" in c.command("reference.load", {}, reference[0]).reason
    assert c.command("reference.capture").reason == "no camera frame received yet"
    r = c.command("sequence.load", {"path": str(tmp_path)})
    assert not r.ok and r.reason.startswith("sequence rejected")
    assert c.command("record.stop").reason == "not recording"
    r = c.command("record.start", {"dir": str(tmp_path / "log")})
    assert r.ok and r["dir"] == str(tmp_path / "log")
    assert c.command("record.start").reason.startswith("already recording")
    r = c.command("reference.load", reference[1], reference[0])
    assert r.ok and r["d_star_m"] == pytest.approx(10.0, abs=0.01) and r["features"] == 8
    assert c.command("follow").ok
    assert "no desired image sequence" in c.command("track").reason
    r = c.command("stop")
    assert r.ok and c.mode == "idle" and c.outbox  # asks the vehicle to hold
    r = c.command("record.stop")
    assert r.ok and r["messages"]["/companion/command"] >= 1
    from vtrack.logs.reader import metadata
    meta = metadata(tmp_path / "log" / "flight.mcap")
    assert CompanionConfig.from_record(sc, meta) == c.cfg
    assert c.counts["commands"] == 17


@pytest.mark.parametrize("payload,words", [
    (b"not json", "not JSON"),
    (b"[1, 2]", "expected a JSON object"),
    (b'{"cmd": 3}', "'cmd' must be a command name"),
    (b'{"cmd": "fly"}', "unknown command 'fly'"),
    (b'{"cmd": "follow", "args": [1]}', "'args' must be an object"),
    (b'{"cmd": "follow", "args": {"x": 1}}', "unknown argument 'x'"),
    (b'{"cmd": "sequence.load", "args": {"path": 5}}', "'path' must be a string"),
    (b'{"cmd": "record.start", "args": {"epoch_unix": "now"}}', "'epoch_unix' must be a number"),
    (b'{"cmd": "follow", "extra": 1}', "unknown field"),
    (None, "'cmd' must be a command name"),
    (b"[" * 100000, "not JSON"),  # deeper than the JSON parser's stack (bench/zenoh_fuzz.py)
])
def test_malformed_commands_get_a_clear_refusal(sc, payload, words):
    c = make(sc)
    rep = json.loads(serve(c, payload, None))
    assert rep["ok"] is False and words in rep["reason"], rep
    assert c.mode == "idle"


def test_a_handler_that_raises_is_a_refusal(sc, monkeypatch):
    c = make(sc)
    monkeypatch.setitem(TABLE, "state", lambda c, cmd: 1 / 0)
    r = c.command("state")
    assert not r.ok and r.reason == "state: ZeroDivisionError: division by zero"


# --------------------------------------------------------------------------- records


def test_records_round_trip():
    cmd = CompanionCommand.from_payload(b'{"cmd": "sequence.load", "args": {"path": "x"}}')
    assert cmd == CompanionCommand("sequence.load", {"path": "x"})
    assert CompanionCommand.from_payload(cmd.payload().encode()) == cmd
    with pytest.raises(CommandError):
        CompanionCommand("record.start", {"epoch_unix": float("nan")})
    r = CompanionReply.accept(d_star_m=10.0)
    assert CompanionReply.from_json(r.to_json()) == r and r["d_star_m"] == 10.0
    with pytest.raises(CommandError):
        CompanionReply.from_json(b'{"reason": "no ok"}')
    st = CompanionState(1.0, "following", True, xbar_h=[0, 0, 1], e_theta=[0, 0, 0])
    assert CompanionState.from_dict(json.loads(json.dumps(st.to_dict()))) == st
    assert "xbar_h" not in CompanionState(0.0, "idle", False).to_dict()
    assert Event.of("tracking: sequence time starts") is Event.TRACKING_STARTS
    assert Event.of("preempted: vehicle left OFFBOARD for AUTO.LAND") is Event.PREEMPTED
    assert Event.of("something else") is None
    assert px4_mode_name(RTL) == "AUTO.RTL" and px4_mode_name(OFFBOARD) == "OFFBOARD"


# --------------------------------------------------------------------------- config


def test_config_scenario_then_flags(sc, tmp_path):
    from vtrack.companion.process import build_parser

    cfg = CompanionConfig.from_args(sc, build_parser().parse_args([]))
    assert cfg.control_rate_hz == sc.run.control_rate_hz == 250.0
    assert cfg.telemetry_rate_hz == sc.run.telemetry_rate_hz == 250.0
    c = sc.companion  # leader-follow.toml's [companion] table
    assert (cfg.estimator_gain, cfg.estimator_drift_gain, cfg.estimator_spread_frames) == \
        (c.estimator_gain, c.estimator_drift_gain, c.estimator_spread_frames) == (0.04, 0.005, 2)
    assert (cfg.vision_latency_s, cfg.offboard_after_s, cfg.loss_hold_s,
            cfg.loss_stop_s, cfg.offboard_timeout_s) == (0.02, 1.2, 1.0, 3.0, 5.0)
    cfg = CompanionConfig.from_args(sc, build_parser().parse_args(
        ["--control-rate", "100", "--loss-hold", "2", "--estimator-gain", "0.3", "--sysid", "2"]))
    assert (cfg.control_rate_hz, cfg.loss_hold_s, cfg.estimator_gain, cfg.sysid) == \
        (100.0, 2.0, 0.3, 2)
    with pytest.raises(AttributeError):
        cfg.loss_hold_s = 3.0  # frozen
    table, _ = scenario.load_table("leader-follow")
    table["companion"] = {"loss_hold_s": 0.5, "estimator_gain": 0.2}
    sc2 = scenario.parse(table)
    cfg = CompanionConfig.from_scenario(sc2)
    assert cfg.loss_hold_s == 0.5 and cfg.estimator_gain == 0.2
    # an older log's flags
    old = {"companion_args": json.dumps({"estimator_gain": 0.12, "vision_latency": 0.05,
                                         "telemetry_rate": 250.0, "sysid": 1, "follow": True})}
    cfg = CompanionConfig.from_record(sc, old)
    assert cfg.vision_latency_s == 0.05 and cfg.telemetry_rate_hz == 250.0


@pytest.mark.parametrize("table,key", [
    ({"estimator_gain": 0.0}, "companion.estimator_gain"),
    ({"loss_hold_s": 2.0, "loss_stop_s": 1.0}, "companion.loss_stop_s"),
    ({"offboard_after": 1.0}, "companion.offboard_after"),
])
def test_companion_scenario_keys_are_validated(table, key):
    t, _ = scenario.load_table("leader-follow")
    t["companion"] = table
    with pytest.raises(scenario.ScenarioError) as e:
        scenario.parse(t)
    assert e.value.key == key


def test_docs_list_every_command():
    """docs/MAVLINK.md's command table names exactly the commands the table serves."""
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "MAVLINK.md").read_text()
    section = doc.split("## The companion's command API", 1)[1]
    listed = re.findall(r"^\| `([a-z.]+)` \|", section, re.M)
    assert sorted(listed) == sorted(COMMANDS)
    for e in ("idle", "waiting", "engaging", "following", "holding", "stopped", "preempted"):
        assert f"`{e}`" in section


def test_frame_metadata_nested_too_deeply_or_not_an_object_is_a_value_error():
    """bench/zenoh_fuzz.py: a camera sample whose attachment was "[[[[..." killed the
    companion with a RecursionError (take_frames counts ValueError as a bad frame)."""
    from vtrack.wire.frame_meta import FrameMeta

    for bad in (b"[" * 100000, b"[]", b"null", b'"x"'):
        with pytest.raises(ValueError):
            FrameMeta.from_json(bad)


def test_frames_started_on_arrival_go_to_the_current_vision_in_arrival_order():
    """process._Inbox (vision started as a frame arrives, issue 12): frames taken ahead of
    their tick are started on the vision of the moment; after a new reference (a new
    vision object) every frame still queued is started again on it, oldest first, so the
    new vision's tracking state sees the frames in the order they came, as when each is
    fed at its tick; bad samples hold their place in the count and start nothing."""
    from vtrack.companion.process import _Inbox

    class Links:
        taken = 0

        def __init__(self):
            self.arrived = []

        def take_frames(self, limit=None, placeholders=False):
            assert placeholders
            n = len(self.arrived) if limit is None else min(len(self.arrived),
                                                            limit - self.taken)
            got, self.arrived = self.arrived[:n], self.arrived[n:]
            self.taken += n
            return got

    class Comp:
        vision = None

        def __init__(self):
            self.calls = []

        def start_vision(self, data, meta):
            self.calls.append((self.vision, data))
            return self.vision, f"{self.vision}:{data}"

    links, comp = Links(), Comp()
    inbox = _Inbox(comp, links)
    f = lambda k: (f"f{k}", None, b"")  # noqa: E731  (data, meta, meta_json)
    links.arrived = [f(0)]
    assert inbox.take() == 1 and comp.calls == []  # no vision yet: nothing started
    comp.vision = "V1"
    links.arrived = [f(1), None, f(2)]
    assert inbox.take() == 3
    assert comp.calls == [("V1", "f0"), ("V1", "f1"), ("V1", "f2")]
    assert [d for d, *_ in inbox.pop(1)] == ["f0"]  # counted by a tick: V1's result
    comp.vision = "V2"  # a reference loaded: f1, f2 again on V2, before the newcomer f3
    links.arrived = [f(3)]
    inbox.take(limit=10)
    assert comp.calls[3:] == [("V2", "f1"), ("V2", "f2"), ("V2", "f3")]
    out = inbox.pop(4)  # f1, the bad sample, f2, f3: three frames
    assert [(d, st) for d, _m, _j, st in out] == [
        ("f1", ("V2", "V2:f1")), ("f2", ("V2", "V2:f2")), ("f3", ("V2", "V2:f3"))]
    assert len(inbox.q) == 0 and links.taken == 5
