"""Recorder SIGKILL: how much of a killed recorder's flight.mcap the project's reader
recovers (issue 13: ≥ 99 % of the messages, 20/20), and what the chunk-period bound costs.

    python bench/recorder_kill.py                      # 20 kills + the cost table
    python bench/recorder_kill.py --trials 5 --no-cost
    python bench/recorder_kill.py --chunk-period none  # the size-only chunks of before
    python bench/recorder_kill.py --profile telemetry  # no camera: the bound matters most

Each trial starts a child process that drives a real ``FlightRecorder`` with a synthetic
stream at the rates of a real leader-follow log (/tmp/eff/base30, 30 s): per second of
sim time 2214 MAVLink packets out (real pymavlink packets with changing fields), 500 in,
250 clock ticks, 30 JPEG frames 640×480 (≈ 45 KB, with their metadata), 50 truth and
10 companion-state samples, sim-time stamped, paced at ``--speed`` × real time.  After
each recorder call the child writes (messages handed, newest log time) into a shared
mmap'ed file, which survives its death.  The parent SIGKILLs it when sim time reaches a
random moment in [--kill-min, --kill-max] s (default the second half of a 60 s
scenario flight), then reads flight.mcap with
``vtrack.logs.reader.messages`` and prints: messages handed / recovered, the fraction,
and the sim time lost (newest log time handed − newest recovered).

The cost table writes the same stream in-process (not paced) with each chunk period
(``--cost-log`` re-records a real log's messages instead) and gives file size, chunks,
the CPU time of the recorder calls and the recorder's own wall time (``busy_s``).
"""

from __future__ import annotations

import argparse
import mmap
import os
import random
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: F401  (puts the repository on sys.path)

os.environ.setdefault("MAVLINK20", "1")

from vtrack.logs.recorder import CHUNK_PERIOD_S  # noqa: E402

PHYSICS_HZ = 250
OUT_PER_S, IN_PER_S, FPS, TRUTH_HZ, STATE_HZ = 2214, 500, 30, 50, 10
COUNTER = struct.Struct("<qq")  # messages handed, newest log time handed (ns)


