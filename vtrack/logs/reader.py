"""Read a ``flight.mcap`` written by :class:`vtrack.logs.recorder.FlightRecorder`.

``messages(path)`` yields ``(topic, log_time_s, obj)`` in the order they were written
(the companion's consumption order), ``obj`` being the decoded JSON, with raw bytes
(``data`` of MAVLink packets and images) decoded from base64 into ``bytes`` under the key
``raw``.  ``load(path)`` collects the lot per topic.
"""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from pathlib import Path

__all__ = ["messages", "load", "metadata"]


def messages(path, topics=None):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, msg in reader.iter_messages(topics=topics, log_time_order=False):
            obj = json.loads(msg.data)
            if channel.topic.startswith("/mavlink/") or channel.topic == "/camera/image":
                obj["raw"] = base64.b64decode(obj["data"])
            elif channel.topic == "/companion/command" and obj.get("attachment"):
                obj["raw"] = base64.b64decode(obj["attachment"])
            yield channel.topic, msg.log_time * 1e-9, obj


def load(path, topics=None) -> dict:
    """{topic: [(t_s, obj), ...]} in write order."""
    out = defaultdict(list)
    for topic, t, obj in messages(path, topics):
        out[topic].append((t, obj))
    return dict(out)


def metadata(path) -> dict:
    from mcap.reader import make_reader

    with open(Path(path), "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "vtrack":
                return dict(m.metadata)
    return {}
