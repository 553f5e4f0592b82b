"""QGroundControl .plan files → MISSION_ITEM_INT lists (vtrack/gcs/plan.py)."""

import json
from pathlib import Path

import pytest

from vtrack.gcs.plan import PlanError, load_plan
from vtrack.wire.mav import mavlink as A

EXAMPLE = Path(__file__).resolve().parent.parent / "docs" / "examples" / "square.plan"


def test_the_example_plan_loads_mission_and_fence():
    p = load_plan(EXAMPLE)
    m = p[A.MAV_MISSION_TYPE_MISSION]
    assert [it.command for it in m] == [A.MAV_CMD_NAV_TAKEOFF] + [A.MAV_CMD_NAV_WAYPOINT] * 3 + \
        [A.MAV_CMD_NAV_LAND]
    assert [it.seq for it in m] == list(range(5))
    assert m[1].x == round(json.loads(EXAMPLE.read_text())["mission"]["items"][1]["params"][4] * 1e7)
    assert m[1].frame == A.MAV_FRAME_GLOBAL_RELATIVE_ALT and m[1].z == 10
    f = p[A.MAV_MISSION_TYPE_FENCE]
    assert len(f) == 1 and f[0].command == A.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION and f[0].param1 == 60


@pytest.mark.parametrize("content,match", [
    ("not json", "not a JSON"),
    ('{"fileType": "Mission"}', "fileType"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}',
     "complex item"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "params": [1,2,3]}]}}',
     "7 values"),
    ('{"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "params": [0,0,0,0,0,0,0]}]}}',
     "missing 'command'"),
    ('{"fileType": "Plan", "geoFence": {"circles": [{"circle": {}}]}}', "circle.center"),
])
def test_bad_plans_say_what_is_wrong(tmp_path, content, match):
    f = tmp_path / "bad.plan"
    f.write_text(content)
    with pytest.raises(PlanError, match=match):
        load_plan(f)


def test_a_missing_file_is_a_plan_error(tmp_path):
    with pytest.raises(PlanError, match="cannot read"):
        load_plan(tmp_path / "nope.plan")
