"""``sitl fleet``: several vehicles in one world — one process, one leader, one clock.

Where the physics runs (issue 16): one process steps every airframe (a
:class:`~vtrack.vehicle.vehicle_sim.VehicleSim` each, sharing one
:class:`~vtrack.vehicle.world.leader.Leader`) with one clock.  Lockstep is then
deterministic by construction — each airframe sees exactly what a single vehicle process
would, at the same simulated instants — and the world's state (the leader, every
follower's position for the separation check) lives in one place; a vehicle process per
airframe would need its own world copy and a cross-process barrier per tick.  The cost:
one core for all airframes (bench/fleet.py measures both layouts).

Each airframe keeps its own identity, exactly as N ``sitl vehicle --sysid N`` would:
- zenoh key space ``<fleet>/vehicle/<sysid>/…`` (vtrack/wire/keys.py), all on one session
  listening by default on every vehicle's own endpoint (tcp/127.0.0.1:7447 + sysid − 1);
- UDP MAVLink links, PX4 SITL's multi-instance convention: instance i = sysid − 1 sends to
  127.0.0.1:14550 + i (QGroundControl, MAVProxy) and 127.0.0.1:14540 + i (MAVSDK);
- its own lockstep clock keys: each period the process publishes a tick on every
  vehicle's ``clock`` (with that vehicle's frame count) and waits until
  ``--lockstep-clients`` clients of *each* vehicle have acknowledged on its ``clock/ack``
  (its companion, and ``sitl run``'s ground station); then every airframe integrates the
  period.  **Pipelined** (``--lockstep-pipeline``, the default through the scenario's
  ``run.lockstep_pipeline``), as ``sitl vehicle``: at tick S a vehicle waits only for its
  computing clients' acks of S − 1 (a holder's of S) and integrates period S while its
  companion computes S; every ``mavlink/out`` sample carries the first tick that may use
  it (:func:`vtrack.wire.lockstep.tel_stamp`), so a companion computing S never reads the
  state of S + 1 (docs/MAVLINK.md, Clock modes: the same three rules, the same bytes).
  Each tick carries its telemetry (``"telemetry": true``,
  :class:`vtrack.wire.lockstep.TickTelemetry`), re-published ticks too, and each
  vehicle renders on a worker thread (``--render-thread``): a tick counts the frames
  exposed in the period before last, as ``sitl vehicle``'s.

Vehicles come from a fleet scenario's ``[[followers]]`` (vtrack/config/fleet.py) or, with
``--count N``, from N copies of a scenario's one follower (sysid ``--first-sysid`` + i,
each ``--spacing`` m further east): the camera-less benches.

In real time (``--clock realtime``) the exit summary reports how late the loop fell behind
the wall clock after each physics step (:class:`Lateness`: p50 / p99 / p99.9 / max, and the
steps later than 5 ms); ``--rt-priority P`` runs the process in SCHED_RR (docs/FLEET.md,
"Real time": what it takes to hold 16 and more camera-less vehicles at 1×).  Per-vehicle summaries (as
``sitl vehicle --stats-out``) go to ``--stats-dir``/vehicle-<sysid>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import time
from pathlib import Path

from vtrack.wire import keys
from vtrack.wire.lockstep import Tick, TickTelemetry, tel_stamp
from vtrack.wire.timing import thread_cpu

from .vehicle_process import (IN_BYTES, IN_SAMPLES, MAX_ATTACHED, UdpLink, _await_acks,
                              _in_channel, _param, _zenoh_error, default_endpoint,
                              endpoints_line)

__all__ = ["FleetSim", "Lateness", "build_parser", "main", "LATE_MS"]

LATE_MS = 5.0  # real time: a step later than this behind the wall clock is counted


class Lateness:
    """Real time: how late each physics step's result was against the wall clock, ms
    (``wall − wall0 − t/speed`` once the step is done, 0 when it was early), as a
    histogram of 0.05 ms bins up to 100 ms (one list index a step, no allocation in the
    loop), so a run of any length gives its p50 / p99 and exact max."""

    BIN_MS = 0.05
    NBINS = 2000

    def __init__(self):
        self.hist = [0] * (self.NBINS + 1)  # the last bin: over 100 ms
        self.n = 0
        self.max_ms, self.at_s, self.over = 0.0, None, 0

    def add(self, late_ms: float, t: float) -> None:
        self.n += 1
        if late_ms <= 0.0:
            self.hist[0] += 1
            return
        self.hist[min(self.NBINS, int(late_ms / self.BIN_MS))] += 1
        if late_ms > self.max_ms:
            self.max_ms, self.at_s = late_ms, t
        if late_ms > LATE_MS:
            self.over += 1

    def percentile(self, q: float) -> float | None:
        """The upper edge of the bin holding the ``q``-th percentile, ms (0 if early;
        beyond 100 ms, the max: an upper bound)."""
        if not self.n:
            return None
        want, acc = q / 100.0 * self.n, 0
        for i, c in enumerate(self.hist):
            acc += c
            if acc >= want:
                if i == self.NBINS:
                    return self.max_ms
                return 0.0 if i == 0 and c else min((i + 1) * self.BIN_MS, self.max_ms)
        return self.max_ms

    def as_dict(self) -> dict:
        return {"late_max_ms": self.max_ms, "late_max_at_s": self.at_s,
                "late_p50_ms": self.percentile(50), "late_p99_ms": self.percentile(99),
                "late_p999_ms": self.percentile(99.9),
                f"steps_late_over_{LATE_MS:g}ms": self.over, "steps": self.n}


class FleetSim:
    """N airframes in one world: one leader, one clock (``dt`` and step index shared).
    ``vehicles``: ``[(sysid, scenario)]``; the other arguments are VehicleSim's."""

    def __init__(self, vehicles, start="ground", home=None, params=None, camera=True,
                 camera_rate=None):
        from .telemetry import Home
        from .vehicle_sim import VehicleSim

        if not vehicles:
            raise ValueError("a fleet needs at least one vehicle")
        ids = [s for s, _ in vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"sysids must differ, got {ids}")
        # one world: the followers' cameras draw one Scene (ground, markers, the leader's
        # plate; ≈ 0.9 s and its textures each), built once per distinct look; each
        # camera's own sensor noise (seed + sysid − 1: vehicle 1 draws as it would alone)
        from .camera.camera_protocol import CameraComponent
        from .camera.render import Scene
        from .camera.sensor import CameraSensor

        scenes: dict = {}
        self.sims = []
        for sysid, sc in vehicles:
            sim = VehicleSim(sc, sysid, start, home or Home(), params, camera=False,
                             camera_rate=camera_rate)
            if camera:
                look = repr((sc.camera.color, sc.seed, sc.ground, sc.leader, sc.mode))
                if look not in scenes:
                    scenes[look] = Scene.from_scenario(sc)
                sim.camera = CameraSensor.from_scenario(
                    dataclasses.replace(sc, seed=sc.seed + sysid - 1), scenes[look])
                sim.camera_mav = CameraComponent.from_scenario(sc, sysid, fps=camera_rate)
            self.sims.append(sim)
        self.scenes = len(scenes)
        dts = {s.dt for s in self.sims}
        if len(dts) != 1:
            raise ValueError("every airframe of a fleet steps at one physics rate "
                             f"(vehicle.physics_rate_hz), got {sorted(1 / d for d in dts)}")
        leader = self.sims[0].leader
        for s in self.sims[1:]:
            s.leader = leader  # one world: the same leader object for every camera and truth
        self.dt = self.sims[0].dt

    @property
    def k(self) -> int:
        return self.sims[0].k

    @property
    def t(self) -> float:
        return self.sims[0].t

    def positions(self):
        """{sysid: x_IF_I} (m, NED) of every airframe now."""
        return {s.sysid: s.q.x.copy() for s in self.sims}


