"""Zenoh fuzz (issue 13): malformed samples on every key a real vehicle and a real
companion subscribe to; both must stay alive and keep answering, memory flat.

    python bench/zenoh_fuzz.py                 # 10^5 samples per key, 2000 queries
    python bench/zenoh_fuzz.py --per-key 20000 --queries 500 --seed 3

Starts ``sitl vehicle --clock free --no-camera --no-udp`` (listening on a free loopback
port) and ``sitl companion --on-vehicle-loss idle`` connected to it, waits for a
HEARTBEAT and a ``state`` reply, records both RSS, then from a third session publishes
``--per-key`` samples on each of mavlink/in, clock/ack, clock, mavlink/out, camera/jpeg
(without an attachment), camera/jpeg (with a random/malformed/mutated FrameMeta
attachment) and truth — random bytes, truncated/extended/bit-flipped MAVLink frames,
frames with NaN/Inf/1e38 fields, JSON of the wrong shape, 1e999, deep nesting, non-UTF-8 —
and sends ``--queries`` mutated companion/command queries (with and without
attachments). Then: both processes alive? a HEARTBEAT arrives? a ``state`` query
answers? RSS after. Prints the counts reached and the figures; exit status 1 if a process
died or stopped answering.

``--udp-frames N`` adds a UDP phase (the vehicle then runs with one UDP MAVLink link,
``--mavlink-udp`` to a socket of this script, instead of ``--no-udp``): N datagrams from
the same MAVLink pool sent to the vehicle's link at ``--udp-rate`` a second, the
vehicle's RSS printed every 10^5; the vehicle's exit summary says how many it read
(``mavlink_in_udp``; the kernel drops what overflows its socket buffer).  Memory flat:

    python bench/zenoh_fuzz.py --per-key 50000 --rounds 3 --queries 100 --udp-frames 1000000

``--per-key 0`` skips the zenoh rounds (a UDP-only run).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: F401  (puts the repository on sys.path)

os.environ.setdefault("MAVLINK20", "1")

import zenoh
from pymavlink.dialects.v20 import common as mavlink2

from vtrack.wire import keys
from vtrack.wire.session import open_session

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kb(pid: int) -> int | None:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_parts(pid: int) -> dict | None:
    """RSS (kB) of ``pid`` by kind of mapping, from /proc/PID/smaps: ``heap`` (the main
    malloc arena, [heap]), ``anon`` (anonymous maps: the other threads' malloc arenas,
    Rust's allocations in zenoh, large buffers), ``files`` (code and data of the
    interpreter and extension modules, paged in on first use), ``stack``; and the
    thread count."""
    out = {"heap": 0, "anon": 0, "files": 0, "stack": 0}
    name = None
    try:
        for line in open(f"/proc/{pid}/smaps"):
            head = line.split(None, 1)[0]
            if "-" in head and not head.endswith(":"):  # a mapping's first line
                parts = line.split()
                name = parts[5] if len(parts) > 5 else ""
            elif head == "Rss:":
                kb = int(line.split()[1])
                kind = ("heap" if name == "[heap]" else "stack" if name.startswith("[stack")
                        else "anon" if name == "" or name.startswith("[anon") else
                        "files" if not name.startswith("[") else "anon")
                out[kind] += kb
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("Threads:"):
                out["threads"] = int(line.split()[1])
    except OSError:
        return None
    return out


# ------------------------------------------------------------------ payload pools
def mavlink_frames(rng: random.Random) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    bad = [float("nan"), float("inf"), -float("inf"), 1e38, -1e38, 0.0]
    msgs = [
        mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
        mavlink2.MAVLink_attitude_message(0, *[rng.choice(bad) for _ in range(6)]),
        mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0b110111111000, *[rng.choice(bad) for _ in range(11)]),
        mavlink2.MAVLink_set_attitude_target_message(
            0, 1, 1, 0, [rng.choice(bad) for _ in range(4)], *[rng.choice(bad) for _ in range(4)]),
        mavlink2.MAVLink_odometry_message(0, 1, 8, *[rng.choice(bad) for _ in range(3)],
                                          [rng.choice(bad) for _ in range(4)],
                                          *[rng.choice(bad) for _ in range(6)],
                                          [rng.choice(bad)] * 21, [rng.choice(bad)] * 21, 0, 0, 0),
        mavlink2.MAVLink_statustext_message(6, b"fuzz" * 12),
        mavlink2.MAVLink_param_request_list_message(1, 1),
        mavlink2.MAVLink_gimbal_device_attitude_status_message(
            1, 154, 0, 0, [rng.choice(bad) for _ in range(4)], *[rng.choice(bad) for _ in range(3)],
            0),
    ]
    valid = [m.pack(mav) for m in msgs]
    out = list(valid)
    for _ in range(3000):
        f = bytearray(rng.choice(valid))
        r = rng.random()
        if r < 0.3:
            for _ in range(rng.randint(1, 4)):
                f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
        elif r < 0.5:
            f = f[:rng.randrange(len(f))]
        elif r < 0.65:
            f = f + bytes(rng.randrange(256) for _ in range(rng.randint(1, 300)))
        elif r < 0.8:
            f = bytearray(b"".join(rng.choice(valid) for _ in range(rng.randint(2, 20))))
            f[rng.randrange(len(f))] ^= 0xFF
        else:
            f = bytearray(rng.randbytes(rng.randint(0, 600)))
            if f:
                f[0] = 0xFD
        out.append(bytes(f))
    out += [b"", b"\xfd", b"\xfd" * 5000, rng.randbytes(65000)]
    return out


def json_junk(rng: random.Random, shape: dict) -> list[bytes]:
    """JSON of the wrong shape and values, built around a valid ``shape``."""
    weird = [None, True, -1, 0, 2 ** 63, -2 ** 63, 2 ** 200, 1e308, "1e999", "x", [], {},
             [1, 2], {"a": 1}, float("nan"), float("inf"), "\udcff", 3.5, "", "0" * 5000]
    raw = [b"", b"{", b"}", b"null", b"[]", b"{}", b'"s"', b"1e999", b'{"step":1e999}',
           b'{"step":-1e999,"t_ns":1e999}', b"NaN", b"[" * 100000 + b"]" * 100000,
           b'{"a":' * 5000 + b"1" + b"}" * 5000, b"\xff\xfe\x00", b"\xc3\x28",
           json.dumps(shape).encode()[:-1], rng.randbytes(1000)]
    out = list(raw)
    for _ in range(3000):
        d = dict(shape)
        for k in rng.sample(list(d), rng.randint(0, len(d))):
            if rng.random() < 0.3:
                del d[k]
            else:
                d[k] = rng.choice(weird)
        if rng.random() < 0.2:
            d[rng.choice(["extra", "step", "client", "until", "zz" * 50])] = rng.choice(weird)
        try:
            s = json.dumps(d, allow_nan=True)
        except (ValueError, UnicodeEncodeError):
            s = "{}"
        if "1e999" in s and rng.random() < 0.5:
            s = s.replace('"1e999"', "1e999")
        out.append(s.encode("utf-8", "surrogateescape") if rng.random() < 0.9
                   else s.encode()[:rng.randint(0, len(s))])
    return out


def jpeg_payloads(rng: random.Random) -> list[bytes]:
    try:
        import cv2
        import numpy as np
        ok, buf = cv2.imencode(".jpg", (np.random.default_rng(1).random((48, 64, 3)) * 255)
                               .astype("uint8"))
        good = bytes(buf) if ok else b"\xff\xd8\xff\xd9"
    except ImportError:
        good = b"\xff\xd8\xff\xd9"
    out = [good, b"", b"\xff\xd8", good[: len(good) // 2], rng.randbytes(40000)]
    for _ in range(500):
        f = bytearray(good)
        for _ in range(rng.randint(1, 20)):
            f[rng.randrange(len(f))] = rng.randrange(256)
        out.append(bytes(f))
    return out


def command_queries(rng: random.Random) -> list[tuple[bytes, bytes | None]]:
    cmds = ["state", "follow", "stop", "track", "reference.load", "reference.capture",
            "sequence.load", "record.start", "record.stop", "nope", "", None, 1, [], {}]
    vals = [None, -1, 1e999, "x", "../../etc/passwd", "/etc/passwd", [], {}, "a" * 10000,
            float("nan"), True, "sub/../../x"]
    out: list[tuple[bytes, bytes | None]] = [(b"", None), (b"{", None), (b"[]", None),
                                             (b"\xff", None), (b"[" * 50000, None)]
    for _ in range(2000):
        args = {rng.choice(["out", "path", "dir", "name", "x", "rate", "seconds"]):
                rng.choice(vals) for _ in range(rng.randint(0, 3))}
        d = {"cmd": rng.choice(cmds), "args": args if rng.random() < 0.9 else rng.choice(vals)}
        if d["cmd"] in ("follow", "track"):
            d["cmd"] = "stop"  # keep the vehicle on the ground: the fuzz is about parsing
        try:
            p = json.dumps(d, allow_nan=True).replace('"1e999"', "1e999").encode()
        except (ValueError, TypeError):
            p = b"{}"
        att = rng.choice([None, b"", rng.randbytes(rng.randint(1, 5000)),
                          b"\x89PNG\r\n\x1a\n" + rng.randbytes(100)])
        out.append((p, att))
    return out


# ------------------------------------------------------------------ checks
def heartbeat_arrives(session, sysid: int, timeout: float) -> bool:
    got = []
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True

    def cb(s):
        try:
            for m in parser.parse_buffer(bytes(s.payload.to_bytes())) or []:
                if m.get_msgId() == 0 and m.get_srcSystem() == sysid:
                    got.append(m)
        except Exception:  # noqa: BLE001  (our own fuzz frames on this key too)
            pass

    sub = session.declare_subscriber(keys.key("mavlink/out", sysid), cb)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not got:
            time.sleep(0.05)
        return bool(got)
    finally:
        sub.undeclare()


def state_answers(session, sysid: int, timeout: float) -> dict | None:
    k = keys.key("companion/command", sysid)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for r in session.get(k, payload=json.dumps({"cmd": "state", "args": {}}),
                             timeout=min(5.0, max(0.1, end - time.monotonic()))):
            if r.ok is not None:
                try:
                    return json.loads(r.ok.payload.to_bytes())
                except ValueError:
                    return {"raw": r.ok.payload.to_bytes()[:200]}
        time.sleep(0.2)
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-key", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=1,
                    help="repeat the whole fuzz: flat RSS after round 1 is a high-water mark "
                    "(queues), growth every round a leak")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--keys", default=None,
                    help="comma-separated subset of the keys to fuzz, e.g. mavlink/in,clock/ack "
                    "(the vehicle's); default all")
    ap.add_argument("--udp-frames", type=int, default=0,
                    help="then this many fuzz datagrams to the vehicle's UDP link (default 0)")
    ap.add_argument("--udp-rate", type=float, default=5000.0,
                    help="UDP datagrams a second (default 5000)")
    ap.add_argument("--tracemalloc", type=int, default=0, metavar="FRAMES",
                    help="run the vehicle under tracemalloc (FRAMES deep) and print what the "
                    "Python heap gained in each round, by allocation site (slow: the vehicle "
                    "runs 2-3x slower); default off")
    ap.add_argument("--settle", type=float, default=15.0,
                    help="seconds after the fuzz before the last RSS and liveness check")
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # still stop the children
    rng = random.Random(a.seed)
    tmp = tempfile.mkdtemp(prefix="zenoh_fuzz_")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    py = [sys.executable, "-m", "vtrack.cli"]
    logs = {n: open(os.path.join(tmp, f"{n}.log"), "w") for n in ("vehicle", "companion")}
    udp = None
    if a.udp_frames > 0:  # this script is the vehicle's UDP remote (as a ground station)
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind(("127.0.0.1", 0))
        udp.settimeout(0.5)
        link = ["--mavlink-udp", f"127.0.0.1:{udp.getsockname()[1]}"]
    else:
        link = ["--no-udp"]
    print(f"command: python bench/zenoh_fuzz.py {' '.join(argv if argv is not None else sys.argv[1:])}"
          f"; load {os.getloadavg()}", flush=True)
    vpy = py
    if a.tracemalloc > 0:  # the vehicle dumps a snapshot on SIGUSR1 (tracemalloc_snapshots)
        vpy = [sys.executable, "-c", TRACED_VEHICLE, str(a.tracemalloc),
               os.path.join(tmp, "vehicle-heap")]
    veh = subprocess.Popen([*vpy, "vehicle", "--listen", endpoint, "--clock", "free",
                            "--no-camera", *link, "--sysid", str(a.sysid)],
                           env=env, stdout=logs["vehicle"], stderr=subprocess.STDOUT)
    time.sleep(1.0)
    comp = subprocess.Popen([*py, "companion", "--connect", endpoint, "--sysid", str(a.sysid),
                             "--data-dir", os.path.join(tmp, "data"),
                             "--on-vehicle-loss", "idle"],
                            env=env, stdout=logs["companion"], stderr=subprocess.STDOUT)
    procs = {"vehicle": veh, "companion": comp}
    status = 0
    try:
        with open_session(connect=[endpoint]) as s:
            hb0 = heartbeat_arrives(s, a.sysid, 60)
            st0 = state_answers(s, a.sysid, 60)
            print(f"before: heartbeat {'yes' if hb0 else 'NO'}, state "
                  f"{'answers' if st0 else 'NO ANSWER'}")
            time.sleep(2.0)
            rss0 = {n: rss_kb(p.pid) for n, p in procs.items()}
            mav = mavlink_frames(rng)
            clock = json_junk(rng, {"step": 1, "t_ns": 4_000_000})
            ack = json_junk(rng, {"step": 1, "client": "companion", "until": 2})
            truth = json_junk(rng, {"t": 1.0, "pos": [0, 0, 0], "att": [1, 0, 0, 0]})
            meta = json_junk(rng, {"seq": 1, "t_exposure_s": 1.0, "width": 64, "height": 48,
                                   "fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0,
                                   "pan_rad": 0.0, "tilt_rad": -1.0, "encoding": "jpeg",
                                   "channels": 1, "jpeg_quality": 90})
            jpegs = jpeg_payloads(rng)
            plan = [("mavlink/in", mav, None), ("clock/ack", ack, None), ("clock", clock, None),
                    ("mavlink/out", mav, None), ("camera/jpeg", jpegs, None),
                    ("camera/jpeg+attachment", jpegs, meta), ("truth", truth, None)]
            if a.keys:
                want = set(a.keys.split(","))
                plan = [x for x in plan if x[0] in want]
            counts = {}
            # a witness in its own session counts what the network delivered (the
            # publisher blocks instead of dropping when its queue is full)
            seen = {}
            witness = open_session(connect=[endpoint])
            wsubs = [witness.declare_subscriber(
                keys.key(st, a.sysid), lambda smp, st=st: seen.__setitem__(st, seen.get(st, 0) + 1))
                for st in ("mavlink/in", "clock/ack", "clock", "mavlink/out", "camera/jpeg",
                           "truth")]
            time.sleep(1.0)
            rss_rounds = []
            parts = [rss_parts(veh.pid)]  # before round 1, then after each
            snaps = Snapshots(veh, os.path.join(tmp, "vehicle-heap")) if a.tracemalloc else None
            if snaps:
                snaps.take("before round 1")
            for rnd in range(1, a.rounds + 1):
                if a.rounds > 1:
                    print(f"round {rnd}", flush=True)
                for name, pool, atts in plan:
                    k = keys.key(name.split("+")[0], a.sysid)
                    pub = s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                    t0 = time.monotonic()
                    n = 0
                    for n in range(1, a.per_key + 1):
                        if atts is None:
                            pub.put(rng.choice(pool))
                        else:
                            pub.put(rng.choice(pool), attachment=rng.choice(atts))
                    pub.undeclare()
                    counts[name] = counts.get(name, 0) + n
                    dead = [pn for pn, p in procs.items() if p.poll() is not None]
                    print(f"{name:24s} {n:8d} samples in {time.monotonic() - t0:6.1f} s"
                          f"{'  DEAD: ' + ', '.join(dead) if dead else ''}", flush=True)
                if snaps:
                    snaps.take(f"after round {rnd}")
                parts.append(rss_parts(veh.pid))
                if a.queries <= 0:
                    rss_rounds.append({n: rss_kb(p.pid) for n, p in procs.items()})
                    continue
                qk = keys.key("companion/command", a.sysid)
                qs = command_queries(rng)
                t0 = time.monotonic()
                answered = silent = nq = 0
                for nq in range(1, a.queries + 1):
                    p, att = rng.choice(qs)
                    got = 0
                    for r in s.get(qk, payload=p, attachment=att, timeout=3.0):
                        got += r.ok is not None
                    answered += got
                    silent = 0 if got else silent + 1
                    if silent >= 5:
                        break  # the companion stopped answering: no use waiting 3 s a query
                counts["companion/command"] = counts.get("companion/command", 0) + nq
                dead = [pn for pn, p in procs.items() if p.poll() is not None]
                print(f"{'companion/command':24s} {nq:8d} queries in "
                      f"{time.monotonic() - t0:6.1f} s, {answered} answered"
                      f"{'  (5 in a row unanswered: stopped)' if silent >= 5 else ''}"
                      f"{'  DEAD: ' + ', '.join(dead) if dead else ''}", flush=True)
                if silent >= 5 or dead:
                    break
                rss_rounds.append({n: rss_kb(p.pid) for n, p in procs.items()})
            udp_rss = []
            if udp is not None:
                udp_rss = udp_phase(udp, veh, rng, a.udp_frames, a.udp_rate)
                counts["udp"] = a.udp_frames
            time.sleep(3.0)
            for w in wsubs:
                w.undeclare()
            witness.close()
            alive = {n: p.poll() is None for n, p in procs.items()}
            hb1 = heartbeat_arrives(s, a.sysid, 30)
            st1 = state_answers(s, a.sysid, 30)
            rss1 = {n: rss_kb(p.pid) for n, p in procs.items()}
            time.sleep(a.settle)
            alive2 = {n: p.poll() is None for n, p in procs.items()}
            hb2 = heartbeat_arrives(s, a.sysid, 30)
            rss2 = {n: rss_kb(p.pid) for n, p in procs.items()}
        print("delivered to a witness subscriber: " + ", ".join(
            f"{k} {v}" for k, v in sorted(seen.items())) + " (it sees every fuzz sample plus "
            "the processes' own traffic on those keys)")
        print("after: " + ", ".join(f"{n} {'alive' if v else 'DEAD'}" for n, v in alive.items())
              + f"; heartbeat {'yes' if hb1 else 'NO'}; state "
              f"{'answers: ' + str((st1 or {}).get('state', st1))[:80] if st1 else 'NO ANSWER'}")
        for i, r in enumerate(rss_rounds, 1):
            print(f"RSS after round {i}: " + ", ".join(f"{n} {v} kB" for n, v in r.items()))
        if len(rss_rounds) > 2:  # after a warm-up round: the queues are full by then
            v1, vn = rss_rounds[1]["vehicle"], rss_rounds[-1]["vehicle"]
            print(f"vehicle RSS after the warm-up round (round 1): after round 2 {v1} kB, "
                  f"after round {len(rss_rounds)} {vn} kB: {100 * (vn - v1) / v1:+.1f} % "
                  "(target: flat, ≤ 5 %)")
        for i, pp in enumerate(parts):
            print(f"vehicle RSS by mapping {'before round 1' if i == 0 else f'after round {i}'}"
                  ": " + (", ".join(f"{k} {v}" + ("" if k == "threads" else " kB")
                                    for k, v in pp.items()) if pp else "?"))
        if snaps:
            snaps.report()
        if udp_rss:
            print("vehicle RSS during the UDP phase (kB, every 10^5 datagrams): "
                  + ", ".join(str(r) for r in udp_rss)
                  + f"; last vs first {100 * (udp_rss[-1] - udp_rss[0]) / udp_rss[0]:+.1f} %")
        if len(rss_rounds) > 1:
            v0, v1 = rss_rounds[0]["vehicle"], rss_rounds[-1]["vehicle"]
            print(f"vehicle RSS over the zenoh rounds: after round 1 {v0} kB, after round "
                  f"{len(rss_rounds)} {v1} kB: {100 * (v1 - v0) / v0:+.1f} %")
        for n in procs:
            print(f"RSS {n:9s} before {rss0[n]} kB, after {rss1[n]} kB, "
                  f"{a.settle:g} s later {rss2[n]} kB")
        print(f"{a.settle:g} s later: " + ", ".join(
            f"{n} {'alive' if v else 'DEAD'}" for n, v in alive2.items())
              + f"; heartbeat {'yes' if hb2 else 'NO'}")
        print(f"total zenoh samples {sum(v for k, v in counts.items() if k not in ('companion/command', 'udp'))}"
              f" + {counts.get('companion/command', 0)} queries + {counts.get('udp', 0)} UDP "
              f"datagrams; logs in {tmp}")
        if not (all(alive.values()) and all(alive2.values()) and hb1 and hb2 and st1):
            status = 1
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()
        if udp is not None:
            udp.close()
        summ = vehicle_summary(os.path.join(tmp, "vehicle.log"))
        if summ:
            print("vehicle exit summary: " + ", ".join(
                f"{k} {summ.get(k)}" for k in ("mavlink_in_zenoh", "mavlink_in_udp", "parser_ok",
                                               "parser_bad", "parser_unknown", "rejected",
                                               "foreign", "armed", "mode",
                                               "dropped_queue_full")))
    return status


#: ``python -c`` for a vehicle under tracemalloc: argv = FRAMES PREFIX vehicle ARGS...;
#: SIGUSR1 writes PREFIX-<k>.snap (a tracemalloc snapshot) and PREFIX-<k>.done
TRACED_VEHICLE = """
import signal, sys, tracemalloc
frames, prefix = int(sys.argv[1]), sys.argv[2]
tracemalloc.start(frames)
k = [0]
def dump(*_):
    tracemalloc.take_snapshot().dump(f"{prefix}-{k[0]}.snap")
    open(f"{prefix}-{k[0]}.done", "w").write(str(tracemalloc.get_traced_memory()))
    k[0] += 1
