"""FrameMeta.from_json validates what a stranger may send on camera/jpeg's attachment
(bench/zenoh_fuzz.py killed a recording companion with ``t_exposure_s`` 2**63)."""

import json

import pytest

from vtrack.wire.frame_meta import FrameMeta

GOOD = {"seq": 3, "t_exposure_s": 1.5, "width": 640, "height": 480, "fx": 500.0,
        "fy": 500, "cx": 320.0, "cy": 240.0, "pan_rad": 0.0, "tilt_rad": -1.2,
        "encoding": "jpeg", "channels": 1, "jpeg_quality": 90}


def test_a_good_record_round_trips():
    m = FrameMeta.from_json(json.dumps(GOOD))
    assert m.t_exposure_s == 1.5 and m.width == 640
    assert FrameMeta.from_json(m.to_json()) == m


@pytest.mark.parametrize("key,value", [
    ("t_exposure_s", 2 ** 63), ("t_exposure_s", -1.0), ("t_exposure_s", float("nan")),
    ("t_exposure_s", "1.0"), ("fx", None), ("cx", float("inf")), ("width", 0),
    ("height", 4.5), ("seq", True), ("encoding", 5), ("pan_rad", [0.0])])
def test_a_bad_field_is_a_value_error(key, value):
    with pytest.raises(ValueError, match=f"frame metadata: .*{key}"):
        FrameMeta.from_json(json.dumps({**GOOD, key: value}))


@pytest.mark.parametrize("d", [{}, {**GOOD, "extra": 1}, {k: v for k, v in GOOD.items()
                                                         if k != "fx"}])
def test_missing_or_unknown_keys_are_a_value_error(d):
    with pytest.raises(ValueError, match="frame metadata"):
        FrameMeta.from_json(json.dumps(d))
