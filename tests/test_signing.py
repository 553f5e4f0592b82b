"""MAVLink 2 signing as PX4 does it (vtrack/wire/mav.py, the vehicle's SETUP_SIGNING):
with a key set, unsigned messages are refused except HEARTBEAT, RADIO_STATUS,
ADSB_VEHICLE, COLLISION; a replayed or wrongly signed frame is refused; SETUP_SIGNING is
refused while armed.  In process on real MAVLink bytes, and one real `sitl run --signing`."""

import json
import os
import subprocess
import sys

import pytest

from vtrack import config as scenario
from vtrack.vehicle.vehicle_sim import VehicleSim
from vtrack.wire import mav
from vtrack.wire.mav import Codec, Parser, SigningError, load_signing_key, mavlink as A

KEY = bytes(range(32))


@pytest.fixture
def signing():
    mav.set_signing(KEY)
    try:
        yield KEY
    finally:
        mav.set_signing(None)


def _arm():
    return A.MAVLink_command_long_message(1, 1, A.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                          0, 0, 0)


def _acks(parser, packets, command):
    out = []
    for b in packets:
        out += [m for m in parser.feed(b) if m.get_type() == "COMMAND_ACK" and m.command == command]
    return out


def test_key_files_raw_or_hex_and_clear_errors(tmp_path):
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "bad").write_text("not a key")
    assert load_signing_key(tmp_path / "raw") == KEY == load_signing_key(tmp_path / "hex")
    with pytest.raises(SigningError, match="32 raw bytes or 64 hex"):
        load_signing_key(tmp_path / "bad")
    with pytest.raises(SigningError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def test_with_a_key_unsigned_commands_are_refused_heartbeats_pass_signed_ones_work(signing):
    unsigned = Codec.__new__(Codec)
    unsigned.mav = A.MAVLink(None, srcSystem=255, srcComponent=190)  # a stranger, no key
    v = VehicleSim(scenario.load("leader-follow"), 1, "ground", camera=False)
    gcs, rx = Codec(255, 190), Parser()
    assert v.receive(unsigned.pack(_arm())) == 0
    assert v.parser.rejected_unsigned == 1
    hb = A.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert v.receive(unsigned.pack(hb)) == 1  # HEARTBEAT passes unsigned, as in PX4
    out, _ = v.step()
    assert not _acks(rx, out, A.MAV_CMD_COMPONENT_ARM_DISARM) and not v.fc.armed
    signed = gcs.pack(_arm())
    assert signed[2] & 0x01  # MAVLINK_IFLAG_SIGNED
    assert v.receive(signed) == 1
    out, _ = v.step()
    acks = _acks(rx, out, A.MAV_CMD_COMPONENT_ARM_DISARM)
    assert acks and acks[0].result == A.MAV_RESULT_ACCEPTED and v.fc.armed
    assert all(b[2] & 0x01 for b in out)  # everything the vehicle sends is signed
    assert v.receive(signed) == 0  # the same frame again: a replay, refused
    mav.set_signing(os.urandom(32))
    wrong = Codec(255, 190).pack(_arm())
    mav.set_signing(KEY)
    assert v.receive(wrong) == 0


def test_setup_signing_is_refused_while_armed_and_taken_when_disarmed():
    v = VehicleSim(scenario.load("leader-follow"), 1, "air", camera=False)
    gcs, rx = Codec(255, 190), Parser()
    try:
        v.fc.armed = True
        setup = A.MAVLink_setup_signing_message(1, 1, list(KEY), 0)
        v.receive(gcs.pack(setup))
        out, _ = v.step()
        texts = [m.text for b in out for m in rx.feed(b) if m.get_type() == "STATUSTEXT"]
        assert any("refused" in t for t in texts) and mav.signing_key() is None
        v.fc.armed = False
        v.receive(gcs.pack(setup))
        assert mav.signing_key() == KEY and v.parser.mav.signing.secret_key == KEY
        assert v.receive(gcs.pack(_arm())) == 0  # the stranger's unsigned codec now fails
    finally:
        mav.set_signing(None)


@pytest.mark.slow
def test_sitl_run_with_a_per_run_key_flies_signed(tmp_path):
    run = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "run", "leader-follow", "--duration",
                        "3", "--signing", "--out", str(run), "--no-report", "--no-progress"],
                       capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, MPLBACKEND="Agg"))
    assert p.returncode == 0, p.stderr[-2000:]
    key = run / "signing.key"
    assert len(load_signing_key(key)) == 32 and (key.stat().st_mode & 0o077) == 0
    veh = json.loads((run / "vehicle.json").read_text())
    assert veh["parser_ok"] > 100 and veh["parser_bad"] == 0  # every input signed and good
    summ = json.loads((run / "summary.json").read_text())
    assert summ["sim_time_s"] >= 2.9
