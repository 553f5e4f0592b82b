"""Zenoh sessions with explicit endpoints and no multicast scouting (docs/DESIGN.md:
multicast scouting fails in containers and sandboxes).

``open_session(listen=[...], connect=[...])`` opens a peer session; give the vehicle a
``listen`` endpoint and the others ``connect`` to it, or point everyone at a router.
Close it (``with`` or ``.close()``): a callback subscriber's thread keeps an unclosed
session's process alive at exit.

Closed by default: a session given no ``listen`` endpoint (and no config file) listens on
``tcp/127.0.0.1:0`` only — zenoh's own default is every interface, IPv4 and IPv6 — so a
peer on another host cannot reach it unless the user says so (``--listen``, or
``--zenoh-config FILE`` for TLS, access control and the rest of zenoh's configuration).
It still listens on loopback because peers on one machine connect to each other directly
(the ground station reaches the companion's command API that way).
"""

from __future__ import annotations

import json

import zenoh

__all__ = ["DEFAULT_ENDPOINT", "LOOPBACK_LISTEN", "make_config", "open_session"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"  # any free port, loopback only


def make_config(listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                config_file: str | None = None) -> "zenoh.Config":
    c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif not config_file:
        c.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def open_session(listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                 config_file: str | None = None) -> "zenoh.Session":
    return zenoh.open(make_config(listen, connect, mode, multicast, config_file))
