"""flight.mcap's size against the JPEG bytes it holds (issue 12's target: ≤ 1.1 × the JPEG
bytes + 10 MB per 60 s of leader-follow), which channels take the rest, and what the
recorder costs, for the current log format (2: frames and MAVLink as raw bytes in
protobuf) and the one before (1: every channel JSON, bytes base64).

    python bench/log_size.py [--duration 60] [--scenario leader-follow]   # flies sitl run
    python bench/log_size.py --log RUN_DIR_OR_MCAP                          # an existing log
    ... [--formats 1,2] [--reps 3]

1. Flies ``sitl run SCENARIO --duration D`` (lockstep) on this tree, unless ``--log``
   names a log, and prints: flight.mcap bytes, the sum of the JPEG bytes of its frames,
   the ratio, the target and the margin; per channel, messages and their bytes as stored
   (before zstd) and each channel's stream zstd-compressed on its own in 1 MiB blocks (an
   estimate of its share of the file; MCAP's 16-byte message index entry per message is
   added); and the companion's own "recorder" stage time from its exit summary.
2. Re-records the same messages (in the same order, same chunking) through
   ``FlightRecorder`` once per log format of ``--formats``, ``--reps`` times each, and
   prints the file size and the recorder's CPU time (process_time around each call and
   close(): steadier than wall time on a shared machine).
"""

import argparse
import collections
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401

MB = 1e6


def fly(scenario, duration, out):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", scenario, "--duration",
                        f"{duration:g}", "--out", str(out), "--no-progress", "--no-report"],
                       capture_output=True, text=True)
    if p.returncode != 0:
        print(p.stdout[-2000:], p.stderr[-2000:], sep="\n")
        sys.exit(1)
    return time.perf_counter() - t0


def channels(path):
    """Per topic: messages, stored bytes, a zstd estimate; the JPEG bytes; the encodings."""
    import zstandard

    from vtrack.logs.reader import messages

    from mcap.reader import make_reader
    with open(path, "rb") as f:
        summ = make_reader(f).get_summary()
    enc = {c.topic: c.message_encoding for c in summ.channels.values()}
    stored = collections.defaultdict(list)
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=False):
            stored[ch.topic].append(m.data)
    jpeg = sum(len(obj["raw"]) for _t, _x, obj in messages(path, topics=["/camera/image"]))
    z = zstandard.ZstdCompressor()
    rows = []
    for topic, datas in stored.items():
        raw = b"".join(datas)
        zb = sum(len(z.compress(raw[i:i + (1 << 20)])) for i in range(0, len(raw), 1 << 20))
        rows.append((topic, enc[topic], len(datas), len(raw), zb + 16 * len(datas)))
    rows.sort(key=lambda r: -r[4])
    return rows, jpeg, summ


def report_log(path, companion_json=None):
    size = Path(path).stat().st_size
    rows, jpeg, summ = channels(path)
    target = 1.1 * jpeg + 10 * MB
    frames = dict((r[0], r[2]) for r in rows).get("/camera/image", 0)
    print(f"\n{path}: {size / MB:.2f} MB; JPEG bytes of its {frames} frames "
          f"{jpeg / MB:.2f} MB; ratio {size / jpeg:.3f}; beyond the JPEGs "
          f"{(size - jpeg) / MB:.2f} MB")
    print(f"target 1.1 x JPEG + 10 MB = {target / MB:.2f} MB: "
          f"{'met' if size <= target else 'NOT met'} (margin {(target - size) / MB:.2f} MB)")
    chunks = summ.chunk_indexes
    if chunks:
        print(f"chunks {len(chunks)}: {sum(c.compressed_size for c in chunks) / MB:.2f} MB "
              f"compressed of {sum(c.uncompressed_size for c in chunks) / MB:.2f} MB")
    print(f"{'topic':22s} {'encoding':9s} {'messages':>9s} {'stored MB':>10s} "
          f"{'zstd+index MB':>14s}")
    for topic, enc, n, b, zb in rows:
        print(f"{topic:22s} {enc:9s} {n:9d} {b / MB:10.2f} {zb / MB:14.2f}")
    if companion_json and Path(companion_json).is_file():
        st = json.loads(Path(companion_json).read_text()).get("stages", {})
        for k, v in st.items():
            if k.startswith("recorder"):
                print(f"companion stage {k!r}: {v['s']:.2f} s of wall time")