class SeparationMonitor:
    """Distances between every pair of airframes (m, between body origins in I), checked
    at simulated times: the closest pair seen, and an event ``[t_s, text]`` when a pair
    comes closer than ``min_m`` and when it is apart again (0: only the closest kept)."""

    def __init__(self, min_m: float = 0.0):
        self.min_m = float(min_m)
        self.closest = (float("inf"), None, None)  # (m, (a, b), t_s)
        self.below: set = set()
        self.events: list = []

    def check(self, t: float, positions: dict) -> list:
        import numpy as np

        ids = sorted(positions)
        new = []
        if len(ids) < 2:
            return new
        # every pair's distance at once (N airframes: N(N−1)/2 pairs, one NumPy call)
        X = np.array([positions[s] for s in ids], dtype=float)
        D = np.sqrt(((X[:, None, :] - X[None, :, :]) ** 2).sum(axis=2))
        iu = np.triu_indices(len(ids), 1)
        dist = D[iu]
        j = int(np.argmin(dist))
        if dist[j] < self.closest[0]:
            self.closest = (float(dist[j]), (ids[iu[0][j]], ids[iu[1][j]]), t)
        if self.min_m <= 0:
            return new
        # only the pairs below the bound, or that were: Python for a few pairs, not N²
        near = {(ids[iu[0][n]], ids[iu[1][n]]) for n in np.nonzero(dist < self.min_m)[0]}
        at = {s: n for n, s in enumerate(ids)}
        for a, b in sorted(near | self.below):
            d = float(D[at[a], at[b]]) if a in at and b in at else float("inf")
            if d < self.min_m and (a, b) not in self.below:
                self.below.add((a, b))
                new.append([t, f"separation: vehicles {a} and {b} {d:.2f} m apart, "
                               f"closer than {self.min_m:g} m"])
            elif d >= self.min_m and (a, b) in self.below:
                self.below.discard((a, b))
                new.append([t, f"separation: vehicles {a} and {b} {d:.2f} m apart again"])
        self.events += new
        return new

    def as_dict(self) -> dict:
        d, pair, t = self.closest
        return {"min_separation_m": self.min_m,
                "closest_m": d if pair else None, "closest_pair": list(pair) if pair else None,
                "closest_at_s": t, "events": self.events[-200:]}


def clones(sc, n: int, first_sysid: int = 1, spacing_m: float = 5.0):
    """``[(sysid, scenario)]``: ``n`` copies of ``sc``'s follower, each ``spacing_m``
    further east (I's y axis) than the one before."""
    out = []
    for i in range(n):
        x = list(sc.vehicle.initial_position_m)
        x[1] += i * spacing_m
        out.append((first_sysid + i, dataclasses.replace(
            sc, vehicle=dataclasses.replace(sc.vehicle, initial_position_m=x))))
    return out


