"""The companion against the wall clock: ``sitl companion`` without ``--lockstep``
(:func:`run_realtime`) and the standard link's loop (vtrack/companion/standard_link.py),
with what keeps a real-time loop on time on a shared machine and what measures it.

**What stalled it** (py-spy ``--native --idle`` on the companion of ``sitl run --realtime``
with both cores busy, docs/REAL_DRONE.md "Real time"): zenoh's receiving thread spent
about half its samples in ``PyGILState_Ensure``, waiting for the GIL to run the
companion's queue callbacks, which were called directly on it (``indirect=False``, for
lockstep's arrival order).  Every sample of the link — the camera's frames too, whose
channel needs no GIL — then waited behind the interpreter: 58 of 750 frames reached
the companion, exposure → command 365 ms median, and the vehicle's offboard-loss
failsafe took over.  In real time the order across keys does not matter, so the queues
are filled from zenoh-python's own callback thread instead (``indirect=True``,
:class:`vtrack.companion.links.Links`); the receiving thread never waits for Python.

:func:`tune_runtime` then does what a real-time Python process should once it has
started: ``gc.freeze()`` (the start-up objects — OpenCV, NumPy, pymavlink's tables — are
never scanned again, so a full collection is short), a larger generation-0 threshold
(fewer collections: the loop allocates small short-lived objects), a 1 ms GIL switch
interval instead of 5 ms (a thread waiting for the GIL — the callback thread with a
sample, the control thread at its deadline — gets it sooner), and one OpenCV thread
(vision runs on a worker thread of its own; OpenCV's pool on a 2-core box competes
with the control thread and the vehicle).

**Deadlines, not naps**: a control period starts at its deadline (one wait until it);
periods missed by a stall are skipped, never run back to back on the same telemetry;
each period's lateness is measured (:class:`RealtimeStats`).  A vision result ends the
wait early: it is used by a period run at once (``control_periods_for_vision``), not up
to a period later; the vision worker takes each frame as it lands, not at a period.

**Exposure → command in wall time** (``exposure_to_command_wall_ms``): the vehicle's
frame times are sim time; the companion maps them to its own monotonic clock from
telemetry arrivals (:class:`vtrack.companion.standard.StreamClock` with the ODOMETRY time
as the stream time: the least ``arrival − t`` over 2 s is the fastest sample), and
measures from the mapped exposure to the moment the command is handed to zenoh.  It
holds the vehicle's render/encode time, transport, the wait for the vision worker,
vision and the wait for the next period.  At ``--speed`` ≠ 1 the map does not hold.
"""

from __future__ import annotations

import gc
import math
import queue
import sys
import threading
import time
from array import array

import numpy as np

__all__ = ["tune_runtime", "RealtimeStats", "run_realtime", "next_deadline", "LogHistogram",
           "compact_series"]


class LogHistogram:
    """A fixed-memory record of a per-period figure (ms ≥ 0) over a run of any length: a
    histogram of log-spaced bins (``rel`` relative width, 0.5 % by default: percentiles
    within ±0.25 % of the value, exact below ``lo``), the exact count, max and last value.
    A 1 h real-time flight appends ~900 000 control-period latenesses: as a list of floats
    that is ~29 MB growing at 8 kB/s (bench/soak.py saw the companion's RSS climb); this
    stays at ``8 · bins`` bytes."""

    def __init__(self, lo: float = 1e-3, hi: float = 1e6, rel: float = 0.005):
        self.lo, self.k = float(lo), 1.0 / math.log1p(rel)
        self.bins = np.zeros(int(math.log(hi / lo) * self.k) + 2, dtype=np.int64)
        self.n, self.max, self.last = 0, -math.inf, None

    def append(self, x: float):
        x = float(x)
        i = 0 if x <= self.lo else min(len(self.bins) - 1,
                                        1 + int(math.log(x / self.lo) * self.k))
        self.bins[i] += 1
        self.n += 1
        self.last = x
        if x > self.max:
            self.max = x

    def __len__(self):
        return self.n

    def count_over(self, x: float) -> int:
        """Values above ``x`` (to the bin: exact for a bin edge)."""
        i = 0 if x <= self.lo else 1 + int(math.log(x / self.lo) * self.k)
        return int(self.bins[min(len(self.bins), i + 1):].sum())

    def percentile(self, q: float) -> float:
        """The q-th percentile (0..100), the geometric middle of its bin (≤ max)."""
        if self.n == 0:
            raise ValueError("no values")
        rank = max(1, math.ceil(q / 100.0 * self.n))
        i = int(np.searchsorted(np.cumsum(self.bins), rank))
        if i == 0:
            return min(self.lo, self.max)
        mid = self.lo * math.exp((i - 0.5) / self.k)
        return min(mid, self.max)


