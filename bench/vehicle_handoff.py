"""The lockstep hand-off between two processes, alone (issue 12, session 10): how long a
sample takes from one process's ``put`` to the other's main thread, for the two ways a
main thread can wait for it.

    python bench/vehicle_handoff.py [--n 3000] [--busy-hold-us 300 --busy-free-us 700]

- ``callback``: what main used until session 10 — a Python callback run *directly* on
  zenoh's receive thread (``BoundedChannel.handler()``) appends to a deque and sets an
  ``Event``; the main thread waits on the event.  The receive thread has to take the GIL
  for every sample, and the main thread takes it again when the event wakes it: two GIL
  acquisitions per hand-off, each waiting for whatever thread holds it.
- ``fifo``: zenoh's own ``FifoChannel``: the receive thread queues on the Rust side
  without the GIL, and the main thread blocks in ``recv()``, which releases the GIL while
  it waits (checked: another thread runs meanwhile): one GIL acquisition per hand-off.

Process A puts a tick, process B's main thread takes it and puts an ack, A's main thread
takes the ack: one round trip = two hand-offs.  Both modes alternate in the same run
(``--rounds``), so load moves them alike.  ``--busy-*``: a thread in each process that
holds the GIL for ``hold`` µs of Python, then releases it for ``free`` µs (a sleep),
as the vehicle's render thread and the companion's vision thread do between their
OpenCV calls; it is the GIL they hold that the receive thread waits for.  Printed per
mode: round trip p50 / p90 / mean (µs) and CPU per round trip of both processes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: F401  (puts the repository on sys.path)

import zenoh

from vtrack.wire.bounded import BoundedChannel
from vtrack.wire.session import open_session

P = zenoh.Priority.INTERACTIVE_HIGH
B = zenoh.CongestionControl.BLOCK


def busy(hold_us: float, free_us: float, stop):
    """Hold the GIL ``hold_us`` µs (Python), release it ``free_us`` µs, repeat."""
    if hold_us <= 0:
        return
    while not stop[0]:
        t_end = time.perf_counter() + hold_us * 1e-6
        while time.perf_counter() < t_end:
            pass
        time.sleep(free_us * 1e-6)


class Waiter:
    """The main thread's wait for one sample on ``key``, in ``mode``."""

    def __init__(self, session, key, mode):
        self.mode = mode
        if mode == "callback":
            self.ch = BoundedChannel(1024, 1 << 20)
            self.sub = session.declare_subscriber(key, self.ch.handler())
        else:
            self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))

    def get(self):
        if self.mode == "callback":
            while True:
                s = self.ch.try_recv()
                if s is not None:
                    return s
                self.ch.wait(0.05)
        return self.sub.recv()

    def close(self):
        self.sub.undeclare()


def peer(ep, hold, free):
    """Process B: answer every tick with an ack, in the mode the tick names."""
    s = open_session(connect=[ep])
    stop = [False]
    threading.Thread(target=busy, args=(hold, free, stop), daemon=True).start()
    pub = s.declare_publisher("hb/ack", express=True, priority=P, congestion_control=B)
    waiters = {m: Waiter(s, f"hb/tick/{m}", m) for m in ("callback", "fifo")}
    ctl = Waiter(s, "hb/ctl", "fifo")
    while True:
        c = ctl.sub.try_recv()
        if c is not None:
            msg = c.payload.to_bytes()
            if msg == b"quit":
                break
            mode, n = msg.decode().split()
            c0 = time.process_time()
            for _ in range(int(n)):
                smp = waiters[mode].get()
                pub.put(smp.payload.to_bytes())
            pub.put(f"cpu {time.process_time() - c0}".encode())
        else:
            time.sleep(0.01)
    stop[0] = True
    s.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=3000, help="round trips per mode per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--busy-hold-us", type=float, default=0.0)
    ap.add_argument("--busy-free-us", type=float, default=1000.0)
    ap.add_argument("--port", type=int, default=17811)
    ap.add_argument("--peer", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.peer:
        return peer(a.peer[0], float(a.peer[1]), float(a.peer[2]))
    print(f"command: python bench/vehicle_handoff.py --n {a.n} --rounds {a.rounds} "
          f"--busy-hold-us {a.busy_hold_us:g} --busy-free-us {a.busy_free_us:g}")
    print(f"load: {open('/proc/loadavg').read().strip()}")
    ep = f"tcp/127.0.0.1:{a.port}"
    s = open_session(listen=[ep])
    stop = [False]
    threading.Thread(target=busy, args=(a.busy_hold_us, a.busy_free_us, stop),
                     daemon=True).start()
    pubs = {m: s.declare_publisher(f"hb/tick/{m}", express=True, priority=P,
                                   congestion_control=B) for m in ("callback", "fifo")}
    ctl = s.declare_publisher("hb/ctl", express=True, congestion_control=B)
    res = {}
    p = subprocess.Popen([sys.executable, __file__, "--peer", ep, str(a.busy_hold_us),
                          str(a.busy_free_us)], env=os.environ.copy())
    try:
        for r in range(a.rounds):
            for mode in (("callback", "fifo") if r % 2 == 0 else ("fifo", "callback")):
                acks = Waiter(s, "hb/ack", mode)
                while not (ctl.matching_status.matching and
                           pubs[mode].matching_status.matching):
                    time.sleep(0.05)  # the peer has connected and subscribed
                ctl.put(f"{mode} {a.n}".encode())
                time.sleep(0.2)  # the peer reads its control key every 10 ms
                rts = []
                c0 = time.process_time()
                for i in range(a.n):
                    t0 = time.perf_counter()
                    pubs[mode].put(b"%d" % i)
                    acks.get()
                    rts.append(time.perf_counter() - t0)
                cpu_a = time.process_time() - c0
                cpu_b = float(acks.get().payload.to_bytes().split()[1])
                acks.close()
                res.setdefault(mode, []).append((rts, cpu_a, cpu_b))
        ctl.put(b"quit")
        p.wait(10)
    finally:
        stop[0] = True
        if p.poll() is None:
            p.kill()
        s.close()
    for mode, rows in res.items():
        for rts, cpu_a, cpu_b in rows:
            q = statistics.quantiles(rts, n=10)
            print(f"{mode:9s} round trip p50 {statistics.median(rts) * 1e6:6.0f} µs, p90 "
                  f"{q[8] * 1e6:6.0f}, mean {statistics.fmean(rts) * 1e6:6.0f}; CPU per round "
                  f"trip A {cpu_a / a.n * 1e6:4.0f} µs, B {cpu_b / a.n * 1e6:4.0f} µs")
    print(f"load after: {open('/proc/loadavg').read().strip()}")


if __name__ == "__main__":
    sys.exit(main())