def build_parser(prog="sitl fleet") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Several simulated vehicles in one "
                                 "world (one leader, one clock), each its own MAVLink "
                                 "identity on zenoh and UDP.")
    from vtrack.wire.mav import add_signing_argument
    add_signing_argument(ap)
    ap.add_argument("--scenario", default="formation",
                    help="a fleet scenario ([[followers]]) or, with --count, any scenario "
                         "(default formation)")
    ap.add_argument("--count", type=int, default=0,
                    help="N copies of the scenario's follower instead of its [[followers]]")
    ap.add_argument("--first-sysid", type=int, default=1, help="with --count: the first sysid")
    ap.add_argument("--spacing", type=float, default=5.0,
                    help="with --count: metres east between copies (default 5)")
    ap.add_argument("--fleet", default=keys.DEFAULT_FLEET, help="zenoh key prefix (default vtrack)")
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="zenoh endpoint to listen on (repeatable; default every "
                         "vehicle's own, tcp/127.0.0.1:7447 shifted by its sysid − 1)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to connect to, e.g. a router (repeatable)")
    ap.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file")
    ap.add_argument("--clock", choices=("realtime", "lockstep", "free"), default="realtime")
    ap.add_argument("--speed", type=float, default=1.0, help="real-time factor in realtime mode")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="P",
                    help="realtime: run this process (every thread) in the kernel's "
                         "real-time class, SCHED_RR at priority 1..99 (as chrt -r P; needs "
                         "root or CAP_SYS_NICE): the CPU a real-time world is promised on a "
                         "shared machine (docs/FLEET.md); default 0 (off)")
    ap.add_argument("--lockstep-clients", type=int, default=1,
                    help="clients of *each* vehicle that acknowledge its ticks (default 1)")
    ap.add_argument("--lockstep-period", type=float, default=0.01,
                    help="sim seconds between lockstep ticks (default 0.01)")
    ap.add_argument("--lockstep-timeout", type=float, default=30.0,
                    help="silence (wall s) of a vehicle's client before giving up (default 30)")
    ap.add_argument("--lockstep-pipeline", action=argparse.BooleanOptionalAction, default=None,
                    help="pipelined lockstep, as sitl vehicle's: each vehicle integrates a "
                         "period while its clients compute; their commands apply one period "
                         "later (default: the scenario's run.lockstep_pipeline)")
    ap.add_argument("--lockstep-lead", type=int, default=1, metavar="P",
                    help="lockstep: a vehicle whose clients have answered integrates its "
                         "period and ticks again while the others still compute, at most P "
                         "periods ahead of the slowest (default 1; 0: every vehicle waits "
                         "for all); the bytes of each vehicle are the same either way")
    ap.add_argument("--no-udp", action="store_true", help="no UDP MAVLink links")
    ap.add_argument("--start", choices=("ground", "air"), default="ground")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many simulated seconds (default 0: until stopped)")
    ap.add_argument("--no-camera", action="store_true", help="do not render camera frames")
    ap.add_argument("--render-thread", action=argparse.BooleanOptionalAction, default=True,
                    help="render and encode each vehicle's frames on a worker thread of its "
                         "own while the physics steps on, as sitl vehicle's (default on; in "
                         "lockstep a frame is published one tick later than inline, before "
                         "the tick that counts it)")
    ap.add_argument("--render-threads", type=int, default=0, metavar="N",
                    help="with --render-thread: the cameras spread over N worker threads "
                         "(vehicle i renders on thread i mod N, each camera's frames in "
                         "order); default 0: a thread per vehicle")
    ap.add_argument("--switch-interval", type=float, default=0.0, metavar="S",
                    help="the GIL's switch interval (sys.setswitchinterval) in lockstep: "
                         "how long a thread woken by an ack may wait for the GIL while a "
                         "render thread holds it; default 0: CPython's 5 ms")
    ap.add_argument("--camera-rate", type=float, help="frames per second (default: scenario's)")
    ap.add_argument("--truth-rate", type=float, default=50.0,
                    help="ground-truth samples per second per vehicle (default 50, 0 = off)")
    ap.add_argument("--param", action="append", type=_param, default=[], metavar="NAME=VALUE",
                    help="a flight-controller parameter for every vehicle (repeatable)")
    ap.add_argument("--home", default="47.397742,8.545594,488.0", metavar="LAT,LON,ALT")
    ap.add_argument("--min-separation", type=float, default=0.0, metavar="M",
                    help="any two vehicles closer than M metres is an event (default: the "
                         "scenario's min_separation_m)")
    ap.add_argument("--stats-out", metavar="FILE", help="the fleet's exit summary as JSON")
    ap.add_argument("--stats-dir", metavar="DIR",
                    help="each vehicle's exit summary as DIR/vehicle-<sysid>.json")
    return ap


def _check(a) -> str | None:
    import math
    for flag in ("speed", "lockstep_period", "lockstep_timeout", "spacing"):
        v = getattr(a, flag)
        if not math.isfinite(v) or v <= 0:
            return f"--{flag.replace('_', '-')} {v:g}: must be a finite number > 0"
    if a.count < 0 or (a.count and not 1 <= a.first_sysid <= 256 - a.count):
        return f"--count {a.count} from --first-sysid {a.first_sysid}: sysids are 1..255"
    if not math.isfinite(a.switch_interval) or not 0 <= a.switch_interval <= 0.1:
        return f"--switch-interval {a.switch_interval:g}: 0 (CPython's) or up to 0.1 s"
    if a.render_threads < 0:
        return f"--render-threads {a.render_threads}: 0 (a thread per vehicle) or more"
    if a.lockstep_clients < 1:
        return f"--lockstep-clients {a.lockstep_clients}: at least 1"
    if a.rt_priority:
        if not 1 <= a.rt_priority <= 99:
            return f"--rt-priority {a.rt_priority}: must be 1..99"
        if a.clock != "realtime":
            return "--rt-priority goes with --clock realtime"
    return None


def _realtime_setup(a) -> dict:
    """Real time, once start-up is done: what keeps a Python loop on time (as the
    real-time companion's tune_runtime, which this layer may not import): the start-up
    objects frozen out of the collector's scans (a full collection otherwise walks
    NumPy's, pymavlink's and zenoh's objects: milliseconds), fewer generation-0
    collections, a 1 ms GIL switch interval.  (SCHED_RR, ``--rt-priority``, is set in
    :func:`main` before any thread starts: zenoh's threads inherit it.)  Returns what it
    set, for the exit summary."""
    import gc

    out = {"sched": f"SCHED_RR {a.rt_priority}" if a.rt_priority else "SCHED_OTHER"}
    gc.collect()
    gc.freeze()
    _, g1, g2 = gc.get_threshold()
    gc.set_threshold(50_000, g1, g2)
    sys.setswitchinterval(0.001)
    out.update({"gc_frozen_objects": gc.get_freeze_count(), "gc_gen0_threshold": 50_000,
                "switch_interval_s": 0.001})
    return out


