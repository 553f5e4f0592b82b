"""``--lockstep-lag 2`` (issue 12, the lockstep hand-off): at tick S the vehicle waits for
the acks of S − 2, so a client's commands apply two periods late and its hand-off's
latency hides behind a second period of integration.  Still reproducible sample for
sample; bad values are one line and exit status 2."""

import json
import os
import subprocess
import sys

import pytest

from vehicle_helpers import ROOT
from vtrack.wire.lockstep import Ack, AckGate

ENV = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1")


def test_lag_two_waits_for_the_step_before_last_but_a_holder_at_its_step():
    g = AckGate({"companion": False, "gcs": True})
    g.offer(Ack(0, "companion"))
    g.offer(Ack(0, "gcs", until=10))
    assert g.answered(0, lag=0)
    # ticks 1 and 2 need the companion's 0 only (max(0, S − 2)); tick 3 its 1
    assert g.answered(1, lag=2) and g.answered(2, lag=2)
    assert not g.answered(3, lag=2) and g.waiting_for(3, lag=2) == ["companion"]
    g.offer(Ack(1, "companion"))
    assert g.answered(3, lag=2) and not g.answered(3, lag=1)  # lag 1 would want its 2
    g.offer(Ack(8, "companion"))
    # the holder promised 10: at tick 10 it is waited for at 10 itself, whatever the lag
    assert g.waiting_for(10, lag=2) == ["gcs"]
    g.offer(Ack(10, "gcs", until=20))
    assert g.answered(10, lag=2)


@pytest.mark.parametrize("argv,env,want", [
    (["--lockstep-lag", "3"], {}, "--lockstep-lag 3: must be 1 or 2"),
    (["--lockstep-lag", "0"], {}, "--lockstep-lag 0: must be 1 or 2"),
    ([], {"VTRACK_LOCKSTEP_LAG": "two"}, "VTRACK_LOCKSTEP_LAG='two': must be 1 or 2"),
    ([], {"VTRACK_LOCKSTEP_LAG": "5"}, "--lockstep-lag 5: must be 1 or 2"),
    (["--lockstep-frame-lag", "3"], {}, "--lockstep-frame-lag 3: must be 1 or 2"),
    ([], {"VTRACK_LOCKSTEP_FRAME_LAG": "x"}, "VTRACK_LOCKSTEP_FRAME_LAG='x': must be 1 or 2"),
])
def test_a_bad_lag_is_one_line_and_exit_2(argv, env, want):
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "vehicle", "--no-udp", "--no-camera",
                        *argv], env=dict(ENV, **env), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [f"sitl vehicle: {want}"]


@pytest.mark.slow
def test_sitl_run_with_lag_two_repeats_exactly_whatever_the_frame_lag(tmp_path):
    """Two lockstep flights with ``VTRACK_LOCKSTEP_LAG=2`` (handed on by ``sitl run`` to
    its vehicle) from the same seed, the second with ``VTRACK_LOCKSTEP_FRAME_LAG=2`` (its
    frames counted one tick later): the same ground truth, byte for byte — a lag-2 run
    repeats, and counting frames later changes only when vision starts, not what it
    computes (vision_latency_s 20 ms ≥ 3 periods of 4 ms)."""
    from vtrack.logs.reader import load

    truths, summaries = [], []
    for k in (1, 2):
        run = tmp_path / f"run{k}"
        p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                            "--duration", "3", "--seed", "2", "--out", str(run),
                            "--no-progress", "--no-report"],
                           env=dict(ENV, VTRACK_LOCKSTEP_LAG="2",
                                    VTRACK_LOCKSTEP_FRAME_LAG=str(k)),
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        veh = json.loads((run / "vehicle.json").read_text())
        assert veh["lockstep_lag"] == 2 and veh["lockstep_frame_lag"] == k
        assert veh["frames"] > 80
        truth = [o for _t, o in load(run / "flight.mcap", ["/truth"])["/truth"]]
        truths.append([json.dumps(o, sort_keys=True) for o in truth if o["t"] <= 2.5])
        s = json.loads((run / "summary.json").read_text())
        assert s["diverged"] is False and s["lockstep"]["timeouts"] == 0
        summaries.append(s["tracking"])
    assert len(truths[0]) > 100 and truths[0] == truths[1]
    assert summaries[0] == summaries[1]
