"""``sitl sweep``: many ``sitl run`` flights at once — seeds times settings — scored into
one table and one figure.

    sitl sweep SCENARIO --seeds K [--set key=v1,v2 ...] [--jobs J] [--out DIR]
               [--duration S] [--scheduler ADDRESS]

Each grid point is one ``sitl run`` (vehicle and companion as separate processes, in
lockstep) into its own run folder ``DIR/<setting>/seed<k>``.  A seed perturbs the start as
the ladder does (:func:`perturbed_table`: ±0.3 m, ±0.02 rad, and the sensor noise through
``seed``); ``--set controller.kp=10,20`` sweeps a scenario key (dotted path into the TOML,
values parsed as TOML scalars), several ``--set`` make a product grid.  Output:
``sweep.csv`` (one row per run), ``sweep.md`` (per setting: runs, converged, position and
orientation RMS median/max), ``sweep.png`` (position-error distribution per setting).

Where the runs execute: locally a pool of ``--jobs`` workers, each running one
``sitl run`` subprocess at a time (the work is in the subprocesses, so the pool's workers
are threads); with ``--scheduler tcp://host:8786``, on a Dask distributed cluster (the
optional extra ``vtrack[fleet]``; each worker needs vtrack installed and writes into the
same ``--out``, a shared folder).  Dask rather than Ray: the job is "run a command, return
a small dict", which Dask's futures do with a pure-Python install and a local cluster that
starts in about a second; Ray brings a large native runtime for features this does not
use.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["perturbed_table", "parse_sets", "grid", "run_one", "main", "PERTURB_M",
           "PERTURB_RAD"]

PERTURB_M = 0.3  # ± per axis, m: the ladder's perturbed starts
PERTURB_RAD = 0.02  # ± per roll, pitch, yaw, rad


def perturbed_table(table: dict, seed: int, pos_m: float = PERTURB_M,
                    rpy_rad: float = PERTURB_RAD) -> dict:
    """A copy of a scenario table whose start is perturbed as the ladder does: uniform
    ±``pos_m`` on each axis of ``vehicle.initial_position_m`` and ±``rpy_rad`` on
    ``vehicle.initial_rpy_rad``, from ``numpy.random.default_rng(seed)``; ``seed`` set too
    (sensor noise).  The same draw as bench/ladder_leader_follow.py's ``perturbed``."""
    t = json.loads(json.dumps(table))  # deep copy of plain TOML data
    rng = np.random.default_rng(seed)
    v = t.setdefault("vehicle", {})
    from vtrack import config

    base = config.parse(table)
    v["initial_position_m"] = [float(x) for x in np.array(base.vehicle.initial_position_m) +
                               rng.uniform(-pos_m, pos_m, 3)]
    v["initial_rpy_rad"] = [float(x) for x in np.array(base.vehicle.initial_rpy_rad) +
                            rng.uniform(-rpy_rad, rpy_rad, 3)]
    t["seed"] = int(seed)
    return t