def load_vehicles(a):
    """``[(sysid, scenario)]`` of the command line; raises ScenarioError or ValueError."""
    from vtrack import config as scn
    from vtrack.config.fleet import follower_scenarios

    table, path = scn.load_table(a.scenario)
    sc = scn.parse(table, str(path))
    if a.count:
        return clones(sc, a.count, a.first_sysid, a.spacing)
    if not sc.followers:
        raise ValueError(f"{path}: no [[followers]]: a fleet scenario lists them (or give "
                         "--count N for copies of its one follower)")
    return follower_scenarios(table, str(path))


class _AckHub:
    """Every vehicle's ``clock/ack`` on one subscriber, and the world's one wait.

    One wildcard subscriber (``<fleet>/vehicle/*/clock/ack``) into a
    :class:`vtrack.wire.handoff.HandoffChannel`, as ``sitl vehicle``'s ack channel: zenoh's
    receive thread queues an ack on the Rust side (no Python, no GIL on that thread; a
    callback per vehicle took the GIL there for every ack, ≈ 1500 a second for three
    followers), and the world's loop blocks in ``recv()``, which releases the GIL, until
    any vehicle's ack, any ``mavlink/in`` sample (:meth:`set`, from zenoh's thread), a
    finished render (:meth:`set`, from the render thread) or a UDP datagram (the channel's
    waker, which select()s on ``sockets``) ends it.  Event-like for the loop and the
    render pool: :meth:`set`, :meth:`wait`, :meth:`clear` (latched: a set while the loop
    was busy ends its next wait at once).  The samples read are sorted into a queue per
    vehicle by their key (:meth:`queue`: each vehicle's acks in their order); a key of no
    vehicle of the fleet is counted (``foreign``) and dropped.  Bounded: the ring holds at
    most 256 samples a vehicle (zenoh drops the oldest beyond), and the loop empties it
    into the queues at every look; a queue holds what its vehicle has not read yet (the
    acks of a vehicle held back by ``--lockstep-lead``: a tick's worth)."""

    def __init__(self, session, fleet: str, sysids, sockets=()):
        import collections

        from vtrack.wire.handoff import HandoffChannel

        self._pre, self._suf = keys.vehicle_prefix("", fleet), "/clock/ack"
        self.ch = HandoffChannel(session, keys.key("clock/ack", "*", fleet),
                                 capacity=256 * max(1, len(sysids)), sockets=sockets,
                                 # a wildcard is not put on: wakes go to a key it matches
                                 # that is no vehicle's (sysids are numbers)
                                 wake_key=keys.key("clock/ack", "wake", fleet))
        self._q = {str(s): collections.deque() for s in sysids}
        self.foreign = 0

    def queue(self, sysid: int) -> "_AckQueue":
        return _AckQueue(self, self._q[str(sysid)])

    def pump(self) -> None:
        """Every sample the ring holds, into its vehicle's queue."""
        ch, pre, suf = self.ch, self._pre, self._suf
        while (smp := ch.try_recv()) is not None:
            k = str(smp.key_expr)
            q = self._q.get(k[len(pre):-len(suf)]) if k.startswith(pre) and \
                k.endswith(suf) else None
            if q is None:
                self.foreign += 1
            else:
                q.append(smp)

    # -- Event-like: the world's one wait --------------------------------------------------
    def set(self) -> None:
        self.ch.set()

    def clear(self) -> None:
        self.ch.clear()

    def is_set(self) -> bool:
        return self.ch.pending

    def wait(self, timeout: float) -> bool:
        """Until an ack is queued, a :meth:`set` (True) or ``timeout`` s (False; late by up
        to the channel's waker period, vtrack/wire/handoff.py)."""
        if self.ch.pending:
            return True
        got = self.ch.wait(timeout)
        return got or self.ch.pending

    def close(self) -> None:
        self.ch.close()


class _AckQueue:
    """One vehicle's acks from the :class:`_AckHub` (the reading interface of
    vtrack.wire.bounded's channels: ``try_recv``, ``wait``)."""

    def __init__(self, hub: _AckHub, q):
        self._hub, self._q = hub, q

    def try_recv(self):
        if not self._q:
            self._hub.pump()
            if not self._q:
                return None
        return self._q.popleft()

    def wait(self, timeout: float) -> bool:
        """For a reader of this one vehicle (vehicle_process._await_acks, which empties it
        before each wait): a queued ack, or the next sample or wake of any vehicle."""
        if self._q:
            return True
        got = self._hub.wait(timeout)
        self._hub.clear()
        return got


class _RenderPool:
    """One render thread (a single-worker executor: each camera's frames in order) whose
    every finished render sets the world's wake event, so the lockstep wait publishes a
    frame the moment it is ready, as an ack or an input wakes it (it polled every 1 ms
    while a frame the last tick counts was rendering)."""

    def __init__(self, wake, name: str):
        from concurrent.futures import ThreadPoolExecutor
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=name)
        self._wake = wake

    def _done(self, _fut) -> None:
        self._wake.set()

    def submit(self, fn, *args):
        fut = self._pool.submit(fn, *args)
        if self._wake is not None:
            fut.add_done_callback(self._done)
        return fut

    def shutdown(self, wait: bool = True) -> None:
        self._pool.shutdown(wait=wait)


