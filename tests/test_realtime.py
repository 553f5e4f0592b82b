"""Real time (issues 12 and 17): the control loop's deadlines, the exposure-time
uncertainty told to the estimator, and ``sitl run --realtime`` starting paused with its
timing in summary.json.  Assertions on counts, sim times and ground truth, never on
wall-clock figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vehicle_helpers import ROOT

from vtrack.companion.estimator.relative_pose import (RelativePoseEstimator, Telemetry,
                                                      propagate)
from vtrack.companion.estimator.timing import (SIGMA_R_RAD, estimate_rates,
                                               timing_weight)
from vtrack.companion.realtime import LogHistogram, RealtimeStats, compact_series, next_deadline
from vtrack.geometry.so3 import exp_so3, log_so3

PY = [sys.executable, "-m", "vtrack.cli"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


# ------------------------------------------------------------------ deadlines
def test_next_deadline_on_time_and_after_a_stall():
    p = 0.004
    assert next_deadline(1.0, p, 1.0005) == (pytest.approx(1.004), 0)
    # a 30 ms stall: the periods it covered are skipped, the grid is kept
    nxt, missed = next_deadline(1.0, p, 1.030)
    assert missed == 7 and nxt == pytest.approx(1.032) and nxt > 1.030
    assert (nxt - 1.0) / p == pytest.approx(round((nxt - 1.0) / p))


# ------------------------------------------------------------------ timing weight
def test_per_period_figures_in_fixed_memory_keep_their_percentiles():
    """A run of hours appends ~250 latenesses a second: the histogram keeps count, max and
    percentiles within its bin width (0.5 %) of NumPy's, in a fixed number of bins."""
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.exponential(0.3, 200_000), rng.uniform(20, 80, 300), [0.0, 1e-6]])
    h = LogHistogram()
    size = h.bins.nbytes
    for v in x:
        h.append(v)
    assert h.bins.nbytes == size and len(h) == x.size and h.max == x.max()
    for q in (50, 90, 99, 99.9):
        want = np.percentile(x, q)
        assert abs(h.percentile(q) - want) <= 0.006 * want + 1e-3, (q, h.percentile(q), want)
    over = int((x > 50.0).sum())
    assert abs(h.count_over(50.0) - over) <= 3  # to the bin holding 50 ms
    rts = RealtimeStats()
    for v in (1.0, 2.0, 60.0):
        rts.period(0.0, v * 1e-3)
    d = rts.as_dict()
    assert d["control_late_ms"]["n"] == 3 and d["control_stalls_over_50ms"] == 1
    assert d["control_late_ms"]["max"] == pytest.approx(60.0)
    s = compact_series([1.5, 2.5])
    s.append(3.5)
    assert len(s) == 3 and s[-1] == 3.5 and np.percentile(np.asarray(s, float), 50) == 2.5
    assert s.itemsize == 4  # 4 bytes a value, not a float object and a list slot


def test_timing_weight_is_one_for_exact_times_or_a_still_view_and_falls_with_both():
    assert timing_weight(1.0, 0.5, 0.0) == (1.0, 1.0)
    assert timing_weight(0.0, 0.0, 0.05) == (1.0, 1.0)
    assert timing_weight(1.0, 1.0, float("nan")) == (1.0, 1.0)
    wR, wx = timing_weight(1.0, 0.2, 0.005)  # 5 mrad of rotation error = σ_R: half
    assert wR == pytest.approx(0.5) and wx == pytest.approx(1 / (1 + 0.2 ** 2))
    ws = [timing_weight(0.5, 0.5, s)[0] for s in (0.001, 0.01, 0.1)]
    assert ws[0] > ws[1] > ws[2] > 0
    assert timing_weight(2.0, 0.0, 0.01)[0] < timing_weight(1.0, 0.0, 0.01)[0]
    assert timing_weight(1.0, 0.0, 0.01, sigma_R=2 * SIGMA_R_RAD)[0] > \
        timing_weight(1.0, 0.0, 0.01)[0]


def test_estimate_rates_are_the_propagations_rates():
    """‖ω_CL^C‖ and ‖ẋ̄_h‖ against a small step of the propagation itself (25)/(34)."""
    tel = Telemetry(0.0, np.array([0.3, -0.2, 0.1]), np.array([0.05, -0.1, 0.2]), 0.2, -0.3,
                    0.1, -0.05)
    R0, x0 = np.eye(3), np.array([0.1, -0.05, 1.0])
    dt = 1e-5
    R1, x1 = propagate(R0, x0, tel, dt, 10.0)
    rR, rx = estimate_rates(tel, x0, 10.0)
    assert rR == pytest.approx(np.linalg.norm(log_so3(R1 @ R0.T)) / dt, rel=1e-3)
    assert rx == pytest.approx(np.linalg.norm(x1 - x0) / dt, rel=1e-3)