signal.signal(signal.SIGUSR1, dump)
from vtrack.cli import main
sys.exit(main(sys.argv[3:]))
"""


class Snapshots:
    """tracemalloc snapshots of the vehicle (``--tracemalloc``), taken between rounds."""

    def __init__(self, veh, prefix: str):
        self.veh, self.prefix, self.names = veh, prefix, []

    def take(self, name: str, timeout: float = 120.0) -> bool:
        k = len(self.names)
        self.veh.send_signal(signal.SIGUSR1)
        end = time.monotonic() + timeout
        while not os.path.exists(f"{self.prefix}-{k}.done") and time.monotonic() < end:
            time.sleep(0.2)
        ok = os.path.exists(f"{self.prefix}-{k}.done")
        self.names.append(name if ok else None)
        print(f"tracemalloc snapshot {k} ({name}): "
              f"{open(f'{self.prefix}-{k}.done').read() if ok else 'NOT TAKEN'} "
              "(traced bytes now, peak)", flush=True)
        return ok

    def report(self, top: int = 12):
        import tracemalloc

        snaps = [(n, tracemalloc.Snapshot.load(f"{self.prefix}-{k}.snap"))
                 for k, n in enumerate(self.names) if n is not None]
        filt = [tracemalloc.Filter(False, tracemalloc.__file__),
                tracemalloc.Filter(False, "<frozen importlib._bootstrap*>")]
        snaps = [(n, s.filter_traces(filt)) for n, s in snaps]
        for (n0, s0), (n1, s1) in list(zip(snaps, snaps[1:])) + (
                [(snaps[0], snaps[-1])] if len(snaps) > 2 else []):
            diff = s1.compare_to(s0, "lineno")
            total = sum(d.size_diff for d in diff)
            print(f"\nPython heap of the vehicle, {n0} → {n1}: {total / 1e6:+.2f} MB "
                  f"in all; the top {top} allocation sites:")
            for d in diff[:top]:
                fr = d.traceback[0]
                print(f"  {d.size_diff / 1e6:+8.3f} MB {d.count_diff:+8d} blocks  "
                      f"{_short(fr.filename)}:{fr.lineno}")
        if len(snaps) >= 2:  # where the biggest growth of round 1 was allocated from
            diff = snaps[1][1].compare_to(snaps[0][1], "traceback")
            for d in diff[:3]:
                print(f"\n{d.size_diff / 1e6:+.3f} MB in {d.count_diff:+d} blocks, "
                      f"{snaps[0][0]} → {snaps[1][0]}, allocated from:")
                for fr in list(d.traceback)[-8:]:
                    print(f"    {_short(fr.filename)}:{fr.lineno}")


def _short(path: str) -> str:
    for mark in ("/site-packages/", "/vtrack/", "/lib/python"):
        if mark in path:
            return path[path.index(mark) + 1:]
    return path


def vehicle_summary(path) -> dict | None:
    """The vehicle's exit summary (its last ``sitl vehicle: {...}`` line)."""
    try:
        lines = [ln for ln in open(path) if ln.startswith("sitl vehicle: {")]
        return json.loads(lines[-1][len("sitl vehicle: "):]) if lines else None
    except (OSError, ValueError):
        return None


