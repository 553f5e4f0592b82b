"""Zenoh sessions with explicit endpoints and no multicast scouting (DESIGN.md: multicast
scouting fails in containers and sandboxes).

``open_session(listen=[...], connect=[...])`` opens a peer session; give the vehicle a
``listen`` endpoint and the others ``connect`` to it, or point everyone at a router.
Close it (``with`` or ``.close()``): a callback subscriber's thread keeps an unclosed
session's process alive at exit.
"""

from __future__ import annotations

import json

import zenoh

__all__ = ["DEFAULT_ENDPOINT", "make_config", "open_session"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def make_config(listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                config_file: str | None = None) -> "zenoh.Config":
    c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def open_session(listen=(), connect=(), mode: str = "peer", multicast: bool = False,
                 config_file: str | None = None) -> "zenoh.Session":
    return zenoh.open(make_config(listen, connect, mode, multicast, config_file))