class _Port:
    """One vehicle's zenoh keys, UDP links and counters."""

    def __init__(self, session, sim, fleet: str, links, wake=None):
        import zenoh

        from vtrack.wire.wake import WakeChannel

        k = lambda s: keys.key(s, sim.sysid, fleet)  # noqa: E731
        self.sim, self.links = sim, links
        self.pub_out = session.declare_publisher(
            k("mavlink/out"), express=True, priority=zenoh.Priority.INTERACTIVE_HIGH,
            congestion_control=zenoh.CongestionControl.BLOCK)
        self.pub_cam = session.declare_publisher(
            k("camera/jpeg"), congestion_control=zenoh.CongestionControl.BLOCK)
        self.pub_truth = session.declare_publisher(  # never dropped (vehicle_process.py)
            k("truth"), congestion_control=zenoh.CongestionControl.BLOCK)
        self.pub_clock = session.declare_publisher(
            k("clock"), express=True, priority=zenoh.Priority.INTERACTIVE_HIGH,
            congestion_control=zenoh.CongestionControl.BLOCK)
        if wake is not None:  # the world's one ack subscriber, sorted by vehicle (_AckHub)
            self.acks = wake.queue(sim.sysid)
        else:
            self.acks = WakeChannel()  # a subscriber of its own, called on zenoh's thread
            self.ack_sub = session.declare_subscriber(k("clock/ack"), self.acks.handler())
        # mavlink/in, bounded as sitl vehicle's; each sample wakes the wait for acks as
        # an ack does (vehicle_process._in_channel), so that wait need not poll every 1 ms
        # for input (only the UDP sockets are not woken: 1 ms with UDP links)
        self.sub_in = _in_channel(IN_SAMPLES, IN_BYTES,
                                  wake.set if wake is not None else self.acks.wake)
        self.in_sub = session.declare_subscriber(k("mavlink/in"), self.sub_in.handler())
        self.stats = {"mavlink_in_zenoh": 0, "mavlink_in_udp": 0, "mavlink_out": 0,
                      "frames": 0, "lockstep_ticks": 0, "lockstep_timeouts": 0}
        self.held: list = []
        # lockstep: the tick carries its telemetry (vtrack.wire.lockstep, as sitl vehicle)
        self.tel_ticks = TickTelemetry()
        # lockstep with the render thread: the last tick counts the frames exposed before
        self.due_t: float | None = None
        self.released: dict = {}
        self.tick = None
        self.tick_att: bytes | None = None  # the tick's telemetry, re-published with it
        self.gate = None  # overlapped lockstep: this vehicle's AckGate
        self.attached: dict = {}  # step -> its clients' MAVLink, riding on their acks
        self.step_id = 0
        self.wait0 = self.next_pub = 0.0
        self.done = False

    def drain(self, readable=None) -> int:
        """Inputs from zenoh and UDP; ``readable``: the UDP sockets a select() found ready
        (one syscall for every link of the fleet instead of a failing recvfrom on each,
        ≈ 20 µs apiece), None to try every link."""
        n = 0
        while len(self.sub_in):  # (a deque's length: no lock; most steps have none)
            s = self.sub_in.try_recv()
            if s is None:
                break
            self.stats["mavlink_in_zenoh"] += 1
            self.sim.receive(s.payload.to_bytes())
            n += 1
        for link in self.links:
            if readable is not None and link.sock not in readable:
                continue
            for data, addr in link.recv_all():
                self.stats["mavlink_in_udp"] += 1
                if self.sim.receive(data):
                    link.heard(addr)
                n += 1
        return n

    def publish(self, packets, stamp: int | None = None):
        """One zenoh sample of ``packets`` (lockstep: stamped with the first tick that may
        use it, vtrack.wire.lockstep.tel_stamp), one datagram a packet on UDP."""
        if packets:
            if stamp is None:
                self.pub_out.put(b"".join(packets))
            else:
                self.pub_out.put(b"".join(packets), attachment=tel_stamp(stamp))
        for pkt in packets:
            for link in self.links:
                link.send(pkt)
        self.stats["mavlink_out"] += len(packets)

    def publish_frames(self, frames) -> None:
        for fr in frames:
            self.pub_cam.put(fr.jpeg, attachment=fr.meta.to_json())
            self.stats["frames"] += 1

    def frames_done(self) -> None:
        """Render thread, lockstep: the frames the last tick counts whose renders have
        finished, published now (they reach the companion before it needs them)."""
        if self.due_t is not None:
            self.publish_frames(self.sim.take_frames(before_t=self.due_t, wait=False))

    def frames_due(self) -> int:
        """Render thread, lockstep: frames the last tick counts not yet published."""
        if self.due_t is None or self.sim.render_pool is None:
            return 0
        return self.sim.frames_before(self.due_t)

    def step_once(self, lockstep: bool, truth_every: int, readable=None):
        """Inputs, one physics step, its outputs (held until the tick in lockstep)."""
        self.drain(readable)
        out, frames = self.sim.step()
        if lockstep:
            self.held.extend(out)
        else:
            self.publish(out)
        self.publish_frames(frames)
        self.frames_done()
        if truth_every and self.sim.k % truth_every == 0:
            self.pub_truth.put(self.sim.truth_json())

    def open_tick(self, step_id: int, now: float, pipeline: bool = False,
                  period: float = 0.0):
        """Lockstep tick ``step_id``, as ``sitl vehicle`` publishes it (vehicle_process):
        the frames it counts, the period's packets and the state at the tick (stamped
        ``step_id``), then the tick, carrying exactly those bytes after the replies
        stamped for it (:class:`vtrack.wire.lockstep.TickTelemetry`).  With the render
        thread the tick counts the frames exposed in the period before last (``period``
        s of sim time a period): those still rendering are published as they finish
        while the physics steps on, and waited for at the next tick."""
        sim, n_due = self.sim, 0
        if sim.render_pool is not None:
            if self.due_t is not None:
                self.publish_frames(sim.take_frames(before_t=self.due_t))
            self.due_t = sim.t - period + 1e-9
            self.publish_frames(sim.take_frames(before_t=self.due_t, wait=False))
            n_due = sim.frames_before(self.due_t)
        tel = self.held + sim.emit()
        self.publish(tel, stamp=step_id)
        self.held.clear()
        self.tick = Tick(step_id, int(round(sim.t * 1e9)), self.stats["frames"] + n_due,
                         pipeline, telemetry=True).to_json()
        self.tick_att = self.tel_ticks.attachment(tel)
        self.pub_clock.put(self.tick, attachment=self.tick_att)
        self.step_id, self.wait0, self.next_pub = step_id, now, now + 0.25
        if n_due and not (pipeline and step_id > 0):
            # waited for at once (not pipelined, or the first tick): the clients take
            # this tick's frames before they answer it
            self.publish_frames(sim.take_frames(before_t=self.due_t))

    def replies_while_waiting(self, lockstep: bool) -> None:
        """Answer inputs that came while the clock is held at ``step_id`` (at its sim
        time); lockstep: stamped for the next tick and carried by it (vehicle_process)."""
        replies = self.sim.replies()
        if lockstep:
            self.publish(replies, stamp=self.step_id + 1)
            self.tel_ticks.replied(replies)
        else:
            self.publish(replies)

    def apply_attached(self, step_id: int):
        """The clients' MAVLink for ``step_id`` (on their acks), applied now (pipelined:
        that of the tick before the current one)."""
        if step_id < 0:
            return
        for blob in self.attached.pop(step_id, []):
            self.stats["mavlink_in_attached"] = self.stats.get("mavlink_in_attached", 0) + 1
            self.sim.receive(blob)

    def poll_acks(self, n_clients: int, timeout: float, pipeline: bool = False):
        """Lockstep, without blocking: True once this vehicle's tick ``step_id`` is
        answered, False while waiting (the tick re-published every 0.25 s), None when a
        client it waits for has been silent for ``timeout`` s (as
        vehicle_process._await_acks, whose gate rules these are).  ``pipeline``: after
        tick 0 a computing client's ack of ``step_id`` − 1 answers it, a holder's must be
        of ``step_id`` (:meth:`vtrack.wire.lockstep.AckGate.waiting_for`, ``lag`` = 1)."""
        from vtrack.wire.lockstep import AckGate, BadSample, parse_ack

        now = time.perf_counter()
        lag = 1 if pipeline and self.step_id > 0 else 0
        if self.gate is None:
            self.gate = AckGate({}, admit=n_clients, started=now)
        while (smp := self.acks.try_recv()) is not None:
            try:
                ack = parse_ack(smp.payload.to_bytes())
                if self.gate.offer(ack, now) and ack.step is not None and \
                        smp.attachment is not None and \
                        self.step_id - lag <= ack.step <= self.step_id + 1:
                    blob = smp.attachment.to_bytes()  # as vehicle_process._await_acks
                    if len(blob) <= MAX_ATTACHED:
                        self.attached.setdefault(ack.step, []).append(blob)
            except BadSample:
                self.gate.ignored += 1
        if self.gate.answered(self.step_id, lag):
            self.gate.forget_before(self.step_id - 1 - lag)
            self.apply_attached(self.step_id - lag)
            self.sim.stages.add("lockstep wait", now - self.wait0)
            return True
        if self.gate.silent_for(self.step_id, now, since=self.wait0, lag=lag) > timeout:
            return None
        if now > self.next_pub:
            self.republish()
            self.next_pub = now + 0.25
        return False

    def republish(self) -> None:
        """The tick again, with its telemetry (vtrack.wire.lockstep: a client that joins
        late, at tick 0 above all, reads the same bytes as one that was there)."""
        self.pub_clock.put(self.tick, attachment=self.tick_att)

    def keep_alive(self, now: float) -> None:
        """A vehicle held back (a period ahead of the slowest): its tick re-published every
        0.25 s as a waiting vehicle's is, so its companion, which has answered it, does
        not take the silence for a lost vehicle (its 3 s liveness bound)."""
        if self.tick is not None and now > self.next_pub:
            self.republish()
            self.next_pub = now + 0.25

    def summary(self, wall: float) -> dict:
        sim, gate = self.sim, self.gate
        acks = {} if gate is None else {"lockstep_late_answers": gate.late_answers,
                                        "lockstep_acks_ignored": gate.ignored}
        return {"sysid": sim.sysid, "sim_time_s": sim.t, "wall_time_s": wall,
                "real_time_factor": sim.t / wall if wall > 0 else None, **self.stats, **acks,
                "parser_bad": sim.parser.bad, "parser_unknown": sim.parser.unknown,
                "parser_ok": sim.parser.received, "rejected": sim.fc.rejected,
                "foreign": sim.fc.foreign, "armed": sim.fc.armed, "mode": sim.fc.mode_name(),
                "events": sim.fc.events[-50:], "stages": sim.stages.as_dict(),
                "udp": [list(ln.remote) for ln in self.links]}


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    from vtrack import config as scn
    from vtrack.wire.mav import apply_signing_argument

    from .telemetry import Home

    why = _check(a) or apply_signing_argument(a.signing_key)
    if why:
        print(f"sitl fleet: {why}", file=sys.stderr)
        return 2
    from vtrack.wire.images import one_opencv_thread

    # one OpenCV thread, as sitl vehicle (vtrack/wire/images.py): the world's render
    # threads are its parallelism; OpenCV's own pool (a worker per core) beside them only
    # added CPU (docs/FLEET.md, turn 11: its workers ≈ 0.12 CPU s per simulated s for three
    # cameras, the render threads dearer too).  The pixels are the same either way
    one_opencv_thread()
    try:
        vehicles = load_vehicles(a)
        if not a.min_separation or a.lockstep_pipeline is None:
            top = scn.load(a.scenario)
            a.min_separation = a.min_separation or float(top.min_separation_m)
            if a.lockstep_pipeline is None:
                a.lockstep_pipeline = bool(top.run.lockstep_pipeline)
        lat, lon, alt = (float(v) for v in a.home.split(","))
        fleet = FleetSim(vehicles, a.start, Home(lat, lon, alt), dict(a.param),
                         camera=not a.no_camera, camera_rate=a.camera_rate)
    except (scn.ScenarioError, ValueError) as e:
        print(f"sitl fleet: {e}", file=sys.stderr)
        return 2
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if a.rt_priority:
        try:
            import os
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(a.rt_priority))
        except OSError as e:
            print(f"sitl fleet: --rt-priority {a.rt_priority}: {e.strerror} (needs root or "
                  "CAP_SYS_NICE)", file=sys.stderr)
            return 2
    from vtrack.wire.session import open_session

    # by default every vehicle's own endpoint (7447 + sysid − 1), as N `sitl vehicle`s:
    # `gcs --sysid N` and `sitl companion --sysid N` find theirs without --connect
    listen = a.listen if a.listen is not None else \
        [default_endpoint(s.sysid) for s in fleet.sims]
    try:
        session = open_session(listen, a.connect, config_file=a.zenoh_config)
    except Exception as e:  # zenoh.ZError: a port in use, a bad endpoint
        print(f"sitl fleet: {_zenoh_error(e, listen)}", file=sys.stderr)
        return 2
    ports: list[_Port] = []
    links_of: dict = {}
    wake = None
    try:
        for sim in fleet.sims:
            i = sim.sysid - 1  # PX4 SITL instance
            try:
                links_of[sim.sysid] = [] if a.no_udp else [UdpLink(("127.0.0.1", 14550 + i)),
                                                           UdpLink(("127.0.0.1", 14540 + i))]
            except OSError as e:
                print(f"sitl fleet: MAVLink UDP: cannot open a socket ({e.strerror}); use "
                      "--no-udp", file=sys.stderr)
                return 2
        # every vehicle's acks on one subscriber, the world's one wait (_AckHub); its
        # waker select()s on the UDP links, so a datagram ends the wait too
        wake = _AckHub(session, a.fleet, [s.sysid for s in fleet.sims],
                       sockets=[ln.sock for lk in links_of.values() for ln in lk])
        for sim in fleet.sims:
            links = links_of[sim.sysid]
            ports.append(_Port(session, sim, a.fleet, links, wake))
            print(f"sitl fleet: vehicle {sim.sysid}: " + endpoints_line(
                listen, [ln.remote for ln in links]), file=sys.stderr, flush=True)
        return _run(a, fleet, ports, stop, wake)
    finally:
        for lk in links_of.values():
            for link in lk:
                link.close()
        if wake is not None:
            wake.close()
        session.close()