def udp_phase(sock, veh, rng, n, rate) -> list:
    """Send ``n`` fuzz datagrams to the vehicle's UDP link, paced at ``rate``/s; returns
    the vehicle's RSS (kB) after every 10^5."""
    addr = None
    end = time.monotonic() + 30
    while addr is None and time.monotonic() < end:  # its telemetry tells its address
        try:
            _, addr = sock.recvfrom(65535)
        except socket.timeout:
            pass
    if addr is None:
        print("UDP: no datagram from the vehicle within 30 s", flush=True)
        return []
    sock.setblocking(False)
    pool = mavlink_frames(rng)
    out = []
    t0 = time.monotonic()
    for i in range(1, n + 1):
        try:
            sock.sendto(rng.choice(pool), addr)
        except OSError:
            pass  # ECONNREFUSED after a late ICMP, a full buffer: the fuzz goes on
        if i % 1000 == 0:
            while True:  # its telemetry to us: read and dropped (our buffer must not fill)
                try:
                    sock.recvfrom(65535)
                except (BlockingIOError, OSError):
                    break
            ahead = t0 + i / rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
        if i % 100_000 == 0:
            out.append(rss_kb(veh.pid))
            print(f"UDP {i:8d} datagrams in {time.monotonic() - t0:6.1f} s, vehicle RSS "
                  f"{out[-1]} kB{'' if veh.poll() is None else '  DEAD'}", flush=True)
    return out


if __name__ == "__main__":
    sys.exit(main())