def _events(path):
    """The log's messages as recorder calls, in write order (bench/recorder_kill.py's)."""
    from vtrack.logs.reader import messages

    image = None
    for topic, t, obj in messages(path):
        if topic.startswith("/mavlink/"):
            yield "mavlink", t, (topic.rsplit("/", 1)[1], obj["raw"])
        elif topic == "/camera/image":
            image = obj["raw"]
        elif topic == "/camera/meta":
            yield "frame", t, (image, json.dumps(obj, separators=(",", ":")).encode())
        else:
            obj.pop("raw", None)
            yield topic, t, obj


def rerecord(path, formats, reps):
    from vtrack.logs.reader import metadata
    from vtrack.logs.recorder import FlightRecorder

    events = list(_events(path))
    meta = metadata(path)
    cpu = time.process_time
    res = {f: [] for f in formats}
    with tempfile.TemporaryDirectory() as d:
        for rep in range(reps):
            for fmt in formats:
                folder = Path(d) / f"f{fmt}_{rep}"
                rec = FlightRecorder(folder, metadata=meta, log_format=fmt)
                c = 0.0
                for kind, t, payload in events:
                    c0 = cpu()
                    if kind == "mavlink":
                        rec.mavlink(payload[0], t, payload[1])
                    elif kind == "frame":
                        rec.frame(t, payload[0], payload[1])
                    else:
                        rec.json(kind, t, payload)
                    c += cpu() - c0
                c0 = cpu()
                rec.close()
                c += cpu() - c0
                res[fmt].append((c, (folder / "flight.mcap").stat().st_size))
                if rep == reps - 1:
                    keep = Path(tempfile.gettempdir()) / f"log_size_format{fmt}.mcap"
                    shutil.copy(folder / "flight.mcap", keep)
                shutil.rmtree(folder, ignore_errors=True)
    print(f"\nre-recorded {len(events)} recorder calls of {path} per log format "
          f"(median of {reps}):")
    print(f"{'format':>7s} {'flight.mcap MB':>15s} {'recorder CPU s':>15s}")
    for fmt in formats:
        print(f"{fmt:7d} {res[fmt][0][1] / MB:15.2f} "
              f"{statistics.median(r[0] for r in res[fmt]):15.2f}")
    return {f: Path(tempfile.gettempdir()) / f"log_size_format{f}.mcap" for f in formats}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="leader-follow")
    ap.add_argument("--log", help="an existing run folder or flight.mcap (no flight)")
    ap.add_argument("--formats", default="1,2", help="log formats to re-record ('' none)")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    print("command: python bench/log_size.py " + " ".join(sys.argv[1:]))
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}"
          f" (1, 5, 15 min) on {os.cpu_count()} cores")
    if a.log:
        p = Path(a.log)
        mcap = p / "flight.mcap" if p.is_dir() else p
    else:
        out = Path(tempfile.mkdtemp(prefix="vtrack-logsize-")) / "run"
        wall = fly(a.scenario, a.duration, out)
        print(f"sitl run {a.scenario} --duration {a.duration:g}: {wall:.1f} s wall, "
              f"run folder {out}")
        mcap = out / "flight.mcap"
    report_log(mcap, mcap.parent / "companion.json")
    formats = [int(x) for x in a.formats.split(",") if x.strip()]
    if formats:
        kept = rerecord(mcap, formats, a.reps)
        for fmt, path in kept.items():
            print(f"\nlog format {fmt} of the same messages:")
            report_log(path)


if __name__ == "__main__":
    main()
