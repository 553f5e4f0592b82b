"""``$VTRACK_TICK_TRACE``: per-tick timestamps of the lockstep loops (a measuring aid,
vtrack/wire/ticktrace.py; bench/tick_trace.py prints the breakdown)."""

import json
import os
import subprocess
import sys

import pytest

from vehicle_helpers import ROOT
from vtrack.wire import ticktrace
from vtrack.wire.ticktrace import COMPANION_FIELDS, VEHICLE_FIELDS, breakdown


def test_off_unless_the_variable_is_set(monkeypatch, tmp_path):
    monkeypatch.delenv("VTRACK_TICK_TRACE", raising=False)
    assert ticktrace.open_trace("vehicle") is None
    monkeypatch.setenv("VTRACK_TICK_TRACE", str(tmp_path / "t"))
    tr = ticktrace.open_trace("vehicle")
    tr.rows.append([0, 1, 2])
    tr.write()
    assert json.loads((tmp_path / "t.vehicle.json").read_text()) == [[0, 1, 2]]


def _synthetic(n=40):
    """The model's cycle with made-up constant parts (ns): h1 = 300, C = 400, h2 = 200,
    V = 500: tick S + 1 is put V after the acks of S − 1, which come h1 + C + h2 after
    tick S − 1's put, and never before tick S's (the pipelined lockstep's recurrence)."""
    V, C, put = {}, {}, {0: 0, 1: 1000}
    for s in range(2, n + 3):
        put[s] = max(put[s - 1], put[s - 2] + 300 + 400 + 200) + 500
    for s in range(n + 3):
        acks = max(put[s - 1] + 900 if s else 0, put[s] + 60)
        V[s] = dict(zip(VEHICLE_FIELDS, (s, put[s] - 10, 0, put[s], 0, put[s] + 50,
                                         put[s] + 60, acks, 0, 0)))
        C[s] = dict(zip(COMPANION_FIELDS, (s, put[s], put[s] + 300, 0, put[s] + 350,
                                           put[s] + 700, 0, put[s] + 750, 0)))
    return V, C


def test_breakdown_recovers_the_parts_of_the_cycle():
    import numpy as np

    V, C = _synthetic()
    rows = dict(breakdown(V, C, skip=5))
    assert set(rows["h1: tick put -> the companion has it"]) == {300}
    assert set(rows["C: tick in hand -> ack put"]) == {400}
    assert set(rows["  h2 when the vehicle was waiting"]) == {200}
    assert set(rows["  the tick's put (vehicle)"]) == {50}
    # the round trip dominates: the period is (h1 + C + h2 + V) / 2 on average
    assert np.mean(rows["tick period (tick put S -> S+1)"]) == pytest.approx(700, abs=15)
    assert all(v >= 0 for k, xs in rows.items() if "busy" in k for v in xs)


@pytest.mark.slow
def test_a_traced_lockstep_flight_is_causal(tmp_path):
    """Two processes, one clock: every tick is put before the companion has it, and every
    ack put before the vehicle has it (CLOCK_MONOTONIC is shared; ordering, not timing)."""
    prefix = tmp_path / "trace"
    env = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1", VTRACK_TICK_TRACE=str(prefix))
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                        "--duration", "4", "--seed", "2", "--out", str(tmp_path / "run"),
                        "--no-progress", "--no-report"], env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    V, C = ticktrace.load(str(prefix))
    assert sorted(V) == list(range(len(V))) and len(V) >= 990  # 250 Hz ticks, one row each
    assert set(C) <= set(V) and len(C) >= 990
    for s, r in V.items():
        assert r["done"] <= r["put0"] <= r["put1"] <= r["wait0"] <= r["acks"]
    for s, r in C.items():
        assert r["tin"] <= r["fin"] <= r["ack0"] <= r["ack1"]
        assert r["tin"] >= V[s]["put0"]  # the tick taken after it was put
        if s + 1 in V and s > 0:
            assert V[s + 1]["acks"] >= r["ack0"]  # the vehicle at S + 1 took the ack of S
    assert all(len(xs) for _name, xs in breakdown(V, C, skip=5)[:2])
