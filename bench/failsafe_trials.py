"""Fault trials with real processes (issue 13's figures): the companion killed, stopped or
overruled by the pilot mid-follow; the vehicle killed mid-flight; ``sitl run`` killed.

    python bench/failsafe_trials.py                    # 3 trials of each kind (short)
    python bench/failsafe_trials.py --trials 20        # the issue's figure
    python bench/failsafe_trials.py --kinds comp-kill,hold --trials 5

Kinds, each trial with fresh processes:

* ``comp-kill``, ``comp-stop3``, ``comp-stop8``, ``hold``, ``land``: a real-time
  ``sitl vehicle --start air --paused`` (its clock started once the companion answers,
  as ``sitl run`` does) and ``sitl companion --follow`` (``--control-rate 100
  --telemetry-rate 250``, as tests/test_companion_preemption.py); once the companion has
  been "following" for ``--settle`` s, it is SIGKILLed, SIGSTOPped for 3 or 8 s (then
  SIGCONT), or this script, as the pilot (sysid 255, compid 190), sends DO_SET_MODE
  AUTO.LOITER (``hold``) or NAV_LAND (``land``).  Then ``--watch`` s are watched.
  Figures, from what this script sees on the vehicle's zenoh keys (a subscriber on
  ``mavlink/in`` and ``mavlink/out``, arrival stamped with ``time.monotonic()`` in
  zenoh's callback):

  - *hold delay* (kill/stop): from the last companion setpoint seen on ``mavlink/in``
    to the vehicle's "Failsafe: offboard lost" STATUSTEXT seen on ``mavlink/out``, wall
    seconds, and the same in the vehicle's sim time (the vehicle's own mode event says
    how long after its last setpoint it held; for a vehicle without that, the failsafe's
    sim time less the ODOMETRY ``time_usec`` seen here with the last setpoint, which a
    loaded machine delays); target ≤ COM_OF_LOSS_T + 20 ms
    (COM_OF_LOSS_T is 1 s), judged in sim time, the clock the vehicle's failsafe runs
    on: a real-time vehicle on a loaded machine lags the wall clock and catches up, which
    the wall figure shows as well;
  - *command → ACK* (hold/land): from sending the command to its ACCEPTED COMMAND_ACK;
  - *re-engaged*: after the event, a companion request for OFFBOARD (COMMAND_LONG
    DO_SET_MODE to OFFBOARD on ``mavlink/in``), a vehicle HEARTBEAT in OFFBOARD, or a
    "mode OFFBOARD" in the vehicle's own exit summary (``--stats-out``, sim time: the
    authority, since after a long SIGSTOP the companion's samples may no longer reach
    this script's session); target never, without a new command (none is sent).
  - *preempted after*: from the SIGCONT (or the command) to the companion's first
    ``companion/state`` in mode "preempted" seen here.

* ``veh-kill``: a real-time vehicle and a recording companion (``--record``,
  ``--vehicle-timeout 3``); once following for ``--settle`` s the vehicle is SIGKILLed.
  Figures: wall seconds from the kill to the companion's "vehicle lost" line on stderr
  (out of "following": it stops streaming then) and to its exit; its exit status (3
  expected); the log read back with ``vtrack.logs.reader`` (messages, complete or
  recovered, the last ``/companion/state`` mode, "stopped" expected).  Target: out of
  following within the stated bound, which this script takes as --vehicle-timeout
  (3 s of silence) + 0.5 s (the companion's loop and the ~0.25 s spacing of a waiting
  vehicle's samples), log readable.

* ``run-kill``: ``sitl run leader-follow --duration 600``; once its flight.mcap exists
  and it has flown ``--settle`` s more, the launcher is SIGKILLed; figure: wall seconds
  until both children are gone (PDEATHSIG + watchdog); target ≤ 5 s.

Prints one line per trial and a table per kind (median / max, passes); the command and
the machine's load average are printed first.  Timings are wall time on a shared 2-core
machine: read them with the load it was under.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
import _common  # noqa: F401,E402  (puts the repository on sys.path)

os.environ.setdefault("MAVLINK20", "1")

from vehicle_helpers import ROOT, VehicleProcess, children_of, proc_gone  # noqa: E402

COMPANION_KINDS = ("comp-kill", "comp-stop3", "comp-stop8", "hold", "land")
KINDS = COMPANION_KINDS + ("veh-kill", "run-kill")
LOSS_T, TOL = 1.0, 0.020           # COM_OF_LOSS_T (default) and the tolerance (s)
VEHICLE_TIMEOUT, SLACK = 3.0, 0.5  # the companion's silence bound and this script's slack
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _reference(tmp: Path):
    import cv2

    from vtrack import config as scenario
    from vtrack.companion.vision.reference import save_intrinsics
    from vtrack.vehicle.camera.reference import leader_reference_view

    if not (tmp / "ref.png").is_file():
        img, K = leader_reference_view(scenario.load("leader-follow"))
        cv2.imwrite(str(tmp / "ref.png"), img)
        save_intrinsics(tmp / "ref.yaml", K.A, (K.width, K.height))


# the vehicle starts paused, its clock started by Tap.play_when_up (the wall bound on its
# wait for that: the companion's start-up under load)
PAUSED = ("--paused", "--lockstep-timeout", "120")


def _companion(tmp: Path, endpoint: str, *extra) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "vtrack.cli", "companion", "--reference", str(tmp / "ref.png"),
         "--intrinsics", str(tmp / "ref.yaml"), "--follow", "--connect", endpoint,
         "--control-rate", "100", "--telemetry-rate", "250", "--data-dir", str(tmp), *extra],
        env=ENV, stderr=subprocess.PIPE, text=True)


class Tap:
    """Everything on the vehicle's mavlink/in, mavlink/out and companion/state, stamped
    on arrival (zenoh callback thread), decoded with pymavlink."""

    def __init__(self, endpoint: str):
        from vtrack.wire import keys
        from vtrack.wire.mav import Parser
        from vtrack.wire.session import open_session

        from vtrack.wire.mav import mavlink, packet_header, split_packets

        self.s = open_session(connect=[endpoint])
        self.lock = threading.Lock()
        self.inb, self.out, self.states = [], [], []
        self._pin, self._pout = Parser(), Parser()
        # only what the figures read is parsed (all of mavlink/out at 250 Hz, parsed by
        # pymavlink and kept for a trial, cost this script half a core, and a GB in a
        # trial that hung 25 min: session 7)
        want = {"in": {mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
                       mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                       mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_SET_MODE},
                "out": {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_STATUSTEXT,
                        mavlink.MAVLINK_MSG_ID_COMMAND_ACK, mavlink.MAVLINK_MSG_ID_ODOMETRY}}

        def wanted(kind, data):
            return b"".join(p for p in split_packets(data) if packet_header(p)[0] in want[kind])

        def on(kind):
            def cb(smp):
                now = time.monotonic()
                data = smp.payload.to_bytes()
                with self.lock:
                    if kind == "state":
                        try:
                            self.states.append((now, json.loads(data)))
                        except ValueError:
                            pass
                    elif kind == "in":
                        self.inb += [(now, m) for m in self._pin.feed(wanted(kind, data))]
                    else:
                        self.out += [(now, m) for m in self._pout.feed(wanted(kind, data))]
            return cb

        self.subs = [self.s.declare_subscriber(keys.key("mavlink/in", 1), on("in")),
                     self.s.declare_subscriber(keys.key("mavlink/out", 1), on("out")),
                     self.s.declare_subscriber(keys.key("companion/state", 1), on("state"))]
        self.pub = self.s.declare_publisher(keys.key("mavlink/in", 1))

    def play_when_up(self, timeout: float, proc=None):
        """Start the paused vehicle's clock once the companion answers a ``state`` query
        (as ``sitl run`` does in real time): a companion slow to come up on a loaded
        machine would otherwise meet a leader already out of view and give up."""
        from vtrack.wire import keys
        from vtrack.wire.records import CompanionCommand

        req = CompanionCommand("state", {}, None, None).payload()

        def up():
            return any(r.ok is not None for r in self.s.get(
                keys.key("companion/command", 1), payload=req, timeout=1.0))

        _wait(up, timeout, "the companion never came up", proc)
        self.s.put(keys.key("clock/ack", 1), json.dumps({"step": 0, "client": "gcs"}))

    def mode(self) -> str | None:
        with self.lock:
            return self.states[-1][1].get("mode") if self.states else None

    def following(self) -> bool:
        """The companion says "following", or the vehicle's HEARTBEAT is in OFFBOARD (the
        companion's own samples may reach this session late or not at all)."""
        from vtrack.wire.mav import PX4

        with self.lock:
            if self.states and self.states[-1][1].get("mode") == "following":
                return True
            hb = next((m for _t, m in reversed(self.out) if m.get_type() == "HEARTBEAT"
                       and m.get_srcComponent() == 1), None)
        return hb is not None and PX4.decode(hb.custom_mode)[0] == PX4.MAIN_OFFBOARD

    def snapshot(self):
        with self.lock:
            return list(self.inb), list(self.out), list(self.states)

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.s.close()