def _toml_scalar(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def parse_sets(sets: list[str]) -> list[tuple[str, list]]:
    """``["controller.kp=10,20"]`` → ``[("controller.kp", [10, 20])]``."""
    out = []
    for s in sets:
        key, sep, vals = s.partition("=")
        if not sep or not key or not vals:
            raise ValueError(f"--set {s!r}: expected KEY=V1[,V2...]")
        out.append((key.strip(), [_toml_scalar(v.strip()) for v in vals.split(",")]))
    return out


def _set_key(table: dict, dotted: str, value) -> None:
    parts = dotted.split(".")
    node = table
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ValueError(f"--set {dotted}: {p!r} is not a table")
    node[parts[-1]] = value


@dataclass(frozen=True)
class Job:
    setting: str  # "controller.kp=10 body_rate=1" or "default"
    seed: int
    scenario_toml: str  # the effective scenario, TOML text
    out: str  # its run folder
    duration: float | None
    realtime: bool = False  # sitl run --realtime instead of lockstep


def grid(table: dict, seeds: int, sets: list[tuple[str, list]], out: Path,
         duration: float | None, realtime: bool = False) -> list[Job]:
    """Every setting × seed, each with its effective scenario (validated here, so a bad
    ``--set`` fails before any flight)."""
    from vtrack import config

    jobs = []
    keys = [k for k, _ in sets]
    for combo in itertools.product(*[v for _, v in sets]) if sets else [()]:
        setting = " ".join(f"{k}={v}" for k, v in zip(keys, combo)) or "default"
        folder = "_".join(f"{k.split('.')[-1]}-{v}" for k, v in zip(keys, combo)) or "default"
        for seed in range(seeds):
            t = json.loads(json.dumps(table))
            for k, v in zip(keys, combo):
                _set_key(t, k, v)
            t = perturbed_table(t, seed)
            config.parse(t, f"--set {setting}")
            jobs.append(Job(setting, seed, config.dumps(t), str(out / folder / f"seed{seed}"),
                            duration, realtime))
    return jobs


def run_one(job: Job) -> dict:
    """One ``sitl run`` of a job; its row of the table (from the run's summary.json)."""
    Path(job.out).mkdir(parents=True, exist_ok=True)
    scen = Path(job.out) / "sweep-scenario.toml"
    scen.write_text(job.scenario_toml)
    cmd = [sys.executable, "-m", "vtrack.cli", "run", str(scen), "--out", job.out,
           "--no-progress", "--no-report"]
    if job.duration is not None:
        cmd += ["--duration", f"{job.duration:g}"]
    if job.realtime:
        cmd.append("--realtime")
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row = {"setting": job.setting, "seed": job.seed, "run": job.out, "exit": r.returncode,
           "wall_s": round(wall, 2)}
    try:
        s = json.loads((Path(job.out) / "summary.json").read_text())
    except (OSError, ValueError):
        row["error"] = (r.stderr.strip().splitlines() or ["no summary.json"])[-1][:200]
        return row
    tr = s.get("tracking") or {}
    lat = (s.get("vision") or {}).get("exposure_to_command_ms") or {}
    row.update({"latency_p50_ms": lat.get("p50"), "latency_p99_ms": lat.get("p99")})
    row.update({"sim_time_s": s.get("sim_time_s"), "rtf": s.get("real_time_factor"),
                "diverged": bool(s.get("diverged")),
                "position_rms_m": tr.get("position_error_rms_m"),
                "position_max_m": tr.get("position_error_max_m"),
                "orientation_rms_rad": tr.get("orientation_error_rms_rad")})
    eff = s.get("effort") or {}
    if eff.get("any_torque_at_limit_fraction") is not None:
        row["effort_at_limit"] = eff["any_torque_at_limit_fraction"]
    return row


def _run_local(jobs, n_jobs):
    with ThreadPoolExecutor(max_workers=max(1, n_jobs)) as pool:
        yield from pool.map(run_one, jobs)


def _run_dask(jobs, address):
    try:
        from distributed import Client
    except ImportError:
        raise SystemExit("sitl sweep: --scheduler needs Dask: pip install 'vtrack[fleet]'")
    with Client(address) as client:
        futs = client.map(run_one, jobs, pure=False)
        yield from client.gather(futs)


COLUMNS = ["setting", "seed", "exit", "diverged", "position_rms_m", "position_max_m",
           "orientation_rms_rad", "effort_at_limit", "latency_p50_ms", "latency_p99_ms", "rtf",
           "sim_time_s", "wall_s", "run",
           "error"]


def write_outputs(rows: list[dict], out: Path, title: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    md = [f"# {title}", "", "| setting | runs | converged | position RMS median / max (m) | "
          "orientation RMS median (rad) | failed to run |", "|---|---|---|---|---|---|"]
    data = []
    for st in settings:
        rs = [r for r in rows if r["setting"] == st]
        ok = [r for r in rs if r.get("position_rms_m") is not None]
        conv = [r for r in ok if not r.get("diverged")]
        pos = [r["position_rms_m"] for r in ok]
        ori = [r["orientation_rms_rad"] for r in ok if r.get("orientation_rms_rad") is not None]
        data.append(pos)
        md.append(f"| {st} | {len(rs)} | {len(conv)} | "
                  + (f"{np.median(pos):.3f} / {np.max(pos):.3f}" if pos else "–") + " | "
                  + (f"{np.median(ori):.4f}" if ori else "–") + f" | {len(rs) - len(ok)} |")
    (out / "sweep.md").write_text("\n".join(md) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(5, 1.4 * len(settings) + 2), 4))
    pos_data = [d if d else [np.nan] for d in data]
    ax.boxplot(pos_data, showfliers=True)
    for i, d in enumerate(data, start=1):
        ax.plot(np.full(len(d), i) + np.linspace(-0.08, 0.08, len(d)), d, "o", ms=4,
                alpha=0.6)
    ax.set_xticks(range(1, len(settings) + 1), settings, rotation=15, fontsize=8)
    ax.set_ylabel("position error RMS (m), scoring window")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=110)
    plt.close(fig)


