"""The desired sequence's measurement cache (vtrack/companion/vision/sequence.py,
docs/TRACKING.md): a second ``sequence.load`` of the same sequence against the same F*
reads the measurements instead of measuring every frame again, with the same arrays;
anything the key covers (a frame's bytes, the vision's parameters, F*) measures again,
and so does a damaged cache file."""

import math

import cv2
import numpy as np
import pytest

from vtrack import config as scenario
from vtrack.companion.vision.markers import GroundVision, marker_reference
from vtrack.companion.vision.reference import save_intrinsics
from vtrack.companion.vision.sequence import (cache_path, desired_track, desired_track_cached,
                                              load_sequence, measurement_key)


@pytest.fixture(scope="module")
def field():
    """The track-circle marker field: F* and 8 rendered frames along the circle (30 Hz)."""
    from vtrack.geometry.so3 import rot_z
    from vtrack.vehicle.camera.reference import survey_reference_view
    from vtrack.vehicle.camera.render import Scene
    from vtrack.vehicle.camera.sensor import CameraSensor
    from vtrack.vehicle.physics.gimbal import GimbalState

    sc = scenario.load("track-circle")
    scene = Scene.from_scenario(sc)
    img, Kr, _xs, _Rs = survey_reference_view(sc, scene)
    ref_png = cv2.imencode(".png", img)[1].tobytes()
    cam = CameraSensor.from_scenario(sc, scene)
    tr = sc.trajectory
    frames = []
    for t in np.arange(8) / 30.0:
        ang = tr.start_angle_rad + (2.0 + t) / tr.radius_m
        x = np.array([tr.center_m[0] + tr.radius_m * math.cos(ang),
                      tr.center_m[1] + tr.radius_m * math.sin(ang), -10.0])
        frames.append(cam.capture(t, x, rot_z(ang + math.pi / 2), GimbalState()).jpeg)
    return sc, img, Kr.A, ref_png, cam.K.A, frames


def _folder(tmp_path, A, frames):
    d = tmp_path / "seq"
    d.mkdir()
    for i, jpg in enumerate(frames):
        (d / f"f{i:03d}.jpg").write_bytes(jpg)
    save_intrinsics(d / "intrinsics.yaml", A, (640, 480))
    (d / "index.csv").write_text("t_s,file\n" + "".join(
        f"{i / 30.0:.6f},f{i:03d}.jpg\n" for i in range(len(frames))))
    return d