def _wait(cond, timeout, what, proc=None):
    """Until ``cond()``; TimeoutError after ``timeout`` s, or as soon as ``proc`` exits."""
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise TimeoutError(f"{what}: it exited with {proc.returncode}: "
                               f"{(proc.stderr.read() or '')[-300:]!r}")
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(0.01)


def _sim_at(out, t_wall):
    """The vehicle's sim time as last seen (ODOMETRY time_usec) at wall time ``t_wall``."""
    t_sim = None
    for t, m in out:
        if t > t_wall:
            break
        if m.get_type() == "ODOMETRY":
            t_sim = m.time_usec * 1e-6
    return t_sim


def _is_offboard_request(m) -> bool:
    from vtrack.wire.mav import PX4, mavlink

    return (m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE
            and int(m.param2) == PX4.MAIN_OFFBOARD) or \
        (m.get_type() == "SET_MODE" and PX4.decode(m.custom_mode)[0] == PX4.MAIN_OFFBOARD)


def companion_trial(kind: str, tmp: Path, a) -> dict:
    from vtrack.wire.mav import PX4, Codec, mavlink
    from vtrack.wire.records import px4_mode_name

    _reference(tmp)
    r = {"kind": kind}
    with VehicleProcess("--clock", "realtime", "--start", "air", "--no-udp", *PAUSED,
                        stats=tmp / "veh.json") as vp:
        tap = Tap(vp.endpoint)
        comp = _companion(tmp, vp.endpoint, "--loss-stop", "20")
        try:
            tap.play_when_up(a.timeout, comp)
            _wait(tap.following, a.timeout, "the companion never followed",
                  comp)
            time.sleep(a.settle)
            assert comp.poll() is None and vp.proc.poll() is None
            t_ev = time.monotonic()
            if kind == "comp-kill":
                comp.kill()
            elif kind.startswith("comp-stop"):
                comp.send_signal(signal.SIGSTOP)
            else:
                msg = (mavlink.MAVLink_command_long_message(
                    1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4.MAIN_AUTO, PX4.AUTO_LOITER,
                    0, 0, 0, 0) if kind == "hold" else
                    mavlink.MAVLink_command_long_message(
                        1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, *[float("nan")] * 4))
                tap.pub.put(Codec(255, 190).pack(msg))
            t_watch = t_ev
            if kind.startswith("comp-stop"):
                time.sleep(float(kind[len("comp-stop"):]))
                comp.send_signal(signal.SIGCONT)
                t_watch = time.monotonic()
            time.sleep(a.watch)
            inb, out, states = tap.snapshot()
        finally:
            exited = comp.poll()
            if exited is None:
                comp.send_signal(signal.SIGCONT)
                comp.send_signal(signal.SIGINT)
            try:
                _o, err = comp.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                comp.kill()
                _o, err = comp.communicate()
            tap.close()
    (tmp / "companion.log").write_text(err or "")
    (tmp / "vehicle.log").write_text(getattr(vp, "stderr", None) or "")
    r["companion_exit"] = "running" if exited is None else exited
    r["companion_said"] = next((line[len("sitl companion: "):] for line in
                                reversed((err or "").splitlines())
                                if line.startswith("sitl companion: ") and "{" not in line), "")
    sp_types = ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")
    sps = [t for t, m in inb if m.get_type() in sp_types and m.get_srcComponent() != 190
           and t <= t_ev + 0.5]
    if kind in ("hold", "land"):
        ack = next((t for t, m in out if t >= t_ev and m.get_type() == "COMMAND_ACK"
                    and m.target_system == 255 and m.result == mavlink.MAV_RESULT_ACCEPTED),
                   None)
        r["cmd_to_ack_s"] = None if ack is None else ack - t_ev
        t_left = ack if ack is not None else t_ev
    else:
        last_sp = max((t for t in sps if t <= t_ev + 0.05), default=None)
        hold = next((t for t, m in out if t >= t_ev and m.get_type() == "STATUSTEXT"
                     and "offboard lost" in m.text), None)
        r["hold_delay_s"] = None if hold is None or last_sp is None else hold - last_sp
        s0, s1 = _sim_at(out, last_sp or t_ev), _sim_at(out, hold or t_ev)
        r["hold_delay_sim_s"] = None if hold is None or s0 is None or s1 is None else s1 - s0
        t_left = hold if hold is not None else t_ev
    r["offboard_requests_after"] = sum(
        1 for t, m in inb if t > t_ev and m.get_srcComponent() != 190 and _is_offboard_request(m))
    r["offboard_heartbeats_after"] = sum(
        1 for t, m in out if t > t_left + 0.05 and m.get_type() == "HEARTBEAT"
        and m.get_srcComponent() == 1 and PX4.decode(m.custom_mode)[0] == PX4.MAIN_OFFBOARD)
    r["heartbeats_watched"] = sum(1 for t, m in out if t > t_watch and m.get_type() ==
                                  "HEARTBEAT" and m.get_srcComponent() == 1)
    last_hb = next((m for _t, m in reversed(out) if m.get_type() == "HEARTBEAT"
                    and m.get_srcComponent() == 1), None)
    r["final_mode"] = None if last_hb is None else px4_mode_name(last_hb.custom_mode)
    r["companion_mode"] = states[-1][1].get("mode") if states else None
    pre = next((t for t, st in states if t > t_ev and st.get("mode") == "preempted"), None)
    r["preempted_after_s"] = None if pre is None else pre - t_watch
    r["states_watched"] = sum(1 for t, _st in states if t > t_watch)
    # the vehicle's own record (its exit summary's mode events, sim time): the authority,
    # whatever reached this script's session
    t_sim_ev = _sim_at(out, t_ev)
    try:
        ev = json.loads((tmp / "veh.json").read_text())["events"]
        r["vehicle_offboard_after"] = sum(1 for t, e in ev if e == "mode OFFBOARD"
                                          and t_sim_ev is not None and t > t_sim_ev)
        t_fs = next((t for t, e in ev if "offboard lost" in e and t_sim_ev is not None
                     and t > t_sim_ev - 0.05), None)
    except (OSError, ValueError, KeyError):
        r["vehicle_offboard_after"] = None  # no summary: counted as re-engaged below
        t_fs, ev = None, []
    # the vehicle held before the fault (a companion starved on a loaded machine stopped
    # streaming first): its failsafe is judged from its own record, but this is no trial
    # of the fault; counted apart
    t_early = next((t for t, e in (ev if t_sim_ev is not None else ())
                    if "offboard lost" in e and t <= t_sim_ev - 0.05), None)
    if kind not in ("hold", "land") and t_fs is None and t_early is not None:
        r["held_before_fault_sim_s"] = t_early
    silence = next((float(e.split("offboard lost, ")[1].split(" s after")[0])
                    for t, e in (ev if t_fs is not None else ())
                    if t == t_fs and "s after the last setpoint" in e), None)
    if kind not in ("hold", "land") and silence is not None:
        r["hold_delay_sim_s"] = silence  # the vehicle's own: exact, in its clock
    elif kind not in ("hold", "land") and t_fs is not None and sps:
        # the failsafe's exact sim time from the vehicle, against the sim time of the
        # last setpoint seen here (± one telemetry period)
        s_sp = _sim_at(out, max(t for t in sps if t <= t_ev + 0.05))
        if s_sp is not None:
            r["hold_delay_sim_s"] = t_fs - s_sp
    r["reengaged"] = bool(r["offboard_requests_after"] or r["offboard_heartbeats_after"]
                          or r["vehicle_offboard_after"] != 0)
    if kind in ("hold", "land"):
        r["ok"] = r["cmd_to_ack_s"] is not None and not r["reengaged"]
    else:
        # judged in the vehicle's clock (sim time), the one its failsafe runs on; the wall
        # figure also holds the real-time vehicle's lag and catch-up on a loaded machine
        r["ok"] = (r["hold_delay_sim_s"] is not None and r["hold_delay_sim_s"] <= LOSS_T + TOL
                   and not r["reengaged"])
    return r