def _readable(socks) -> set | None:
    """The sockets with a datagram waiting (None when there are none to watch)."""
    import select
    if not socks:
        return None
    try:
        return set(select.select(socks, [], [], 0)[0])
    except (OSError, ValueError):
        return None  # a closed socket: try them all


def _lockstep_overlapped(a, fleet, ports, stop, spt, truth_every, n_max, sep, sep_every,
                         while_waiting, wake) -> int:
    """Lockstep where each vehicle moves on as soon as *its* clients have answered: it
    integrates its period and publishes its next tick while the others' companions still
    compute (their CPU overlaps its physics).  A vehicle runs at most ``--lockstep-lead``
    periods ahead of the slowest.  Each vehicle's inputs and outputs, and so its bytes, are
    those of the synchronous schedule; the separation check runs on the positions every
    vehicle had at the same step, once all have passed it."""
    now = time.perf_counter()
    pipe = bool(a.lockstep_pipeline)
    period = spt * fleet.dt
    for p in ports:
        p.open_tick(0, now, pipe, period)
    lead = int(a.lockstep_lead)
    poll_s = 0.02  # acks, inputs, renders and UDP datagrams end the wait (_AckHub)
    polls = 0
    boundary_pos: dict = {}  # step k (a multiple of sep_every) -> {sysid: x}
    while not stop["flag"]:
        live = [p for p in ports if not p.done]
        if not live:
            return 0
        slowest = min(p.step_id for p in live)
        moved = False
        for p in live:
            if p.step_id > slowest + lead:
                p.keep_alive(time.perf_counter())
                continue
            st = p.poll_acks(a.lockstep_clients, a.lockstep_timeout, pipe)
            if st is None:
                p.stats["lockstep_timeouts"] += 1
                print(f"sitl fleet: lockstep: vehicle {p.sim.sysid}: no ack for step "
                      f"{p.step_id} within {a.lockstep_timeout:g} s; stopping", file=sys.stderr)
                return 3
            if not st:
                continue
            p.stats["lockstep_ticks"] += 1
            moved = True
            for _ in range(spt):
                if n_max is not None and p.sim.k >= n_max:
                    break
                p.step_once(True, truth_every)
                if len(ports) > 1 and p.sim.k % sep_every == 0:
                    boundary_pos.setdefault(p.sim.k, {})[p.sim.sysid] = p.sim.q.x.copy()
            if n_max is not None and p.sim.k >= n_max:
                p.done = True
                p.publish(p.held)
                p.held.clear()
            else:
                p.open_tick(p.step_id + 1, time.perf_counter(), pipe, period)
        for k in sorted(boundary_pos):
            if len(boundary_pos[k]) < len(ports):
                break
            for ev in sep.check(k * fleet.dt, boundary_pos.pop(k)):
                print(f"sitl fleet: t={ev[0]:.2f} s: {ev[1]}", file=sys.stderr, flush=True)
        if not moved:
            while_waiting()
            if wake is not None:
                # any vehicle's ack, mavlink/in sample, finished render (_RenderPool) or
                # UDP datagram (the hub's waker) wakes it at once; else every 20 ms
                # (late by up to the waker's 50 ms: the re-publishing and silence bounds)
                wake.wait(poll_s)
                wake.clear()
                polls += 1
                a.lockstep_polls = polls  # the exit summary's: waits woken or timed out
            else:
                time.sleep(0.0002)
    return 0


