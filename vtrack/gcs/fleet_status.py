"""``gcs status --all``: every vehicle heard on the zenoh network, one row each.

Vehicles are discovered from their telemetry: the sysids of the keys
``<fleet>/vehicle/*/mavlink/out`` that carried a sample within ``--discover`` seconds
(a HEARTBEAT comes every second).  Then, for each, the vehicle's mode, armed state and
position (its own HEARTBEAT and ODOMETRY) and its companion's state (the companion's
``state`` command, as ``gcs status``): mode, streaming, vision, frames.
"""

from __future__ import annotations

import json
import time

from vtrack.wire import keys

__all__ = ["discover", "status_all", "format_table"]


def discover(session, fleet: str = keys.DEFAULT_FLEET, seconds: float = 1.5) -> list[int]:
    """Sysids with telemetry on ``session`` within ``seconds`` (sorted)."""
    import zenoh

    seen: set = set()
    prefix = f"{fleet}/vehicle/"
    sub = session.declare_subscriber(f"{prefix}*/mavlink/out", zenoh.handlers.FifoChannel(10000))
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.01)
                continue
            part = str(s.key_expr)[len(prefix):].split("/", 1)[0]
            if part.isdigit() and 1 <= int(part) <= 255:
                seen.add(int(part))
    finally:
        sub.undeclare()
    return sorted(seen)


def status_all(session, fleet: str = keys.DEFAULT_FLEET, timeout: float = 2.0,
               seconds: float = 1.5) -> list[dict]:
    """One dict per vehicle: ``{"sysid", "vehicle": vehicle_status() or None, "companion":
    CompanionState dict or None}``, sorted by sysid.  The vehicles are asked at once (a
    thread each, at most 16 at a time, on the one session), so a fleet whose companions
    do not answer costs one ``timeout``, not one per vehicle."""
    from concurrent.futures import ThreadPoolExecutor

    from vtrack.gcs.client import GcsError, GroundStation

    def row(s: int) -> dict:
        gs = GroundStation(session=session, sysid=s, fleet=fleet, timeout=timeout)
        try:
            try:
                v = gs.vehicle_status(window=0.3)
            except GcsError:
                v = None
            c = gs.companion_state()
            return {"sysid": s, "vehicle": v, "companion": None if c is None else c.to_dict()}
        finally:
            gs.close()

    sysids = discover(session, fleet, seconds)
    if not sysids:
        return []
    with ThreadPoolExecutor(max_workers=min(16, len(sysids))) as pool:
        return list(pool.map(row, sysids))


def format_table(rows: list[dict]) -> str:
    head = ["sysid", "mode", "armed", "position NED (m)", "t (s)", "companion", "streaming",
            "vision", "frames"]
    out = []
    for r in rows:
        v, c = r["vehicle"] or {}, r["companion"]
        pos = v.get("position_ned_m")
        vis = (c or {}).get("vision") or {}
        out.append([str(r["sysid"]), v.get("mode", "no heartbeat"),
                    ("ARMED" if v.get("armed") else "disarmed") if v else "-",
                    " ".join(f"{x:7.2f}" for x in pos) if pos else "-",
                    f"{v['time_s']:.2f}" if "time_s" in v else "-",
                    c["mode"] if c else "not answering",
                    ("yes" if c["streaming"] else "no") if c else "-",
                    ("ok" if vis.get("ok") else vis.get("reason") or "-") if c else "-",
                    f"{c['frames']} ({c['vision_ok']} ok)" if c else "-"])
    if not out:
        return "no vehicle heard"
    w = [max(len(x[i]) for x in out + [head]) for i in range(len(head))]
    line = lambda cols: "  ".join(col.ljust(w[i]) for i, col in enumerate(cols)).rstrip()  # noqa: E731
    return "\n".join([line(head), line(["-" * n for n in w])] + [line(x) for x in out])


def main_all(a) -> int:
    """``gcs status --all`` (``a``: gcs's parsed arguments); exit 0, 1 if nobody answers."""
    import sys

    from vtrack.wire.session import SessionError, open_session

    try:
        session = open_session(connect=list(a.connect) or ["tcp/127.0.0.1:7447"],
                               config_file=a.zenoh_config)
    except SessionError as e:
        print(f"gcs: {e}", file=sys.stderr)
        return 2
    try:
        while True:
            rows = status_all(session, a.fleet, timeout=min(a.timeout, 2.0))
            out = json.dumps(rows) if a.json else format_table(rows)
            if a.watch:
                print("\033[2J\033[H" + out if sys.stdout.isatty() else out, flush=True)
                time.sleep(1.0)
                continue
            print(out)
            return 0 if rows else 1
    except KeyboardInterrupt:
        return 0 if a.watch else 130
    finally:
        session.close()
