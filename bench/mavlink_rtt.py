"""MAVLink round-trip time over zenoh between two processes.

    python bench/mavlink_rtt.py [--count 1000]

A client process sends TIMESYNC requests (tc1 = 0) to a real `sitl vehicle` (real time,
1 kHz physics) over zenoh and times the replies.  Baseline from the same run: a bare
zenoh echo process answering the same bytes, so the ratio shows what the vehicle's loop
adds (it reads its input once per physics step).
"""

import argparse
import subprocess
import sys
import time

import _common

ROOT = _common.ROOT
sys.path.insert(0, str(ROOT / "tests"))

ECHO = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[2])
from vtrack.wire.session import open_session
s = open_session(listen=[sys.argv[1]])
pub = s.declare_publisher("bench/echo/out", express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
sub = s.declare_subscriber("bench/echo/in", lambda smp: pub.put(smp.payload.to_bytes()))
try:
    time.sleep(float(sys.argv[3]))
finally:
    s.close()
"""


def echo_rtt(count, payload):
    import zenoh

    from vtrack.wire.session import open_session
    from vehicle_helpers import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-c", ECHO, ep, str(ROOT), "120"])
    try:
        s = open_session(connect=[ep])
        sub = s.declare_subscriber("bench/echo/out", zenoh.handlers.FifoChannel(1000))
        pub = s.declare_publisher("bench/echo/in", express=True,
                                  priority=zenoh.Priority.INTERACTIVE_HIGH)
        time.sleep(1.0)
        out = []
        for i in range(count + 20):
            t = time.perf_counter()
            pub.put(payload)
            sub.recv()
            if i >= 20:
                out.append(time.perf_counter() - t)
            time.sleep(0.002)
        s.close()
        return out
    finally:
        p.terminate()
        p.wait()


def vehicle_rtt(count):
    from vtrack.wire.client import VehicleLink
    from vtrack.wire.mav import mavlink as A
    from vehicle_helpers import VehicleProcess

    with VehicleProcess("--clock", "realtime", "--no-udp", "--no-camera") as vp:
        with VehicleLink.zenoh(1, connect=[vp.endpoint]) as v:
            v.wait_heartbeat(20)
            out = []
            for i in range(count + 20):
                ts = 1_000_000 + i
                t = time.perf_counter()
                v.send(A.MAVLink_timesync_message(0, ts))
                v.recv("TIMESYNC", 5, cond=lambda m, ts=ts: m.ts1 == ts)
                if i >= 20:
                    out.append(time.perf_counter() - t)
                time.sleep(0.002)
            pkt = v.codec.pack(A.MAVLink_timesync_message(0, 1))
    return out, pkt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=1000)
    a = ap.parse_args()
    print(f"command: python bench/mavlink_rtt.py --count {a.count}")
    v, pkt = vehicle_rtt(a.count)
    e = echo_rtt(a.count, pkt)
    mv = _common.report(f"vehicle TIMESYNC round trip ({len(pkt)} B)", v, 1e6, "us")
    me = _common.report("bare zenoh echo, same bytes (baseline)", e, 1e6, "us")
    print(f"{'':<44} ratio vehicle / echo = {mv / me:.2f}")


if __name__ == "__main__":
    main()