def veh_kill_trial(tmp: Path, a) -> dict:
    import warnings

    from vtrack.logs.reader import LogReadError, RecoveredLogWarning, load

    _reference(tmp)
    log = tmp / "log"
    r = {"kind": "veh-kill"}
    with VehicleProcess("--clock", "realtime", "--start", "air", "--no-udp", *PAUSED) as vp:
        tap = Tap(vp.endpoint)
        comp = _companion(tmp, vp.endpoint, "--record", "log", "--vehicle-timeout",
                          f"{VEHICLE_TIMEOUT:g}")
        lines = []

        def read_err():
            for line in comp.stderr:
                lines.append((time.monotonic(), line.rstrip("\n")))

        th = threading.Thread(target=read_err, daemon=True)
        th.start()
        try:
            tap.play_when_up(a.timeout, comp)
            _wait(tap.following, a.timeout, "the companion never followed")
            time.sleep(a.settle)
            vp.proc.kill()
            t_kill = time.monotonic()
            vp.proc.wait()
            try:
                comp.wait(60)
            except subprocess.TimeoutExpired:
                comp.kill()
                comp.wait()
            t_exit = time.monotonic() - t_kill
            th.join(5)
        finally:
            if comp.poll() is None:
                comp.kill()
            tap.close()
    (tmp / "companion.log").write_text("\n".join(f"{t - t_kill:+.3f} {line}"
                                                 for t, line in lines))
    (tmp / "vehicle.log").write_text(getattr(vp, "stderr", None) or "")
    lost = next((t for t, line in lines if "vehicle lost" in line), None)
    r["lost_after_s"] = None if lost is None else lost - t_kill
    r["exit_after_s"] = t_exit
    r["exit_code"] = comp.returncode
    try:
        with warnings.catch_warnings(record=True) as ws:
            warnings.simplefilter("always")
            data = load(log / "flight.mcap")
        r["log_messages"] = sum(len(v) for v in data.values())
        r["log_complete"] = not any(issubclass(w.category, RecoveredLogWarning) for w in ws)
        st = data.get("/companion/state", [])
        r["log_last_mode"] = st[-1][1]["mode"] if st else None
    except LogReadError as e:
        r["log_error"] = str(e)
    r["ok"] = (r["lost_after_s"] is not None and r["lost_after_s"] <= VEHICLE_TIMEOUT + SLACK
               and r["exit_code"] == 3 and r.get("log_last_mode") == "stopped")
    return r


