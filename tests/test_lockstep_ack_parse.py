"""``parse_ack``'s fast path (a regex for the form clients write, one ack a tick) gives
what the validated JSON path gives, or leaves the sample to it."""

import json

import pytest

import vtrack.wire.lockstep as L
from vtrack.wire.lockstep import Ack, BadSample, parse_ack

CASES = [{"step": 12, "client": "companion"}, {"step": 0, "client": "gcs", "until": 2 ** 53},
         {"step": 5, "client": "gcs", "until": 2 ** 62}, {"step": 5, "client": "g", "until": 2 ** 63},
         {"step": 5, "client": "g", "until": 2 ** 64}, {"step": 2 ** 53 + 1, "client": "c"},
         {"step": 1, "client": ""}, {"step": 1, "client": "x" * 65}, {"step": 1, "client": "a b"},
         {"step": 1, "client": "é"}, {"step": -1, "client": "c"}, {"step": 3, "client": "fleet.2:x-y_z"}]
RAW = [b'{"step": 01, "client": "c"}', b'{"step": 1, "client": "c"} ', b'{"step":1,"client":"c"}',
       b'{"step": 1, "client": "c", "until": 1e3}', b'{"step": 1, "client": "c\\u0041"}']


def _slow(p, monkeypatch):
    monkeypatch.setattr(L, "_ACK_RE", type("NoMatch", (), {"fullmatch": staticmethod(lambda b: None)}))
    try:
        return parse_ack(p)
    finally:
        monkeypatch.undo()


@pytest.mark.parametrize("payload", [json.dumps(c).encode() for c in CASES] + RAW)
def test_fast_and_json_paths_agree(payload, monkeypatch):
    def run(f):
        try:
            return f()
        except BadSample as e:
            return ("bad", str(e))
    fast = run(lambda: parse_ack(payload))
    slow = run(lambda: _slow(payload, monkeypatch))
    assert fast == slow


def test_the_companion_s_ack_takes_the_fast_path():
    assert L._ACK_RE.fullmatch(b'{"step": 7, "client": "companion"}') is not None
    assert parse_ack(b'{"step": 7, "client": "companion"}') == Ack(7, "companion", None)
