"""The single-process model flight (ladder rung 1) and the `sitl model` command."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.ladder.model_flight import initial_state, run_model_flight

ROOT = Path(__file__).resolve().parent.parent


def test_initial_state_is_the_seeds_start():
    sc = scenario.load("leader-follow")
    q, g = initial_state(sc)
    from vtrack.vehicle.world.leader import Leader
    L0 = Leader.from_scenario(sc).state(0.0)
    np.testing.assert_allclose(q.x, L0.x_IL_I + [0, 0, -5.0])
    from vtrack.geometry.so3 import R_to_rpy
    np.testing.assert_allclose(R_to_rpy(q.R), [0.01, 0.01, 1.57], atol=1e-12)
    assert (g.pan, g.tilt) == (0.0, 0.0)
    q, _ = initial_state(scenario.load("track-circle"))
    np.testing.assert_allclose(q.x, [-1.0, 1.0, -1.0])


def test_position_hold_climbs_to_10_m_above_the_leaders_start_and_holds():
    sc = scenario.load("leader-follow")
    log = run_model_flight(sc, duration=10.0)
    target = log.x_L[0] + np.array([0.0, 0.0, -10.0])
    assert np.linalg.norm(log.x_F[-1] - target) < 0.1
    late = log.t > 7.0
    assert np.max(np.linalg.norm(log.x_F[late] - target, axis=1)) < 0.2
    assert abs(log.rpy_F[-1][2]) < 0.02  # yaw aligned with the leader's start heading
    # the true errors are consistent with the geometry: at t = 0 the follower is 5 m above
    # a leader seen at the desired 10 m: x̄_h = (x_CL − x_CL*)/d* = (0, 0, −0.5) in C
    np.testing.assert_allclose(log.xbar_h[0], [0, 0, -0.5], atol=0.02)
    # and e_θ at t = 0 is the 90° yaw offset of the seed's start (about the optical axis)
    assert abs(abs(log.e_theta[0][2]) - 1.57) < 0.03
    assert log.in_view[0]
    assert np.all(np.isfinite(log.u1)) and np.all(log.u1 <= 0) and np.all(log.u1 >= -20)


@pytest.mark.slow
def test_sitl_model_command_writes_report_and_summary(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "vtrack.cli", "model", "leader-follow",
                        "--duration", "2", "--out", str(out)], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (out / "report.png").stat().st_size > 10_000
    with open(out / "report.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == "leader-follow" and s["sim_time_s"] == pytest.approx(2.0, abs=0.04)
    assert np.load(out / "model.npz")["x_F"].shape[1] == 3


@pytest.mark.slow
def test_sitl_model_rejects_a_bad_scenario_with_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('mode = "leader-follow"\n[vehicle]\nmass_kg = -2.0\n')
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "vtrack.cli", "model", str(bad)],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 2
    assert "vehicle.mass_kg: must be > 0" in r.stderr