def test_a_second_measurement_reads_the_cache_with_the_same_arrays(field, tmp_path):
    _sc, img, Aref, _png, A, frames = field
    ref = marker_reference(img, Aref)
    d = _folder(tmp_path, A, frames)
    first = desired_track_cached(load_sequence(d), GroundVision(ref))
    assert not first.cached and cache_path(load_sequence(d)) == d / "desired-cache.npz"
    assert (d / "desired-cache.npz").is_file() and len(first.t_s) == 8
    again = desired_track_cached(load_sequence(d), GroundVision(ref))
    assert again.cached and again.dropped == first.dropped
    for a, b in ((first.t_s, again.t_s), (first.R_bar_d, again.R_bar_d),
                 (first.xbar_dh, again.xbar_dh)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # measured fresh (no cache at all) it is the same too
    fresh = desired_track(load_sequence(d), GroundVision(ref))
    assert np.array_equal(fresh.R_bar_d, again.R_bar_d)


def test_what_the_key_covers_measures_again(field, tmp_path):
    _sc, img, Aref, _png, A, frames = field
    ref = marker_reference(img, Aref)
    d = _folder(tmp_path, A, frames)
    seq = load_sequence(d)
    k0 = measurement_key(seq, GroundVision(ref))
    assert k0 == measurement_key(load_sequence(d), GroundVision(ref))  # deterministic
    assert measurement_key(seq, GroundVision(ref, track=False)) != k0  # its parameters
    assert measurement_key(seq, GroundVision(marker_reference(img, Aref * [[1.01], [1], [1]]))
                           ) != k0  # F*'s intrinsics
    desired_track_cached(seq, GroundVision(ref))
    (d / "f003.jpg").write_bytes(frames[4])  # one frame's bytes change
    seq2 = load_sequence(d)
    assert measurement_key(seq2, GroundVision(ref)) != k0
    assert not desired_track_cached(seq2, GroundVision(ref)).cached
    assert desired_track_cached(load_sequence(d), GroundVision(ref)).cached
    # a damaged cache file is measured again (and replaced), never an error
    (d / "desired-cache.npz").write_bytes(b"PK\x03\x04 not a zip")
    assert not desired_track_cached(load_sequence(d), GroundVision(ref)).cached
    assert desired_track_cached(load_sequence(d), GroundVision(ref)).cached
    # a vision without a key (and an in-memory sequence) is never cached
    assert measurement_key(seq, object()) is None


def test_sequence_load_says_when_it_read_the_cache(field, tmp_path):
    """Through the companion's command API, as `gcs sequence load` does: the log source
    (a run folder's flight.mcap) keeps its cache beside the .mcap."""
    from vtrack.companion.config import CompanionConfig
    from vtrack.companion.core import Companion
    from vtrack.logs.recorder import FlightRecorder
    from vtrack.wire.frame_meta import FrameMeta

    sc, img, Aref, png, A, frames = field
    run = tmp_path / "rec"
    rec = FlightRecorder(run)
    for i, jpg in enumerate(frames):
        meta = FrameMeta(seq=i, t_exposure_s=i / 30.0, width=640, height=480, fx=A[0, 0],
                         fy=A[1, 1], cx=A[0, 2], cy=A[1, 2], pan_rad=0.0, tilt_rad=0.0)
        rec.frame(i / 30.0, jpg, meta.to_json())
    rec.close()
    yaml = tmp_path / "ref.yaml"
    save_intrinsics(yaml, Aref, (img.shape[1], img.shape[0]))
    replies = []
    for _ in range(2):
        c = Companion(sc, None, CompanionConfig.from_scenario(sc), data_dir=tmp_path)
        assert c.command("reference.load", {"intrinsics": yaml.read_text()}, png).ok
        r = c.command("sequence.load", {"path": "rec"})
        assert r.ok, r.reason
        replies.append(r)
    assert [r["cached"] for r in replies] == [False, True]
    assert replies[0]["measured"] == replies[1]["measured"] == 8
    assert (run / "flight.desired-cache.npz").is_file()


def test_sitl_run_carries_the_cache_to_its_copy_and_back(tmp_path):
    """`sitl run --sequence DIR` copies the sequence into the run folder: its cache goes
    along, and the one the flight's companion wrote comes back beside the original."""
    from vtrack.gcs.run import _copy_sequence, _return_sequence_cache

    src = tmp_path / "rec"
    src.mkdir()
    (src / "flight.mcap").write_bytes(b"mcap bytes")
    (src / "flight.desired-cache.npz").write_bytes(b"old cache")
    run = tmp_path / "run"
    run.mkdir()
    dst = _copy_sequence(str(src), run)
    assert (run / "sequence" / "flight.desired-cache.npz").read_bytes() == b"old cache"
    (run / "sequence" / "flight.desired-cache.npz").write_bytes(b"new cache")
    _return_sequence_cache(str(src), dst)
    assert (src / "flight.desired-cache.npz").read_bytes() == b"new cache"
    assert sorted(p.name for p in src.iterdir()) == ["flight.desired-cache.npz", "flight.mcap"]
    # a bare .mcap: its cache is <stem>.desired-cache.npz beside it
    one = tmp_path / "one.mcap"
    one.write_bytes(b"mcap")
    run2 = tmp_path / "run2"
    run2.mkdir()
    dst2 = _copy_sequence(str(one), run2)
    (run2 / "sequence" / "flight.desired-cache.npz").write_bytes(b"c")
    _return_sequence_cache(str(one), dst2)
    assert (tmp_path / "one.desired-cache.npz").read_bytes() == b"c"
