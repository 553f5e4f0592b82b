"""``vtrack.logs.reader.load(path, topics)`` reads a complete flight.mcap through its
message indexes (only the wanted records parsed): the same result as the linear read of
every record, for JSON and protobuf channels; a file cut short is read linearly."""

import os
import shutil
import warnings
from collections import defaultdict

import pytest

os.environ.setdefault("MAVLINK20", "1")

from vtrack import config as scenario  # noqa: E402
from vtrack.logs import reader  # noqa: E402
from vtrack.logs.recorder import FlightRecorder  # noqa: E402


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """1.5 s of a held VehicleSim: truth at 50 Hz, every MAVLink packet, camera frames and
    a state at 10 Hz, over many chunks."""
    from vtrack.vehicle.vehicle_sim import VehicleSim

    sc = scenario.load("leader-follow")
    folder = tmp_path_factory.mktemp("idx")
    sim = VehicleSim(sc, 1, "air", camera=True)
    rec = FlightRecorder(folder, metadata={"scenario": "leader-follow"})
    while sim.t < 1.5 - 1e-9:
        t = sim.t
        if sim.k % 20 == 0:
            rec.json("/truth", t, sim.truth())
        if sim.k % 100 == 0:
            rec.json("/companion/state", t, {"t": t, "mode": "following"})
        packets, frames = sim.step()
        for p in packets:
            rec.mavlink("out", t, p)
        for fr in frames:
            rec.frame(fr.meta.t_exposure_s, fr.jpeg, fr.meta.to_json())
    rec.close()
    p = folder / "flight.mcap"
    assert reader.scan(p).chunks > 3
    return p


def _linear(path, topics):
    out = defaultdict(list)
    for topic, t, obj in reader.messages(path, topics):
        out[topic].append((t, obj))
    return dict(out)


@pytest.mark.parametrize("topics", [["/truth", "/companion/state"], ["/mavlink/out"],
                                    ["/camera/image", "/camera/meta", "/truth"],
                                    ["/nothing"]])
def test_indexed_load_equals_the_linear_read(log, topics):
    fast = reader._load_indexed(log, topics)
    assert fast is not None  # the complete file has its index
    assert fast == _linear(log, topics)
    assert reader.load(log, topics) == fast
    if topics[0] == "/truth":
        assert len(fast["/truth"]) >= 70 and len(fast["/companion/state"]) >= 14


def test_a_file_cut_short_is_read_linearly(log, tmp_path):
    cut = tmp_path / "cut.mcap"
    shutil.copy(log, cut)
    with open(cut, "r+b") as f:
        f.truncate(os.path.getsize(log) * 2 // 3)
    assert reader._load_indexed(cut, ["/truth"]) is None
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        got = reader.load(cut, ["/truth"])
    assert any(issubclass(x.category, reader.RecoveredLogWarning) for x in w)
    full = reader.load(log, ["/truth"])["/truth"]
    assert 0 < len(got["/truth"]) < len(full) and got["/truth"] == full[:len(got["/truth"])]