# ---------------------------------------------------------------- the stream
def _packets(seed=1, seconds=4):
    """``seconds`` of MAVLink (distinct packets: the pool must not repeat within a chunk,
    or zstd would find the repeats), in the mix of the real log: ODOMETRY and the gimbal's
    attitude status at 1 kHz, ATTITUDE, ATTITUDE_QUATERNION, HIGHRES_IMU at 50 Hz,
    LOCAL_POSITION_NED at 30 Hz, heartbeats; in: SET_ATTITUDE_TARGET and
    GIMBAL_MANAGER_SET_ATTITUDE at 250 Hz each.  Fields change packet to packet."""
    from vtrack.wire.mav import Codec, mavlink

    rng = random.Random(seed)
    veh, gim, comp = Codec(1, 1), Codec(1, 154), Codec(1, 191)
    kinds = []
    for _ in range(seconds):
        one = (["odo"] * 1000 + ["gim"] * 1000 + ["att"] * 50 + ["attq"] * 50 + ["imu"] * 50
               + ["lpos"] * 30 + ["hb"] * (OUT_PER_S - 2180))
        rng.shuffle(one)
        kinds += one
    nan = float("nan")
    out, inn = [], []
    for k, kind in enumerate(kinds):
        us = int(k * 1e6 / OUT_PER_S)
        r = [rng.uniform(-1, 1) for _ in range(9)]
        if kind == "odo":
            out.append(veh.pack(mavlink.MAVLink_odometry_message(
                us, 1, 8, *r[:3], [1.0, r[0] * .01, r[1] * .01, r[2] * .01], *r[3:9],
                [nan] * 21, [nan] * 21, 0, 0, 100)))
        elif kind == "gim":
            out.append(gim.pack(mavlink.MAVLink_gimbal_device_attitude_status_message(
                0, 0, us // 1000, 0, [1.0, r[0] * .1, r[1] * .1, 0.0], *r[2:5], 0)))
        elif kind == "att":
            out.append(veh.pack(mavlink.MAVLink_attitude_message(us // 1000, *r[:6])))
        elif kind == "attq":
            out.append(veh.pack(mavlink.MAVLink_attitude_quaternion_message(
                us // 1000, 1.0, r[0] * .01, r[1] * .01, r[2] * .01, *r[3:6], [0.0] * 4)))
        elif kind == "imu":
            out.append(veh.pack(mavlink.MAVLink_highres_imu_message(
                us, *r, 1013.0 + r[0], 0.1, 0.0, 25.0, 0x1FFF, 0)))
        elif kind == "lpos":
            out.append(veh.pack(mavlink.MAVLink_local_position_ned_message(us // 1000,
                                                                           *r[:6])))
        else:
            out.append(veh.pack(mavlink.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3)))
    for k in range(IN_PER_S * seconds):
        r = [rng.uniform(-1, 1) for _ in range(4)]
        inn.append(comp.pack(
            mavlink.MAVLink_set_attitude_target_message(k * 4, 1, 1, 7, [1.0, 0, 0, 0],
                                                        *r[:3], 0.5 + 0.1 * r[3])
            if k % 2 == 0 else
            mavlink.MAVLink_gimbal_manager_set_attitude_message(
                1, 154, 0, 0, [nan] * 4, r[0], r[1], nan)))
    return out, inn


def _jpegs(n=FPS, seed=2):
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:480, 0:640]
    base = (80 + 60 * np.sin(xx / 90.0) * np.cos(yy / 70.0)).astype(np.float32)
    out = []
    for k in range(n):
        img = base + rng.normal(0, 2.8, base.shape).astype(np.float32)
        cx, cy = 320 + int(100 * np.cos(k / 5)), 240 + int(60 * np.sin(k / 5))
        img[cy - 60:cy + 60, cx - 80:cx + 80] = 230
        for j in range(8):
            cv2.circle(img, (cx - 60 + 17 * j, cy + (20 if j % 2 else -20)), 7, 20, -1)
        _ok, buf = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8),
                               [cv2.IMWRITE_JPEG_QUALITY, 90])
        out.append(buf.tobytes())
    return out


def stream(profile="leader-follow"):
    """Yields (kind, t_s, payload) forever, in the companion's order, per physics step."""
    out, inn = _packets()
    frames = _jpegs() if profile == "leader-follow" else []
    truth = {"x_IF_I": [0.0, -10.0, -5.5], "R_I_F": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
             "v_IF_F": [0.0] * 3, "w_IF_F": [0.0] * 3, "pan": 0.0, "tilt": 0.0,
             "pan_rate": 0.0, "tilt_rate": 0.0, "u1": -14.7, "tau": [0.0] * 3,
             "armed": True, "mode": "OFFBOARD", "on_ground": False,
             "x_IL_I": [0.0, 0.0, -0.5], "R_I_L": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
             "v_IL_I": [0.5, 0.0, 0.0]}
    rng = random.Random(3)
    k = io = ii = nf = 0
    acc_out = acc_in = 0.0
    while True:
        t = k / PHYSICS_HZ
        if k % (PHYSICS_HZ // TRUTH_HZ) == 0:
            d = {kk: ([x + rng.gauss(0, 1e-3) for x in v] if isinstance(v, list)
                      else v + rng.gauss(0, 1e-3) if isinstance(v, float) else v)
                 for kk, v in truth.items()}
            yield "truth", t, {"t": t, **d}
        acc_out += OUT_PER_S / PHYSICS_HZ
        while acc_out >= 1:
            acc_out -= 1
            yield "out", t, out[io % len(out)]
            io += 1
        while frames and nf / FPS <= t + 1e-9:
            n, nf = nf, nf + 1
            meta = (b'{"seq":%d,"t_exposure_s":%.6f,"width":640,"height":480,"fx":500.0,'
                    b'"fy":500.0,"cx":319.5,"cy":239.5,"pan_rad":%.6f,"tilt_rad":%.6f,'
                    b'"encoding":"jpeg","channels":1,"jpeg_quality":90}'
                    % (n, n / FPS, rng.gauss(0, .1), rng.gauss(0, .1)))
            yield "frame", n / FPS, (frames[n % len(frames)], meta)
        yield "clock", t, {"step": k, "t_ns": int(round(t * 1e9)), "frames": 0}
        acc_in += IN_PER_S / PHYSICS_HZ
        while acc_in >= 1:
            acc_in -= 1
            yield "in", t, inn[ii % len(inn)]
            ii += 1
        if k % (PHYSICS_HZ // STATE_HZ) == 0:
            yield "state", t, {"mode": "following", "t": t, "vision_ok": True,
                               "xh": [rng.gauss(0, .05) for _ in range(3)],
                               "e_theta": [rng.gauss(0, .01) for _ in range(3)]}
        k += 1


def feed(rec, kind, t, payload) -> int:
    """Hands one event to the recorder; the number of MCAP messages it makes."""
    if kind == "out" or kind == "in":
        rec.mavlink(kind, t, payload)
    elif kind == "frame":
        rec.frame(t, *payload)
        return 2
    elif kind == "truth":
        rec.json("/truth", t, payload)
    elif kind == "clock":
        rec.json("/clock", t, payload)
    else:
        rec.json("/companion/state", t, payload)
    return 1


def _period(s):
    return None if s in ("none", "None", "") else float(s)


# ---------------------------------------------------------------- child
def child(folder, speed, profile, period):
    from vtrack.logs.recorder import FlightRecorder

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "handed.bin", "wb") as f:
        f.write(bytes(COUNTER.size))
    fd = os.open(folder / "handed.bin", os.O_RDWR)
    mm = mmap.mmap(fd, COUNTER.size)
    gen = stream(profile)
    rec = FlightRecorder(folder, metadata={"scenario": "leader-follow", "bench": "kill"},
                         chunk_period_s=period, threaded=True)  # as the companion's
    n, t_max = 0, 0
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    w0 = time.perf_counter()
    for kind, t, payload in gen:
        n += feed(rec, kind, t, payload)
        t_max = max(t_max, int(round(t * 1e9)))
        COUNTER.pack_into(mm, 0, n, t_max)
        ahead = t / speed - (time.perf_counter() - w0)
        if ahead > 0.002:
            time.sleep(ahead)


# ---------------------------------------------------------------- trials
def trial(i, root, args, rng):
    from vtrack.logs.reader import RecoveredLogWarning, messages

    folder = Path(root) / f"trial{i:02d}"
    t_kill = rng.uniform(args.kill_min, args.kill_max)
    p = subprocess.Popen([sys.executable, __file__, "--child", str(folder),
                          "--speed", str(args.speed), "--profile", args.profile,
                          "--chunk-period", str(args.chunk_period)],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    fd = os.open(folder / "handed.bin", os.O_RDONLY)
    mm = mmap.mmap(fd, COUNTER.size, prot=mmap.PROT_READ)
    while COUNTER.unpack_from(mm, 0)[1] < t_kill * 1e9:
        if p.poll() is not None:
            raise RuntimeError(f"trial {i}: the child died by itself ({p.returncode})")
        time.sleep(0.0005)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    handed, t_handed_ns = COUNTER.unpack_from(mm, 0)
    mm.close()
    os.close(fd)
    recovered, t_rec = 0, None
    with warnings.catch_warnings(record=True) as ws:
        warnings.simplefilter("always")
        for _topic, t, _obj in messages(folder / "flight.mcap"):
            recovered += 1
            t_rec = t if t_rec is None else max(t_rec, t)
    rw = [w for w in ws if issubclass(w.category, RecoveredLogWarning)]
    st = rw[0].message.status if rw else None
    lost_s = t_handed_ns * 1e-9 - (t_rec if t_rec is not None else 0.0)
    return {"i": i, "t_kill": t_handed_ns * 1e-9, "handed": handed, "recovered": recovered,
            "frac": recovered / handed if handed else 1.0, "lost_s": lost_s,
            "size": (folder / "flight.mcap").stat().st_size, "warned": len(rw),
            "tail": "complete" if st is None else (
                f"partial {st.partial} {st.partial_bytes}/{st.partial_length} B"
                if st.partial else "between records" if not st.zero_tail else "zero tail")}


def _from_log(path):
    """The messages of a real log as recorder calls: (kind, t_s, payload)."""
    import json

    from vtrack.logs.reader import messages

    image = None
    for topic, t, obj in messages(path):
        if topic.startswith("/mavlink/"):
            yield topic.rsplit("/", 1)[1], t, obj["raw"]
        elif topic == "/camera/image":
            image = obj["raw"]
        elif topic == "/camera/meta":
            yield "frame", t, (image, json.dumps(obj, separators=(",", ":")).encode())
        else:
            obj.pop("raw", None)
            yield topic, t, obj


def _feed_any(rec, kind, t, payload):
    if kind.startswith("/"):
        rec.json(kind, t, payload)
        return 1
    return feed(rec, kind, t, payload)


def cost(args):
    """File size and write cost of each chunk period on the same stream; CPU time
    (process_time around each recorder call and close(): steadier than wall time on a
    shared machine) and the recorder's own wall time (busy_s + close)."""
    from vtrack.logs.recorder import FlightRecorder

    periods = [None, 0.5, 0.25, 0.1]
    if args.cost_log:
        events = list(_from_log(args.cost_log))
        source = f"the messages of {args.cost_log}"
    else:
        gen, events = stream(args.profile), []
        for ev in gen:
            if ev[1] >= args.cost_s:
                break
            events.append(ev)
        source = f"{args.cost_s:.0f} s of the synthetic {args.profile} stream"
    res = {p: [] for p in periods}
    cpu = time.process_time
    with tempfile.TemporaryDirectory() as d:
        for rep in range(args.cost_reps):
            for per in periods:
                folder = Path(d) / f"c{rep}_{per}"
                rec = FlightRecorder(folder, metadata={"bench": "cost"}, chunk_period_s=per)
                n, c = 0, 0.0
                for kind, t, payload in events:
                    c0 = cpu()
                    n += _feed_any(rec, kind, t, payload)
                    c += cpu() - c0
                c0, w0 = cpu(), time.perf_counter()
                rec.close()
                c += cpu() - c0
                wall = rec.busy_s + time.perf_counter() - w0
                res[per].append((c, wall, (folder / "flight.mcap").stat().st_size, rec.chunks))
                shutil.rmtree(folder, ignore_errors=True)
    sim_s = max(ev[1] for ev in events) - min(ev[1] for ev in events)
    base_c = statistics.median(r[0] for r in res[None])
    base_b = res[None][0][2]
    print(f"\ncost: {source} ({sim_s:.1f} s of sim time, {n} messages); medians of "
          f"{args.cost_reps}")
    print(f"{'chunk period':>14} {'chunks':>7} {'s/chunk':>8} {'flight.mcap':>13} "
          f"{'size':>8} {'CPU':>8} {'CPU':>7} {'wall':>8}")
    for per in periods:
        c = statistics.median(r[0] for r in res[per])
        w = statistics.median(r[1] for r in res[per])
        b, ch = res[per][0][2], res[per][0][3]
        name = "size only" if per is None else f"{per:g} s"
        print(f"{name:>14} {ch:7d} {sim_s / ch:8.3f} {b / 1e6:10.2f} MB "
              f"{100 * (b / base_b - 1):+7.2f}% {c:7.3f}s {100 * (c / base_c - 1):+6.1f}% "
              f"{w:7.3f}s")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--speed", type=float, default=10.0,
                    help="child pace, × real time (the child may be slower on a busy machine)")
    ap.add_argument("--kill-min", type=float, default=30.0, help="s of sim time")
    ap.add_argument("--kill-max", type=float, default=60.0, help="s of sim time")
    ap.add_argument("--profile", choices=["leader-follow", "telemetry"], default="leader-follow")
    ap.add_argument("--chunk-period", default=str(CHUNK_PERIOD_S),
                    help="the recorder's chunk_period_s (s), or 'none' for size-only chunks")
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--target", type=float, default=0.99)
    ap.add_argument("--no-cost", action="store_true")
    ap.add_argument("--cost-s", type=float, default=60.0)
    ap.add_argument("--cost-reps", type=int, default=3)
    ap.add_argument("--cost-log", help="measure the cost on a real flight.mcap's messages "
                    "(re-recorded) instead of the synthetic stream")
    ap.add_argument("--keep", help="keep the trial folders here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.speed, args.profile, _period(args.chunk_period))
        return 0
    ok, rows = 0, []
    if args.trials:
        rng = random.Random(args.seed)
        root = args.keep or tempfile.mkdtemp(prefix="recorder_kill.")
        print(f"recorder SIGKILL: {args.trials} trials, profile {args.profile}, chunk period "
              f"{args.chunk_period} s, child at {args.speed:g}x real time, killed at a random sim "
              f"time in [{args.kill_min:g}, {args.kill_max:g}] s")
        print(f"{'trial':>5} {'t_kill s':>9} {'handed':>8} {'recovered':>9} {'readable':>9} "
              f"{'lost s':>7} {'MB':>6}  tail dropped")
        for i in range(args.trials):
            r = trial(i, root, args, rng)
            rows.append(r)
            print(f"{r['i']:5d} {r['t_kill']:9.3f} {r['handed']:8d} {r['recovered']:9d} "
                  f"{100 * r['frac']:8.3f}% {r['lost_s']:7.3f} {r['size'] / 1e6:6.1f}  {r['tail']}"
                  + ("" if r["warned"] == 1 else f"  (warnings: {r['warned']})"))
        ok = sum(r["frac"] >= args.target for r in rows)
        lost = [r["lost_s"] for r in rows]
        fr = [r["frac"] for r in rows]
        print(f"readable ≥ {100 * args.target:g} %: {ok}/{len(rows)}; readable min "
              f"{100 * min(fr):.3f} % median {100 * statistics.median(fr):.3f} %; sim time lost "
              f"median {statistics.median(lost):.3f} s, max {max(lost):.3f} s; one warning each: "
              f"{sum(r['warned'] == 1 for r in rows)}/{len(rows)}")
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    if not args.no_cost:
        cost(args)
    return 0 if ok == len(rows) else 1  # no trials: 0


if __name__ == "__main__":
    sys.exit(main())