def _run(a, fleet: FleetSim, ports: list[_Port], stop, wake=None) -> int:
    spt = max(1, int(round(a.lockstep_period / fleet.dt)))
    lockstep = a.clock == "lockstep"
    truth_every = int(round(1.0 / (a.truth_rate * fleet.dt))) if a.truth_rate > 0 else 0
    n_max = int(round(a.duration / fleet.dt)) if a.duration > 0 else None
    sep = SeparationMonitor(a.min_separation)
    sep_every = max(1, int(round(0.02 / fleet.dt)))  # 50 Hz of simulated time
    late = Lateness()
    if a.clock == "realtime":
        a.tuning = _realtime_setup(a)
    elif a.switch_interval > 0:
        sys.setswitchinterval(a.switch_interval)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    threads0 = thread_cpu()
    result = 0

    socks = [ln.sock for p in ports for ln in p.links]

    pools = []
    if a.render_thread and not a.no_camera:
        n = a.render_threads or len(ports)
        pools = [_RenderPool(wake, f"render{j}") for j in range(min(n, len(ports)))]
        for i, p in enumerate(ports):  # lockstep: the ticks count the frames (open_tick)
            p.sim.start_render_thread(hold=lockstep, pool=pools[i % len(pools)])

    def while_waiting():
        # answer commands while the clock is held, at the current sim time; lockstep:
        # stamped for the tick after the one the vehicle waits at (vehicle_process)
        ready = _readable(socks)
        now = time.perf_counter()
        for p in ports:
            if p.drain(ready):
                p.replies_while_waiting(lockstep)
            p.frames_done()
            if lockstep and not p.done:
                # every vehicle's tick re-published every 0.25 s, not only the one waited
                # for: a client that subscribed after a tick (sitl run's ground station,
                # which waits until it has seen every vehicle's) must see it again, or
                # the fleet waits for a holder that waits for a tick (--lockstep-lead 0)
                p.keep_alive(now)

    if lockstep and a.lockstep_lead > 0:
        result = _lockstep_overlapped(a, fleet, ports, stop, spt, truth_every, n_max, sep,
                                      sep_every, while_waiting, wake)
    while not (lockstep and a.lockstep_lead > 0) and not stop["flag"] and \
            (n_max is None or fleet.k < n_max):
        if lockstep and fleet.k % spt == 0:
            step_id = fleet.k // spt
            for p in ports:
                p.open_tick(step_id, time.perf_counter(), bool(a.lockstep_pipeline),
                            spt * fleet.dt)
            lag = 1 if a.lockstep_pipeline and step_id > 0 else 0
            ok = True
            for p in ports:  # every vehicle's clients: the slowest sets the pace
                t_wait = time.perf_counter()
                ok = _await_acks(p.acks, step_id, a.lockstep_clients, a.lockstep_timeout,
                                 stop, while_waiting, p.republish,
                                 p.released, attached=p.attached, lag=lag,
                                 poll_s=0.02)  # renders and datagrams wake it (_AckHub)
                if ok:
                    p.apply_attached(step_id - lag)
                p.sim.stages.add("lockstep wait", time.perf_counter() - t_wait)
                if not ok:
                    if not stop["flag"]:
                        p.stats["lockstep_timeouts"] += 1
                        print(f"sitl fleet: lockstep: vehicle {p.sim.sysid}: no ack for step "
                              f"{step_id} within {a.lockstep_timeout:g} s; stopping",
                              file=sys.stderr)
                        result = 3
                    break
                p.stats["lockstep_ticks"] += 1
            if not ok:
                break
        ready = _readable(socks)
        for p in ports:
            p.step_once(lockstep, truth_every, ready)
        if len(ports) > 1 and fleet.k % sep_every == 0:
            for ev in sep.check(fleet.t, fleet.positions()):
                print(f"sitl fleet: t={ev[0]:.2f} s: {ev[1]}", file=sys.stderr, flush=True)
        if a.clock == "realtime":
            behind = (time.perf_counter() - wall0) - fleet.t / a.speed
            late.add(behind * 1e3, fleet.t)
            while not stop["flag"]:
                ahead = fleet.t / a.speed - (time.perf_counter() - wall0)
                if ahead <= 0.0:
                    break
                # inputs every 1 ms while ahead (and at every physics step): polling
                # 16 vehicles' queues every 0.3 ms cost ≈ 10 % of a core at 250 Hz
                while_waiting()
                time.sleep(min(ahead, 0.001))
    for p in ports:
        if p.held:
            p.publish(p.held)
        p.publish_frames(p.sim.take_frames())  # renders still in flight
    threads1 = thread_cpu()  # (before the render threads end)
    for p in ports:
        p.sim.stop_render_thread()
    for pool in pools:
        pool.shutdown(wait=True)
    wall = time.perf_counter() - wall0
    per = [p.summary(wall) for p in ports]
    summary = {"vehicles": len(ports), "sysids": [p.sim.sysid for p in ports],
               "clock": a.clock, "sim_time_s": fleet.t, "wall_time_s": wall,
               "real_time_factor": fleet.t / wall if wall > 0 else None,
               "camera": not a.no_camera, "separation": sep.as_dict(),
               "lockstep_pipeline": bool(lockstep and a.lockstep_pipeline),
               "lockstep_polls": getattr(a, "lockstep_polls", 0),
               "switch_interval_s": sys.getswitchinterval(),
               # CPU seconds of this process (all threads): the cost, whatever the load
               "cpu_time_s": time.process_time() - cpu0,
               # the loop's CPU per thread (main, render0_0..., zenoh's rx/tx/..., the ack
               # hub's handoff-waker), s, as sitl vehicle's exit summary
               "thread_cpu_s": {n: round(v - threads0.get(n, 0.0), 3) for n, v in
                                sorted(threads1.items(), key=lambda kv: -kv[1])},
               # clock/ack samples on a key of no vehicle of this fleet (_AckHub)
               "acks_foreign": getattr(wake, "foreign", 0)}
    if a.clock == "realtime":
        summary.update(late.as_dict())
        summary["physics_rate_hz"] = 1.0 / fleet.dt
        summary["runtime"] = getattr(a, "tuning", {})
    print("sitl fleet: " + json.dumps(summary), file=sys.stderr)
    if a.stats_out:
        Path(a.stats_out).write_text(json.dumps({**summary, "per_vehicle": per}, indent=2))
    if a.stats_dir:
        d = Path(a.stats_dir)
        d.mkdir(parents=True, exist_ok=True)
        for s in per:
            (d / f"vehicle-{s['sysid']}.json").write_text(json.dumps(s, indent=2))
    return result


if __name__ == "__main__":
    sys.exit(main())
