"""Zenoh sessions with explicit endpoints and no multicast scouting (docs/DESIGN.md:
multicast scouting fails in containers and sandboxes).

``open_session(listen=[...], connect=[...])`` opens a peer session; give the vehicle a
``listen`` endpoint and the others ``connect`` to it, or point everyone at a router.
Close it (``with`` or ``.close()``): a callback subscriber's thread keeps an unclosed
session's process alive at exit.

Closed by default: a session given no ``listen`` endpoint (and no config file) listens on
``tcp/127.0.0.1:0`` only — zenoh's own default is every interface, IPv4 and IPv6 — so a
peer on another host cannot reach it unless the user says so (``--listen``, or
``--zenoh-config FILE`` for TLS, access control and the rest of zenoh's configuration;
a file that sets no ``listen/endpoints`` gets the same loopback default, and a file's
``mode`` — ``"client"`` for a session that listens nowhere and talks only to its
router — is kept).
It still listens on loopback because peers on one machine connect to each other directly
(the ground station reaches the companion's command API that way).

Zenoh's shared-memory transport is off in a process running in a real-time scheduling
class (SCHED_RR or SCHED_FIFO: ``sitl run --rt-priority``, ``chrt``) unless a config file
turns it on (``transport/shared_memory/enabled``).  Its default (on, lazy) copies every
sample over 3 kB — each camera frame — into a shared segment for a peer on the same host,
and starts two watchdog threads at SCHED_FIFO priority 1 in each process.  SCHED_RR
processes above that which keep the cores busy starve those threads, and a process that
exits cannot finish: it stays a zombie with two runnable threads, and its parent's ``wait``
spins in the kernel (seen on this project's 2-core machines: ``sitl run`` and benches hung
for good, load 100+; docs/DESIGN.md).  At normal priority it stays on (zenoh's default).
"""

from __future__ import annotations

import json
import os
import re

import zenoh

__all__ = [
    "DEFAULT_ENDPOINT",
    "LOOPBACK_LISTEN",
    "SessionError",
    "check_config_file",
    "make_config",
    "open_session",
]


class SessionError(ValueError):
    """A session that cannot be opened: a missing or invalid config file, a malformed
    endpoint, a port in use.  The message is one line for the user (zenoh's source
    locations stripped)."""


def _clean(e: Exception) -> str:
    text = str(e)
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)
    m = re.search(r'msg: "(.*?)"', text)
    if m:
        text = m.group(1)
    text = text.replace("[", "").replace("]", "").strip()
    return " ".join(text.split())[:300]


def check_config_file(path: str) -> None:
    """A zenoh config file that exists, is readable and parses; else SessionError."""
    if not os.path.isfile(path):
        raise SessionError(f"zenoh config {path}: no such file")
    try:
        zenoh.Config.from_file(path)
    except Exception as e:  # zenoh.ZError: not JSON5/YAML, unknown keys, bad extension
        raise SessionError(f"zenoh config {path}: {_clean(e)}") from None

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"  # any free port, loopback only


CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 100, "period_increase_factor": 2}
SCOUTING_DELAY_MS = 50  # zenoh's default is 500 ms


def make_config(listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                config_file: str | None = None,
                realtime: bool | None = None) -> zenoh.Config:
    """Raises SessionError for a bad config file or endpoint.  ``realtime``: this process
    runs in a real-time scheduling class (None: ask the kernel); then shared memory is off
    unless the file turns it on (module docstring)."""
    if realtime is None:
        realtime = _realtime_policy()
    if config_file:
        check_config_file(config_file)
    c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    default = zenoh.Config()
    try:
        # A file's own "mode" (e.g. "client": no listener, everything through the router)
        # wins over the default peer mode; a router stays a router.
        if not (mode == "peer" and config_file and c.get_json("mode") not in ("null", "")):
            c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
        if listen:
            c.insert_json5("listen/endpoints", json.dumps(list(listen)))
        elif (c.get_json("listen/endpoints") == default.get_json("listen/endpoints")
              and c.get_json("mode") != '"client"'):
            # no listen endpoint anywhere (a file that leaves it out included): loopback
            # only, never zenoh's own every-interface default
            c.insert_json5("listen/endpoints", json.dumps(
                [LOOPBACK_LISTEN] if mode != "router" else ["tcp/127.0.0.1:7447"]))
        if connect:
            c.insert_json5("connect/endpoints", json.dumps(list(connect)))
        # A peer started beside the one it connects to (sitl run starts both at once)
        # retries after 50 ms, then every 100 ms, not zenoh's default 1 s doubling to
        # 4 s, and zenoh.open waits 50 ms for it, not 500: those idle waits were ≈ 1.5 s
        # of every run's start-up.  (Doubling up to 1 s, as until turn 10, left a peer
        # that connected while the vehicle was still importing 0.06-0.57 s late, all
        # processes of the run idle meanwhile; 100 ms: 0.07-0.08 s.)  Our processes
        # wait for their peers by query, never by this delay.  A config file's own
        # values win.
        if c.get_json("connect/retry") == "null":
            c.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        if c.get_json("scouting/delay") == default.get_json("scouting/delay") and not (
                config_file and "delay" in _file_text(config_file)):
            c.insert_json5("scouting/delay", json.dumps(SCOUTING_DELAY_MS))
        if realtime and (not config_file or "shared_memory" not in _file_text(config_file)):
            c.insert_json5("transport/shared_memory/enabled", "false")  # module docstring
    except Exception as e:  # zenoh.ZError: a malformed endpoint
        raise SessionError(f"zenoh endpoint: {_clean(e)}") from None
    return c


def _realtime_policy() -> bool:
    try:
        return os.sched_getscheduler(0) in (os.SCHED_RR, os.SCHED_FIFO)
    except (AttributeError, OSError):  # not Linux
        return False


def _file_text(path: str) -> str:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read()
    except OSError:
        return ""


MALLOC_ARENAS = 2  # glibc malloc arenas at most in a process with a zenoh session


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """glibc's ``mallopt(M_ARENA_MAX, n)``, before zenoh starts its threads (Linux/glibc
    only; a ``MALLOC_ARENA_MAX`` in the environment wins).  glibc gives each thread that
    allocates its own arena (up to 8 × cores); zenoh's runtime threads allocate the
    received batches and Python frees the samples on another thread, and freed memory
    scattered over many arenas is not returned: ``sitl run --realtime`` grew 131 → 430 MB
    in 50 s on a loaded box (132 → 182 MB with 2 arenas; Python's own heap +16 MB),
    ``bench/soak.py``.  Returns whether the limit was set."""
    if os.environ.get("MALLOC_ARENA_MAX") or getattr(limit_malloc_arenas, "done", False):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        ok = bool(libc.mallopt(-8, int(n)))  # M_ARENA_MAX is -8 in glibc's malloc.h
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to do
        ok = False
    limit_malloc_arenas.done = True
    return ok


def open_session(listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                 config_file: str | None = None) -> zenoh.Session:
    """A zenoh session; SessionError (one line) when it cannot be opened.  The process's
    malloc arenas are limited first (:func:`limit_malloc_arenas`)."""
    limit_malloc_arenas()
    c = make_config(listen, connect, mode, multicast, config_file)
    try:
        return zenoh.open(c)
    except Exception as e:  # zenoh.ZError: a port in use, an unusable endpoint
        raise SessionError(f"zenoh session: {_clean(e)}") from None
