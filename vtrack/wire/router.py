"""``sitl router``: a zenoh router for running the processes on several machines.

A Python zenoh session opened in router mode is a real zenoh router (docs/DESIGN.md): every
process ``--connect``s to it and it forwards their traffic, so the vehicle, companion and
ground station need only know the router's address. Like every session here it uses
explicit endpoints and no multicast scouting (``transport/session.py``).

    sitl router --listen tcp/0.0.0.0:7447 [--connect tcp/other-router:7447] [--duration S]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

__all__ = ["DEFAULT_LISTEN", "build_parser", "main"]

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def build_parser(prog="sitl router") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="Run a zenoh router: the vehicle, "
                                 "companion and ground station connect to it from any machine.")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN})")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another router to peer with (repeatable)")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="zenoh JSON5 config file (TLS, authentication, ...)")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="stop after this many seconds (default 0: until SIGINT/SIGTERM)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    listen = args.listen or [DEFAULT_LISTEN]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.set())

    import zenoh

    from vtrack.wire.session import open_session

    try:
        session = open_session(listen, args.connect, mode="router",
                               config_file=args.zenoh_config)
    except zenoh.ZError as e:  # endpoint in use, bad config file, ...
        print(f"sitl router: {e}", file=sys.stderr)
        return 1
    try:
        peers = f", peering with {', '.join(args.connect)}" if args.connect else ""
        print(f"sitl router: listening on {', '.join(listen)}{peers}", file=sys.stderr,
              flush=True)
        stop.wait(args.duration if args.duration > 0 else None)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
