"""Are two lockstep runs the same flight, byte for byte?  Compares two ``sitl run``
folders' flight.mcap topic by topic: the vehicle's ground truth (``/truth``), every
MAVLink packet both ways (``/mavlink/out``, ``/mavlink/in``: raw bytes), the clock, the
frames' metadata and JPEG bytes, the companion's state lines (less two fields, SKIP).
Log times (wall clock) are left out; what was logged is compared, in order.

    python bench/same_flight.py RUN_A RUN_B [--topics /truth,/mavlink/out,...]

The vehicle's counterpart of ``bench/companion_core.py``'s replay check (issue 12, turn
12: a change to the vehicle's float paths must leave ``/truth`` and ``/mavlink/out``
unchanged to the last bit; run the same scenario, seed and duration on the two trees).
Exit status 0 when every compared topic is identical, 1 otherwise.
"""

import argparse
import hashlib
import json
import sys

import _common  # noqa: F401  (sets sys.path)

TOPICS = ("/truth", "/mavlink/out", "/mavlink/in", "/clock", "/camera/meta", "/camera/image",
          "/companion/state")
# fields of a topic's messages that are not the flight
# (the run folder differs by name; the first state line's command count races with the
# ground station's start-up commands, wall-clock order: seen 1 / 2 on the same tree)
SKIP = {"/companion/state": ("recording", "commands")}


def _key(topic, obj) -> bytes:
    if isinstance(obj, dict) and "raw" in obj and topic in ("/mavlink/out", "/mavlink/in",
                                                             "/camera/image"):
        return bytes(obj["raw"])
    if isinstance(obj, dict):
        obj = {k: v for k, v in obj.items() if k not in SKIP.get(topic, ())}
    return json.dumps(obj, sort_keys=True, default=repr).encode()


def digests(path, topics):
    from vtrack.logs.reader import messages

    out = {t: [] for t in topics}
    for topic, _t, obj in messages(path, topics):
        out[topic].append(_key(topic, obj))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--topics", default=",".join(TOPICS))
    a = ap.parse_args()
    from vtrack.ladder.replay import _resolve

    topics = [t for t in a.topics.split(",") if t]
    A, B = digests(_resolve(a.a), topics), digests(_resolve(a.b), topics)
    same = True
    for t in topics:
        x, y = A[t], B[t]
        n = min(len(x), len(y))
        first = next((i for i in range(n) if x[i] != y[i]), None)
        h = hashlib.sha1(b"".join(x)).hexdigest()[:12]
        if first is None and len(x) == len(y):
            print(f"{t:18s} {len(x):7d} messages  identical  (sha1 {h})")
            continue
        same = False
        where = f"first difference at message {first}" if first is not None else \
            f"lengths {len(x)} / {len(y)}"
        print(f"{t:18s} {len(x):7d} / {len(y):d} messages  DIFFER: {where}")
        if first is not None:
            print(f"    a: {x[first][:200]!r}\n    b: {y[first][:200]!r}")
    print("same flight" if same else "NOT the same flight")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