def _estimator_after_one_frame(t_sigma: float):
    """A rotating follower (telemetry at 250 Hz), then a frame whose rotation differs from
    the estimate at its exposure by 20 mrad."""
    est = RelativePoseEstimator(10.0, gain=0.5)
    w = np.array([0.0, 0.0, 1.0])  # 1 rad/s of yaw: a fast-moving view
    est.on_telemetry(Telemetry(0.0, np.zeros(3), w, 0.0, 0.0))
    est.on_measurement(0.0, np.eye(3), np.array([0.0, 0.0, 1.0]))  # initialises
    for k in range(1, 26):
        est.on_telemetry(Telemetry(k * 0.004, np.zeros(3), w, 0.0, 0.0))
    Rp, xp = est._at(0.06)
    est.t_sigma_s = t_sigma
    R_before = est.R_bar
    est.on_measurement(0.06, exp_so3(np.array([0.02, 0.0, 0.0])) @ Rp, xp)
    return est, float(np.linalg.norm(log_so3(est.R_bar @ R_before.T)))


def test_the_estimator_keeps_less_of_a_badly_timed_frame():
    exact, step0 = _estimator_after_one_frame(0.0)
    poor, step1 = _estimator_after_one_frame(0.02)  # 20 ms at 1 rad/s: 20 mrad ≫ σ_R
    assert exact.timing_weights == (1.0, 1.0)
    wR, _ = poor.timing_weights
    assert wR == pytest.approx(timing_weight(1.0, 0.0, 0.02)[0], rel=1e-6)
    assert 0 < wR < 0.1
    assert step0 == pytest.approx(0.5 * 0.02, rel=1e-3)  # α = 0.5 of the innovation
    assert step1 == pytest.approx(wR * step0, rel=1e-3)


# ------------------------------------------------------------------ sitl run --realtime
@pytest.mark.slow
def test_sitl_run_realtime_starts_paused_and_reports_its_timing(tmp_path):
    """4 s of sim in real time: the vehicle's clock starts only once the ground station's
    t = 0 steps are done (the companion follows from t = 0, as in lockstep), and
    summary.json holds the real-time block: wall exposure → command and lateness."""
    from vtrack.ladder.summary import validate

    out = tmp_path / "run"
    r = subprocess.run(PY + ["run", "leader-follow", "--realtime", "--duration", "4",
                             "--out", str(out), "--no-progress", "--no-report"],
                       env=ENV, capture_output=True, text=True, timeout=240)
    assert (out / "summary.json").exists(), r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    veh = json.loads((out / "vehicle.json").read_text())
    assert validate(s) == []
    assert s["clock"] == "realtime"
    assert veh["paused_wall_s"] > 0  # held at t = 0 ...
    assert [e[1] for e in s["gcs_events"]][-1] == "gcs: clock started"  # ... until played
    assert all(e[0] == 0.0 for e in s["gcs_events"])
    follow = [e for e in s["companion_events"] if e[1] == "follow requested"]
    assert follow and follow[0][0] == 0.0  # following from the first sim instant
    rt = s["realtime"]
    assert rt["control_late_ms"]["p50"] >= 0
    assert rt["control_periods_skipped"] >= 0
    e2c = rt["exposure_to_command_wall_ms"]
    assert e2c is not None and e2c["p50"] > 0  # measured (its size depends on the load)
    # the same frames in sim time are measured too; the wall figure adds the time from
    # the newest telemetry to the send, so it is not below the sim figure's median by
    # more than a telemetry period or so (the maps differ by transport)
    assert e2c["p50"] > s["vision"]["exposure_to_command_ms"]["p50"] - 10.0


def test_sitl_run_nice_needs_realtime():
    r = subprocess.run(PY + ["run", "leader-follow", "--nice", "-5", "--duration", "1"],
                       env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == \
        "sitl run: --nice goes with --realtime (lockstep waits for its slowest process)"


def test_sitl_run_rt_priority_is_checked():
    r = subprocess.run(PY + ["run", "leader-follow", "--rt-priority", "100", "--realtime",
                             "--duration", "1"], env=ENV, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == "sitl run: --rt-priority 100: must be 1..99"