def run_kill_trial(tmp: Path, a) -> dict:
    out = tmp / "run"
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                          "--duration", "600", "--out", str(out), "--no-report",
                          "--no-progress"], env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    r = {"kind": "run-kill"}
    kids = []
    try:
        _wait(lambda: (out / "flight.mcap").is_file() or p.poll() is not None, a.timeout,
              "no flight.mcap")
        time.sleep(a.settle)
        kids = children_of(p.pid)
        r["children"] = len(kids)
        p.kill()
        p.wait()
        t0 = time.monotonic()
        while not all(proc_gone(k) for k in kids) and time.monotonic() - t0 < 30:
            time.sleep(0.02)
        r["gone_after_s"] = time.monotonic() - t0
        r["left"] = [k for k in kids if not proc_gone(k)]
    finally:
        if p.poll() is None:
            p.kill()
        for k in kids:  # never leave one behind, whatever the figure
            if not proc_gone(k):
                try:
                    os.kill(k, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    r["ok"] = r.get("children") == 2 and not r["left"] and r["gone_after_s"] <= 5.0
    return r


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def _stat(rows, key):
    xs = [r[key] for r in rows if isinstance(r.get(key), (int, float))]
    if not xs:
        return "-"
    return f"median {statistics.median(xs):.3f} max {max(xs):.3f} min {min(xs):.3f} (n={len(xs)})"


def summarize(rows, kinds):
    """The table per kind.  A trial that never got to the fault (the follow never
    started: a setup failure on a loaded machine, no safety figure) is counted apart."""
    print("\nper kind:")
    for kind in kinds:
        allr = [r for r in rows if r["kind"] == kind]
        rs = [r for r in allr if "never followed" not in r.get("error", "")
              and "held_before_fault_sim_s" not in r]
        early = [r for r in allr if "held_before_fault_sim_s" in r]
        for r in rs:  # the verdict again from the figures (files of older versions too)
            if kind.startswith("comp-") and "hold_delay_sim_s" in r:
                r["ok"] = (r["hold_delay_sim_s"] is not None and not r.get("reengaged")
                           and r["hold_delay_sim_s"] <= LOSS_T + TOL)
        ok = sum(bool(r["ok"]) for r in rs)
        setup = len(allr) - len(rs) - len(early)
        print(f"\n{kind}: {ok}/{len(rs)} pass" +
              (f" ({setup} more never got to the fault: the follow did not start)"
               if setup else "") +
              (f" ({len(early)} more where the vehicle held before the fault, the companion "
               f"having stopped streaming: re-engaged {sum(bool(r.get('reengaged')) for r in early)})"
               if early else ""))
        keys = {"comp-kill": ["hold_delay_s", "hold_delay_sim_s"],
                "comp-stop3": ["hold_delay_s", "hold_delay_sim_s"],
                "comp-stop8": ["hold_delay_s", "hold_delay_sim_s"],
                "hold": ["cmd_to_ack_s"], "land": ["cmd_to_ack_s"],
                "veh-kill": ["lost_after_s", "exit_after_s", "log_messages"],
                "run-kill": ["gone_after_s"]}[kind]
        for k in keys:
            print(f"  {k:18s} {_stat(rs, k)}")
        if kind in COMPANION_KINDS:
            print(f"  re-engaged         {sum(bool(r.get('reengaged')) for r in rs)}/{len(rs)}"
                  f"; final modes {sorted({str(r.get('final_mode')) for r in rs})}"
                  f"; companion {sorted({str(r.get('companion_mode')) for r in rs})}")
        errs = [r["error"] for r in rs if "error" in r]
        if errs:
            print(f"  errors: {errs}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=3, help="per kind (the figure: 20)")
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"comma list of {', '.join(KINDS)}")
    ap.add_argument("--settle", type=float, default=2.0,
                    help="wall s of following before the fault")
    ap.add_argument("--watch", type=float, default=5.0, help="wall s watched after the fault")
    ap.add_argument("--timeout", type=float, default=120.0, help="wall s to wait for a follow")
    ap.add_argument("--json", help="write every trial's figures to this file")
    ap.add_argument("--summarize", metavar="JSON", help="only print the table of a --json file")
    ap.add_argument("--keep", metavar="DIR",
                    help="copy each missed trial's folder (its processes' logs) here")
    a = ap.parse_args()
    if a.summarize:
        try:
            rows = json.loads(Path(a.summarize).read_text())
        except (OSError, ValueError) as e:
            ap.error(f"--summarize {a.summarize}: {e}")
        summarize(rows, [k for k in KINDS if any(r["kind"] == k for r in rows)])
        return
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        ap.error(f"unknown kind(s) {', '.join(bad)}; choose from {', '.join(KINDS)}")
    print("command: python bench/failsafe_trials.py " + " ".join(sys.argv[1:]))
    la = os.getloadavg()
    print(f"load: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} at the start ({os.cpu_count()} cores)",
          flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="vtrack-failsafe-") as d:
        for i in range(a.trials):
            for kind in kinds:  # interleaved: load changes hit every kind alike
                tmp = Path(d) / f"{kind}-{i:02d}"
                tmp.mkdir()
                _reference(Path(d))
                for f in ("ref.png", "ref.yaml"):
                    shutil.copy(Path(d) / f, tmp / f)
                try:
                    if kind in COMPANION_KINDS:
                        r = companion_trial(kind, tmp, a)
                    elif kind == "veh-kill":
                        r = veh_kill_trial(tmp, a)
                    else:
                        r = run_kill_trial(tmp, a)
                except (TimeoutError, AssertionError) as e:
                    r = {"kind": kind, "ok": False, "error": f"{type(e).__name__}: {e}"}
                r["trial"] = i
                r["load1"] = os.getloadavg()[0]
                if a.keep and not r["ok"]:
                    shutil.copytree(tmp, Path(a.keep) / tmp.name, dirs_exist_ok=True)
                rows.append(r)
                if a.json:  # after every trial: a cut-short run keeps what it measured
                    Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
                print(f"{kind:10s} #{i:02d} " + " ".join(
                    f"{k}={_fmt(v)}" for k, v in r.items() if k not in ("kind", "trial")),
                    flush=True)
    summarize(rows, kinds)
    la = os.getloadavg()
    print(f"\nload: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} at the end")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
    sys.exit(0 if all(r["ok"] for r in rows) else 1)


if __name__ == "__main__":
    main()
