"""Control effort (issue 12): the SITL rung must not saturate where the model rung does not.

Two checks, both in simulated time only (lockstep; nothing here measures wall time):
- the vehicle's rate loop alone, in process: fed a smooth body-rate command as the
  staircase an offboard stream delivers (250 Hz, held between updates), it asks about
  the torque the same command asks continuously, never a limit;
- a short ``sitl run`` (8 simulated seconds): after the take-over transient, no more
  torque samples at ±torque_max than a few per cent, and torque RMS bounded by the model
  rung's over the same seconds.
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from vehicle_helpers import ROOT

from vtrack import config
from vtrack.ladder.summary import effort, effort_from_series
from vtrack.vehicle.flight_control.control import RateController

ENV = dict(os.environ, PYTHONPATH=str(ROOT), MAVLINK20="1")
M = np.array([0.4, 0.4, 0.6])  # leader-follow's diag M (kg·m²)
TAU_MAX = 5.0


def _fly_rate_loop(command, period, dt=1e-3, t_end=4.0, rc=None):
    """Rigid-body rotation M ω̇ = τ − ω × M ω under the vehicle's rate loop, the command
    ``command(t)`` (rad/s, F) sampled every ``period`` s and held (period 0: every step).
    Returns the applied torques (N·m), one row per step."""
    rc = rc or RateController(M)
    w = np.asarray(command(0.0), dtype=float).copy()
    held, next_t, taus = None, 0.0, []
    for k in range(int(round(t_end / dt))):
        t = k * dt
        if held is None or period == 0.0 or t + 1e-9 >= next_t:
            held, next_t = np.asarray(command(t), dtype=float), next_t + period
        tau = np.clip(rc.torque(held, w, np.zeros(3), dt), -TAU_MAX, TAU_MAX)
        taus.append(tau)
        w = w + dt * (tau - np.cross(w, M * w)) / M
    return np.array(taus)


def _smooth(t):
    return np.array([0.3 * math.sin(2 * math.pi * 0.5 * t), 0.2 * math.sin(2 * math.pi * 0.3 * t),
                     0.1 * math.cos(2 * math.pi * 0.2 * t)])


def test_a_stepped_setpoint_costs_no_more_torque_than_a_continuous_one():
    cont = _fly_rate_loop(_smooth, 0.0)[500:]
    stair = _fly_rate_loop(_smooth, 1 / 250)[500:]
    rms_c, rms_s = np.sqrt((cont ** 2).mean(0)), np.sqrt((stair ** 2).mean(0))
    assert np.all(rms_c > 0.01)  # the command does ask for torque
    assert not (np.abs(stair) >= TAU_MAX * 0.999).any()
    assert np.all(rms_s <= 1.2 * rms_c), (rms_s, rms_c)
    # the largest torque is that of the motion, not a kick per 4 ms step
    assert np.abs(stair).max() <= 1.5 * np.abs(cont).max()


def test_a_setpoint_step_is_followed_without_a_bang_bang_kick():
    """A 0.05 rad/s step: the raw law kicks k_η Δ = 5 N·m (a limit); through the reference
    filter the torque is M Δ / τ_r at most (3.8 N·m), and the step is followed."""
    d = 0.05
    step = lambda t: np.array([d if t >= 0.1 else 0.0, 0.0, 0.0])  # noqa: E731
    rc = RateController(M)
    taus = _fly_rate_loop(step, 1 / 250, t_end=0.3, rc=rc)
    assert np.abs(taus[:, 0]).max() <= M[0] * d / rc.ref_tau * 1.05 < TAU_MAX
    assert abs(rc._ref[0] - d) < 1e-3 * d  # followed: the reference has reached it
    raw = _fly_rate_loop(step, 1 / 250, t_end=0.3, rc=RateController(M, ref_tau=0.0))
    assert np.abs(raw[:, 0]).max() >= TAU_MAX * 0.999  # what the filter avoids


@pytest.mark.slow
def test_a_short_sitl_flight_saturates_no_more_than_the_model(tmp_path):
    from vtrack.ladder.model_flight import run_model_flight
    from vtrack.logs.reader import load

    duration, t_from = 8.0, 5.0  # the model settles by 3 s; SITL engages at ~1.3 s
    run = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                        "--duration", f"{duration:g}", "--seed", "1", "--out", str(run),
                        "--no-progress", "--no-report"], env=ENV, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-1000:] + p.stderr[-2000:]
    sc = config.load("leader-follow")
    truth = [o for _t, o in load(run / "flight.mcap", ["/truth"])["/truth"]]
    sitl = effort(truth, sc, t_from=t_from)
    summ = json.loads((run / "summary.json").read_text())
    assert summ["effort"]["samples"] > 0
    log = run_model_flight(sc, duration, "seed")
    model = effort_from_series(log.t, log.u1, log.tau, sc, t_from=t_from)
    assert model["any_torque_at_limit_fraction"] == 0.0
    assert sitl["samples"] >= 140  # 50 Hz truth over 3 s
    assert sitl["any_torque_at_limit_fraction"] <= 0.03, sitl
    bound = np.maximum(0.5, 3.0 * np.array(model["torque_rms_n_m"]))
    assert np.all(np.array(sitl["torque_rms_n_m"]) <= bound), (sitl, model)