def compact_series(xs) -> array:
    """A per-frame series (vision ms, exposure → command ms) as float32 in an
    ``array``: 4 bytes a value instead of a float object and a list slot (32), with the
    list's append/len/[-1] and NumPy's buffer protocol (percentiles unchanged to float32's
    7 digits).  A real-time loop swaps its companion's lists for these at its start."""
    return xs if isinstance(xs, array) else array("f", xs)


def tune_runtime(switch_interval_s: float = 0.001, gen0: int = 50_000) -> dict:
    """Once start-up is done (imports, reference, sessions): what keeps a real-time
    process on time (module docstring).  Returns what it set, for the exit summary."""
    out = {"switch_interval_s": switch_interval_s, "gc_gen0_threshold": gen0}
    gc.collect()
    gc.freeze()
    out["gc_frozen_objects"] = gc.get_freeze_count()
    _, g1, g2 = gc.get_threshold()
    gc.set_threshold(gen0, g1, g2)
    sys.setswitchinterval(switch_interval_s)
    import cv2

    from vtrack.wire.images import one_opencv_thread

    one_opencv_thread()
    out["opencv_threads"] = cv2.getNumThreads()
    return out


def next_deadline(deadline: float, period: float, now: float) -> tuple[float, int]:
    """The next period's start after the one due at ``deadline`` has run at ``now``
    (wall s): ``deadline + period``, or, when a stall made the loop miss whole periods,
    the first one still ahead of ``now`` on the same grid.  Returns (next deadline,
    periods skipped)."""
    nxt = deadline + period
    if nxt >= now:
        return nxt, 0
    missed = int((now - nxt) // period) + 1
    return nxt + missed * period, missed


class RealtimeStats:
    """Per-period lateness (wall ms a period started after its deadline), periods skipped
    by stalls, and exposure → command in wall ms (module docstring)."""

    def __init__(self, window_s: float = 2.0):
        from vtrack.companion.standard import StreamClock

        self.clock = StreamClock(window_s=window_s, jump_s=1.0)
        self.late_ms = LogHistogram()  # per period: fixed memory (a run may last hours)
        self.skipped = 0
        self.extra = 0  # periods run at once for a fresh vision result
        self.e2c_wall_ms = compact_series([])
        self._t_seen = None
        self._n_e2c = 0
        self.tuning: dict = {}

    def period(self, deadline: float, now: float):
        self.late_ms.append(1e3 * (now - deadline))

    def wait(self, deadline: float, period: float, results: queue.Queue, fresh: list):
        """One turn of a real-time loop: asleep until ``deadline`` unless a vision result
        comes first (appended to ``fresh``: a period runs at once for it, the deadline
        stays).  Returns (next deadline, run a control period now?)."""
        now = time.perf_counter()
        if now < deadline:
            try:
                fresh.append(results.get(timeout=deadline - now))
            except queue.Empty:
                return deadline, False
            self.extra += 1
            return deadline, True
        self.period(deadline, now)
        deadline, skipped = next_deadline(deadline, period, now)
        self.skipped += skipped
        return deadline, True

    def telemetry(self, t_sim: float, arrival_wall: float):
        """A new vehicle time (ODOMETRY) seen at ``arrival_wall``: the sim → wall map."""
        if self._t_seen is None or t_sim > self._t_seen:
            self._t_seen = t_sim
            self.clock.add(t_sim, arrival_wall)

    def commanded(self, comp, sent_wall: float):
        """After a control period: a setpoint computed with a new frame was handed over at
        ``sent_wall``: its exposure (sim) through the map, to wall ms."""
        n = len(comp.exposure_to_command_ms)
        if n > self._n_e2c and self.clock.n:
            t_exp = comp.t - comp.exposure_to_command_ms[-1] * 1e-3
            self.e2c_wall_ms.append(1e3 * (sent_wall - self.clock.exposure(t_exp)))
        self._n_e2c = n

    def as_dict(self) -> dict:
        def pct(xs):
            if not xs:
                return None
            a = np.asarray(xs, dtype=float)
            return {"n": int(a.size), "p50": float(np.percentile(a, 50)),
                    "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
                    "max": float(a.max())}

        h = self.late_ms
        late = None if not h.n else {"n": h.n, **{f"p{q}": h.percentile(q) for q in (50, 90, 99)},
                                     "max": h.max}
        return {"exposure_to_command_wall_ms": pct(self.e2c_wall_ms),
                "control_late_ms": late,
                "control_periods_skipped": self.skipped,
                "control_periods_for_vision": self.extra,
                "control_stalls_over_50ms": h.count_over(50.0) if h.n else 0,
                "runtime": self.tuning}


def run_realtime(comp, links, args, stop, stages):
    """Control periods at ``control_rate_hz`` of wall time; vision on a worker thread that
    takes the newest frame itself as soon as it lands (older ones are dropped), so a frame
    in progress never delays a command; a vision result wakes the control thread, which
    runs an extra period with it at once (the grid of deadlines unchanged)."""
    from vtrack.companion.links import CommandWorker
    from vtrack.companion.process import _publish_state, _vehicle_lost

    results: queue.Queue = queue.Queue()
    to_log: queue.Queue = queue.Queue()  # frames for the recorder (control thread only)
    rts = comp.realtime = RealtimeStats()
    # per-frame series in 4 bytes a value: a real-time run may last hours (bench/soak.py)
    comp.vision_ms = compact_series(comp.vision_ms)
    comp.exposure_to_command_ms = compact_series(comp.exposure_to_command_ms)

    def vision_loop():
        while not stop.is_set():
            got = links.take_frames()  # (the camera's ring holds the newest only)
            if not got:
                time.sleep(0.001)
                continue
            comp.counts["frames_in"] += len(got)
            data, meta, meta_json = got[-1]
            comp.last_frame = (data, meta)
            if comp.recorder is not None:
                to_log.put((meta.t_exposure_s, data, meta_json))
            vis = comp.vision
            if vis is not None:
                t0 = time.perf_counter()
                r = vis.process(data, meta)
                comp.vision_ms.append(1e3 * (time.perf_counter() - t0))
                results.put(r)

    worker = threading.Thread(target=vision_loop, name="vision", daemon=True)
    worker.start()
    if links.worker is None:
        links.worker = CommandWorker(comp)
    rts.tuning = tune_runtime()
    period = 1.0 / comp.cfg.control_rate_hz
    deadline, last_state = time.perf_counter(), -1.0
    fresh: list = []
    try:
        while not stop.is_set():
            links.serve_commands(comp)
            deadline, run = rts.wait(deadline, period, results, fresh)
            if not run:
                continue
            t_before = comp.t
            links.drain_tel(comp, stages)
            if comp.t > t_before:
                rts.telemetry(comp.t, time.perf_counter())
            if links.alive.lost(time.perf_counter()):
                if not _vehicle_lost(comp, links, args):
                    return
            links.drain_logged(comp)
            while not to_log.empty():
                item = to_log.get()
                if comp.recorder is not None:
                    comp.recorder.frame(*item)
            while not results.empty():
                fresh.append(results.get())
            for r in fresh:
                comp.on_vision(r)
            fresh.clear()
            with stages("control"):
                pkts = comp.tick({"step": comp.counts["ticks"],
                                  "t_ns": int(round(comp.t * 1e9))})
            links.send(pkts)
            rts.commanded(comp, time.perf_counter())
            last_state = _publish_state(comp, links, last_state)
            if args.duration and comp.t >= args.duration:
                break
    finally:
        stop.set()
        worker.join(timeout=2)
