"""The fidelity ladder for trajectory tracking (Appendix I), measured from ground truth.

    python bench/ladder_track.py [--duration 60] [--rungs model,vision,sitl]
                                 [--scenario track-circle|track-circle-ff] [--sequence RUN_DIR]

Rungs: ``model`` (one process, ideal features, (104) exactly at 1 kHz, the desired
trajectory the analytic circle), ``vision`` (the same, R̄ and x̄_h from rendered JPEG
frames at 30 Hz through GroundVision against the survey F*, the estimator between
frames, R̄_d and x̄_dh from the desired poses rendered and measured the same way) and
``sitl`` (``sitl run record-circle`` flies the path with the vehicle's own position
controller and records it; ``sitl run track-circle --sequence`` then tracks that recording
from vision only, vehicle and companion as separate processes in lockstep).
Figures: RMS and max of ‖x_IF − x_IF_d(t)‖ (m) and RMS of the camera's orientation error
against the desired camera (rad), from 20 s after the tracker engaged.  Target (issue 7):
the SITL rung within 1.5x of the model rung in position.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401
import numpy as np

from vtrack import config as scenario


def model_like(vision: bool, duration: float, name: str = "track-circle"):
    from vtrack.ladder.model_tracking import run_track_model

    sc = scenario.load(name)
    t0 = time.perf_counter()
    log = run_track_model(sc, duration, vision=vision)
    wall = time.perf_counter() - t0
    late = log.t >= 20.0
    pos = np.linalg.norm(log.x_F - log.x_d, axis=1)[late]
    ori = np.linalg.norm(log.e_theta, axis=1)[late]
    return pos, ori, wall, None


def sitl(duration: float, name: str = "track-circle", sequence: str | None = None):
    out = Path(tempfile.mkdtemp(prefix="vtrack-ladder-track-"))
    t0 = time.perf_counter()
    py = [sys.executable, "-m", "vtrack.cli", "run"]
    rec = Path(sequence) if sequence else out / "record"
    if not sequence:
        subprocess.run(py + ["record-circle", "--duration", f"{duration + 5:g}", "--out",
                             str(rec), "--no-progress", "--no-report"], check=True,
                       capture_output=True)
    subprocess.run(py + [name, "--duration", f"{duration:g}", "--sequence",
                         str(rec), "--out", str(out / "track"), "--no-progress"],
                   check=True, capture_output=True)
    wall = time.perf_counter() - t0
    from vtrack.logs.reader import load
    from vtrack.ladder.summary import track_errors

    s = json.loads((out / "track" / "summary.json").read_text())
    t_eng = s["tracking"]["engaged_at_s"]
    cur = [o for _t, o in load(out / "track" / "flight.mcap", ["/truth"])["/truth"]]
    des = [o for _t, o in load(rec / "flight.mcap", ["/truth"])["/truth"]]
    t, pos, ori = track_errors(cur, des, t_eng)
    late = t - t_eng >= 20.0
    return pos[late], ori[late], wall, {"run": str(out), "engaged_at_s": t_eng,
                                         "rtf": s["real_time_factor"],
                                         "vision": s["vision"], "frames": s["frames"]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rungs", default="model,vision,sitl")
    ap.add_argument("--scenario", default="track-circle",
                    help="track-circle (the seed's law) or track-circle-ff (issue 15)")
    ap.add_argument("--sequence", default=None,
                    help="SITL rung: track this recorded run folder instead of recording one")
    a = ap.parse_args()
    print(f"command: python bench/ladder_track.py --duration {a.duration:g} --rungs {a.rungs}"
          f" --scenario {a.scenario}" + (f" --sequence {a.sequence}" if a.sequence else ""))
    res = {}
    for rung in a.rungs.split(","):
        pos, ori, wall, extra = sitl(a.duration, a.scenario, a.sequence) if rung == "sitl" \
            else model_like(rung == "vision", a.duration, a.scenario)
        res[rung] = (float(np.sqrt(np.mean(pos ** 2))), float(pos.max()),
                     float(np.sqrt(np.mean(ori ** 2))))
        print(f"{rung:6s} rung ({a.duration:g} s, figures from 20 s after engaging): "
              f"‖x − x_d‖ RMS {res[rung][0]:.3f} m, max {res[rung][1]:.3f} m; camera "
              f"orientation RMS {res[rung][2]:.4f} rad; wall {wall:.0f} s"
              + (f"; {extra}" if extra else ""), flush=True)
    if "model" in res:
        for rung in ("vision", "sitl"):
            if rung in res:
                print(f"{rung} / model position RMS = {res[rung][0] / res['model'][0]:.2f}"
                      + (" (target <= 1.5)" if rung == "sitl" else ""))


if __name__ == "__main__":
    main()
