"""The companion's data directory (``--data-dir``): record and sequence paths confined to
it, index.csv entries relative and inside, error texts that name nothing outside."""

import os

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.config import CompanionConfig
from vtrack.companion.core import Companion


@pytest.fixture
def comp(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    sc = scenario.load("track-circle")
    return Companion(sc, None, CompanionConfig.from_scenario(sc), data_dir=data), data


def _seq_folder(folder, entries):
    folder.mkdir(parents=True, exist_ok=True)
    from vtrack.companion.vision.reference import save_intrinsics
    save_intrinsics(folder / "intrinsics.yaml", np.array([[100, 0, 32], [0, 100, 24],
                                                          [0, 0, 1.0]]), (64, 48))
    (folder / "index.csv").write_text("t_s,file\n" + "".join(
        f"{i * 0.1},{e}\n" for i, e in enumerate(entries)))


def test_record_paths_stay_inside(comp, tmp_path):
    c, data = comp
    r = c.command("record.start", {"dir": "logs/a"})
    assert r.ok and r["dir"] == str(data / "logs" / "a")
    assert c.command("record.stop").ok
    outside = tmp_path / "elsewhere"
    for bad in ("../elsewhere", str(outside), "logs/../../elsewhere", "/etc"):
        r = c.command("record.start", {"dir": bad})
        assert not r.ok and "outside the companion's data directory" in r.reason, bad
    assert not outside.exists()
    os.symlink(tmp_path, data / "link")
    r = c.command("record.start", {"dir": "link/escaped"})
    assert not r.ok and "outside" in r.reason and not (tmp_path / "escaped").exists()


def test_sequence_paths_and_index_entries_stay_inside(comp, tmp_path):
    c, data = comp
    (tmp_path / "secret").mkdir()
    # outside: one text whether it exists or not
    r1 = c.command("sequence.load", {"path": str(tmp_path / "secret")})
    r2 = c.command("sequence.load", {"path": str(tmp_path / "no-such")})
    r3 = c.command("sequence.load", {"path": "../secret"})
    assert not r1.ok and r1.reason.replace("secret", "X") == \
        r2.reason.replace("no-such", "X"), (r1.reason, r2.reason)
    assert "outside" in r3.reason and str(tmp_path) not in r3.reason
    cv2.imwrite(str(tmp_path / "secret" / "f.png"), np.zeros((48, 64), np.uint8))
    _seq_folder(data / "seq", ["../../secret/f.png", "b.png"])
    r = c.command("sequence.load", {"path": "seq"})
    assert not r.ok and "index.csv line 2" in r.reason and "outside" in r.reason
    _seq_folder(data / "seq2", [str(tmp_path / "secret" / "f.png"), "b.png"])
    r = c.command("sequence.load", {"path": "seq2"})
    assert not r.ok and "absolute" in r.reason
    # inside: the loader's own errors, named relative to the data directory
    _seq_folder(data / "seq3", ["a.png", "b.png"])
    r = c.command("sequence.load", {"path": str(data / "seq3")})
    assert not r.ok and str(data) not in r.reason and "seq3" in r.reason, r.reason


def test_a_bomb_inside_a_sequence_is_refused_by_its_header(comp):
    from test_images import png_bomb

    c, data = comp
    _seq_folder(data / "seq", ["a.png", "b.png"])
    (data / "seq" / "a.png").write_bytes(png_bomb(20000, 20000))
    r = c.command("sequence.load", {"path": "seq"})
    assert not r.ok and "pixel bound" in r.reason, r.reason
