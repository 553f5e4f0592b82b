"""``sitl run``: the whole SITL from one command, its run folder, Ctrl-C, and replay."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from vehicle_helpers import ROOT

ENV = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1")


def _children_of(run_dir) -> list[str]:
    """Processes still running whose command line names this run folder."""
    out = subprocess.run(["ps", "-eww", "-o", "pid,args"], capture_output=True, text=True).stdout
    return [ln for ln in out.splitlines() if str(run_dir) in ln and "ps -eww" not in ln]


@pytest.mark.slow
def test_sitl_run_writes_the_run_folder_and_replays_exactly(tmp_path):
    run = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                        "--duration", "5", "--seed", "3", "--out", str(run)], env=ENV,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"report: {run / 'report.png'}" in p.stdout
    for name in ("flight.mcap", "flight.tlog", "summary.json", "report.png"):
        assert (run / name).is_file() and (run / name).stat().st_size > 0, name
    assert not _children_of(run)
    # MCAP: readable by the mcap library, frames in Foxglove's CompressedImage schema
    from mcap.reader import make_reader
    with open(run / "flight.mcap", "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        chans = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
        counts = summ.statistics.channel_message_counts
        by_topic = {c.topic: counts.get(cid, 0) for cid, c in summ.channels.items()}
    assert chans["/camera/image"] == "foxglove.CompressedImage"
    assert by_topic["/camera/image"] >= 140 and by_topic["/truth"] >= 240
    assert by_topic["/mavlink/out"] > 1000 and by_topic["/mavlink/in"] > 400
    # tlog: pymavlink reads it, both directions are there
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(run / "flight.tlog"))
    types = set()
    while (msg := m.recv_match(blocking=False)) is not None:
        types.add(msg.get_type())
    m.close()
    assert {"HEARTBEAT", "ODOMETRY", "SET_ATTITUDE_TARGET", "GIMBAL_MANAGER_SET_ATTITUDE",
            "COMMAND_LONG", "COMMAND_ACK"} <= types
    # summary.json: the documented fields, and a flight that converged
    from vtrack.ladder.summary import validate
    s = json.loads((run / "summary.json").read_text())
    assert validate(s) == [], validate(s)
    assert s["scenario"] == "leader-follow" and s["seed"] == 3 and s["sim_time_s"] == 5.0
    assert s["diverged"] is False and s["interrupted"] is False
    assert s["frames"]["published"] == 150 and s["frames"]["dropped"] == 0
    assert s["tracking"]["window_s"] == [2.5, 5.0]
    assert s["tracking"]["orientation_error_rms_rad"] < 0.5
    # every 4 ms tick of the 5 s acknowledged, none refused (late_answers, an ack lost
    # on the way, is seen under heavy load only: counted, not asserted)
    lk = s["lockstep"]
    assert s["clock"] == "lockstep" and set(lk) == {"ticks", "timeouts", "late_answers",
                                                    "acks_ignored"}, lk
    assert lk["ticks"] == 1250 and lk["timeouts"] == 0 and lk["acks_ignored"] == 0, lk
    # CPU per process (bench/sitl_run.py's figure); the vehicle's per thread in flight
    cpu = s["cpu_s"]
    assert set(cpu) == {"vehicle", "companion", "sitl_run", "sitl_run_summary"}, cpu
    assert cpu["vehicle"] > 0 and cpu["companion"] > 0 and cpu["sitl_run"] >= 0, cpu
    # the start-up (children up, the t = 0 commands at the held tick 0) apart from the
    # flight: its wall time, and of each child's CPU the part before the clock ran
    assert s["startup_wall_s"] > 0, s
    st = s["startup_cpu_s"]
    assert set(st) == {"vehicle", "companion"}, st
    assert all(0 < st[k] <= cpu[k] for k in st), (st, cpu)
    th = json.loads((run / "vehicle.json").read_text())["thread_cpu_s"]
    assert th["main"] > 0 and sum(th.values()) <= cpu["vehicle"] + 0.15, th
    # the progress line reaches the end although sitl run stopped reading the clock
    # after its t = 0 commands (the sim time then comes from the ground truth)
    assert "sitl run: 5.0/5.0 s simulated" in p.stderr, p.stderr[-2000:]
    # replay: a fresh companion, no vehicle, the same commands byte for byte
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "replay", str(run), "--json"],
                       env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    assert rep["exact"] and rep["commands_recorded"] > 400 and rep["frames"] == 150


@pytest.mark.slow
def test_ctrl_c_stops_every_process_and_leaves_readable_logs(tmp_path):
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                          "--duration", "120", "--out", str(run), "--no-progress"], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (run / "flight.mcap").is_file() or (run / "flight.mcap").stat().st_size < 10 ** 6:
        assert time.time() < deadline and p.poll() is None
        time.sleep(0.2)
    assert len(_children_of(run)) >= 2  # vehicle and companion are running
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-2000:]
    assert not _children_of(run), _children_of(run)
    from vtrack.logs.reader import load
    d = load(run / "flight.mcap")  # finished: summary and index readable
    assert d["/truth"] and d["/camera/image"]
    s = json.loads((run / "summary.json").read_text())
    assert s["interrupted"] is True and 0 < s["sim_time_s"] < 120
    assert not list(run.glob("*.tmp"))


@pytest.mark.slow
def test_sitl_run_in_lockstep_repeats_exactly(tmp_path):
    """Two lockstep flights from the same seed: the same ground truth, sample for sample
    (the vehicle's state at every 50 Hz sample, bytes), and the same figures.  Catches any
    wall-clock dependence in the loop (a queue that lets a tick overtake the telemetry
    before it, a command applied at whichever step it happened to arrive).  Lockstep is
    pipelined by default (run.lockstep_pipeline): the vehicle runs a period ahead, so
    this also catches a companion reading the next period's telemetry or frames early, or
    a ground-station command applied mid-period.  The second flight starts each frame's
    vision at the tick that counts it (VTRACK_EARLY_VISION=0), the first as the frame
    arrives (the default): the same flight either way."""
    from vtrack.logs.reader import load

    truths, summaries = [], []
    for k in (1, 2):
        run = tmp_path / f"run{k}"
        p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                            "--duration", "4", "--seed", "2", "--out", str(run),
                            "--no-progress", "--no-report"],
                           env=dict(ENV, VTRACK_EARLY_VISION=str(2 - k)), capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        truth = [o for _t, o in load(run / "flight.mcap", ["/truth"])["/truth"]]
        truths.append([json.dumps(o, sort_keys=True) for o in truth if o["t"] <= 3.5])
        summaries.append(json.loads((run / "summary.json").read_text())["tracking"])
    assert len(truths[0]) > 150 and truths[0] == truths[1]
    assert summaries[0] == summaries[1]
