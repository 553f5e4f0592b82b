"""``sitl sweep``: the grid, its perturbed starts, the table and figure; real runs locally
and on a Dask local cluster (slow)."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from vtrack import config
from vtrack.ladder.sweep import Job, grid, parse_sets, perturbed_table, run_one, write_outputs


def test_parse_sets_reads_toml_scalars():
    assert parse_sets(["controller.kp=10,20.5", "run.vehicle_start=air"]) == [
        ("controller.kp", [10, 20.5]), ("run.vehicle_start", ["air"])]
    with pytest.raises(ValueError, match="KEY=V1"):
        parse_sets(["controller.kp"])


def test_the_grid_is_settings_times_seeds_with_the_ladders_perturbed_starts(tmp_path):
    table, _ = config.load_table("leader-follow")
    jobs = grid(table, 3, parse_sets(["controller.kp=10,20"]), tmp_path, 2.0)
    assert [(j.setting, j.seed) for j in jobs] == [
        (f"controller.kp={k}", s) for k in (10, 20) for s in range(3)]
    scs = [config.parse(__import__("tomllib").loads(j.scenario_toml)) for j in jobs]
    assert [sc.controller.kp for sc in scs] == [10] * 3 + [20] * 3
    starts = [tuple(sc.vehicle.initial_position_m) for sc in scs]
    assert len(set(starts[:3])) == 3 and starts[:3] == starts[3:]  # seed k: same start
    base = np.array(config.load("leader-follow").vehicle.initial_position_m)
    rng = np.random.default_rng(1)  # the draw bench/ladder_leader_follow.py makes
    np.testing.assert_allclose(starts[1], base + rng.uniform(-0.3, 0.3, 3))
    assert len({j.out for j in jobs}) == 6


def test_a_bad_setting_fails_before_any_flight(tmp_path):
    table, _ = config.load_table("leader-follow")
    with pytest.raises(config.ScenarioError, match="kp"):
        grid(table, 1, parse_sets(["controller.kp=-1"]), tmp_path, None)


def test_perturbed_table_leaves_the_original_alone():
    table, _ = config.load_table("leader-follow")
    before = json.dumps(table, sort_keys=True)
    t = perturbed_table(table, 4)
    assert json.dumps(table, sort_keys=True) == before and t["seed"] == 4


def test_outputs_table_markdown_and_figure(tmp_path):
    rows = [{"setting": "a", "seed": s, "exit": 0, "diverged": s == 2, "position_rms_m": 0.5 + s,
             "orientation_rms_rad": 0.01, "run": f"r{s}", "wall_s": 1.0} for s in range(3)]
    rows.append({"setting": "b", "seed": 0, "exit": 1, "run": "x", "error": "boom"})
    write_outputs(rows, tmp_path, "t")
    with open(tmp_path / "sweep.csv") as f:
        got = list(csv.DictReader(f))
    assert [r["setting"] for r in got] == ["a", "a", "a", "b"] and got[3]["error"] == "boom"
    md = (tmp_path / "sweep.md").read_text()
    assert "| a | 3 | 2 | 1.500 / 2.500 | 0.0100 | 0 |" in md
    assert "| b | 1 | 0 | – | – | 1 |" in md
    assert (tmp_path / "sweep.png").stat().st_size > 5000


@pytest.mark.slow
def test_a_real_sweep_runs_each_point_into_its_own_folder(tmp_path):
    out = tmp_path / "sw"
    r = subprocess.run([sys.executable, "-m", "vtrack.cli", "sweep", "leader-follow",
                        "--seeds", "2", "--duration", "2", "--jobs", "2", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 2 and {row["seed"] for row in rows} == {"0", "1"}
    for row in rows:
        s = json.loads(open(f"{row['run']}/summary.json").read())
        assert s["seed"] == int(row["seed"]) and s["sim_time_s"] >= 1.9
    assert (out / "sweep.png").is_file() and (out / "sweep.md").is_file()


@pytest.mark.slow
def test_runs_on_a_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    table, _ = config.load_table("leader-follow")
    jobs = grid(table, 1, [], tmp_path, 1.0)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster, \
            distributed.Client(cluster) as client:
        rows = client.gather(client.map(run_one, jobs, pure=False))
    assert rows[0]["exit"] == 0 and rows[0]["sim_time_s"] >= 0.9, rows
    assert isinstance(jobs[0], Job)