def build_parser(prog="sitl sweep") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="a shipped scenario name or a TOML path")
    ap.add_argument("--seeds", type=int, default=4, help="perturbed starts per setting (default 4)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2",
                    help="sweep a scenario key (dotted), e.g. controller.kp=10,20; repeat "
                         "for a product grid")
    ap.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2),
                    help="runs at once, locally (default: half the cores; each run is two "
                         "processes)")
    ap.add_argument("--duration", type=float, help="simulated seconds per run (default: "
                    "the scenario's)")
    ap.add_argument("--out", metavar="DIR", help="sweep folder (default runs/sweep-<scenario>-<time>)")
    ap.add_argument("--realtime", action="store_true",
                    help="fly each run against the wall clock (sitl run --realtime); run "
                         "them one at a time (--jobs 1) so they keep up")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="a Dask scheduler (tcp://host:8786) to run on instead of locally")
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from vtrack import config

    if a.seeds < 1 or a.jobs < 1:
        print("sitl sweep: --seeds and --jobs must be at least 1", file=sys.stderr)
        return 2
    try:
        table, src = config.load_table(a.scenario)
        sets = parse_sets(a.set)
        sc = config.parse(table, str(src))
        out = Path(a.out or f"runs/sweep-{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
        jobs = grid(table, a.seeds, sets, out, a.duration, a.realtime)
    except (config.ScenarioError, ValueError) as e:
        print(f"sitl sweep: {e}", file=sys.stderr)
        return 2
    where = f"on {a.scheduler}" if a.scheduler else f"{a.jobs} at a time"
    print(f"sitl sweep: {len(jobs)} runs of {sc.name} ({where}) into {out}", file=sys.stderr)
    t0 = time.perf_counter()
    rows = []
    runner = _run_dask(jobs, a.scheduler) if a.scheduler else _run_local(jobs, a.jobs)
    for row in runner:
        rows.append(row)
        status = ("DIVERGED" if row.get("diverged") else "ok") if "error" not in row \
            else f"failed: {row['error']}"
        pos = row.get("position_rms_m")
        print(f"sitl sweep: [{len(rows)}/{len(jobs)}] {row['setting']} seed {row['seed']}: "
              + (f"position RMS {pos:.3f} m, " if pos is not None else "") + status,
              file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    write_outputs(rows, out, f"sitl sweep {sc.name}: {a.seeds} seeds per setting")
    (out / "sweep.json").write_text(json.dumps({"wall_time_s": wall, "jobs": a.jobs,
                                                "scheduler": a.scheduler, "runs": rows},
                                               indent=2))
    failed = sum("error" in r for r in rows)
    print(f"sitl sweep: {len(rows)} runs in {wall:.1f} s; {failed} failed to run; "
          f"{out / 'sweep.md'}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
