"""Issue 17's start 3: the saturated start transient (5 m below d*, 90° off in yaw, the
pattern filling 400 of 480 px).  ``controller.rate_limit_shape = "vector"`` scales ω_n
and θ̇_c of (50) by one factor instead of clipping each axis, so the camera turns the way
the law asks and the pattern stays in view (docs/REAL_DRONE.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vehicle_helpers import ROOT

from vtrack.companion.control.leader_follower import Gains, command_limits

PY = [sys.executable, "-m", "vtrack.cli"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def test_vector_limit_keeps_the_direction_and_every_axis_within_its_limit():
    rng = np.random.default_rng(5)
    ax = Gains(body_rate_limit=1.0, gimbal_rate_limit=3.0)
    vec = Gains(body_rate_limit=1.0, gimbal_rate_limit=3.0, rate_limit_vector=True)
    lim = np.array([1.0, 1.0, 1.0, 3.0, 3.0])
    for _ in range(200):
        Un = np.concatenate(([-6.0], rng.normal(0, 4, 5)))
        a, v = command_limits(Un, ax), command_limits(Un, vec)
        assert a[0] == v[0] == Un[0]  # the thrust is not a rate
        assert np.all(np.abs(v[1:]) <= lim + 1e-12) and np.all(np.abs(a[1:]) <= lim + 1e-12)
        k = v[1:] / Un[1:]  # one factor for all five: the direction kept
        assert np.allclose(k, k[0]) and 0 < k[0] <= 1
        if np.any(np.abs(Un[1:]) > lim):
            assert np.isclose(np.max(np.abs(v[1:]) / lim), 1.0)  # as fast as allowed
            # ... where the per-axis clip turns the vector
            cos = a[1:] @ Un[1:] / np.linalg.norm(a[1:]) / np.linalg.norm(Un[1:])
            assert cos < 1 - 1e-9 or np.count_nonzero(np.abs(Un[1:]) > lim) == 0
    inside = np.array([-5.9, 0.3, -0.2, 0.9, 2.0, -2.9])  # inside the limits: the seed's law
    assert np.array_equal(command_limits(inside, vec), inside)
    assert np.array_equal(command_limits(inside, ax), inside)


def test_rate_limit_shape_is_a_checked_scenario_key(tmp_path):
    from vtrack import config as scn

    table, _ = scn.load_table("leader-follow")
    assert scn.load("leader-follow").controller.rate_limit_shape == "axis"  # as before
    table["controller"]["rate_limit_shape"] = "vector"
    p = tmp_path / "v.toml"
    p.write_text(scn.dumps(table))
    assert Gains.from_scenario(scn.load(str(p))).rate_limit_vector is True
    table["controller"]["rate_limit_shape"] = "diagonal"
    p.write_text(scn.dumps(table))
    with pytest.raises(scn.ScenarioError):
        scn.load(str(p))


def _start(seed: int, shape: str, path):
    """bench/standard_link.py's perturbed start ``seed`` (±0.3 m, ±0.02 rad), with the
    rate-limit shape given."""
    from vtrack import config as scn

    rng = np.random.default_rng(seed)
    table, _ = scn.load_table("leader-follow")
    v = table["vehicle"]
    table["seed"] = seed
    v["initial_position_m"] = [float(x) for x in np.array(v["initial_position_m"]) +
                               rng.uniform(-0.3, 0.3, 3)]
    v["initial_rpy_rad"] = [float(x) for x in np.array(v["initial_rpy_rad"]) +
                            rng.uniform(-0.02, 0.02, 3)]
    table["controller"]["rate_limit_shape"] = shape
    path.write_text(scn.dumps(table))
    return path


@pytest.mark.slow
def test_start_3_keeps_the_pattern_in_view_with_the_vector_limit(tmp_path):
    """Lockstep (deterministic), 3.6 s: start 3 engages at 1.2 s with every command at its
    limit; with the vector limit the pattern is measured in every 0.1 s of the transient
    and the rotation error has closed by 3.5 s (clipped per axis, the view left the
    pattern at 1.3 s and found it again by luck: docs/REAL_DRONE.md)."""
    from vtrack.logs.reader import load

    sc = _start(3, "vector", tmp_path / "s3.toml")
    out = tmp_path / "run"
    r = subprocess.run(PY + ["run", str(sc), "--duration", "3.6", "--out", str(out),
                             "--no-progress", "--no-report"], env=ENV, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    states = [o for _t, o in load(out / "flight.mcap", ["/companion/state"])["/companion/state"]]
    following = [s for s in states if s["mode"] == "following"]
    assert following and following[0]["t"] < 1.3, [s["mode"] for s in states[:15]]
    ok = [(s["t"], s["vision_ok"]) for s in states if s["t"] >= following[0]["t"]]
    gained = [b[1] - a[1] for a, b in zip(ok, ok[1:])]
    assert min(gained) >= 2, gained  # ≥ 2 of the 3 frames of every 0.1 s measured
    assert all(s["mode"] == "following" for s in states if s["t"] >= following[0]["t"])
    last = states[-1]
    assert np.linalg.norm(last["e_theta"]) < 0.1, last["e_theta"]  # was 1.57 rad
    assert abs(last["xbar_h"][2]) < 0.15, last["xbar_h"]  # was −0.52 (5 m below d*)
    summ = json.loads((out / "summary.json").read_text())
    assert summ["diverged"] is False
