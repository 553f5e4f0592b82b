"""`sitl vehicle`'s front door (issue 13 point 9): bad options are one line on stderr and
exit status 2, never a traceback, before any socket or session is opened."""

import os
import subprocess
import sys

import pytest

from vehicle_helpers import ROOT

ENV = dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.mark.parametrize("argv,want", [
    (["--sysid", "300"], "--sysid 300: a MAVLink system id is 1..255"),
    (["--sysid", "0"], "--sysid 0: a MAVLink system id is 1..255"),
    (["--speed", "0"], "--speed 0: must be a finite number > 0"),
    (["--speed", "nan"], "--speed nan: must be a finite number > 0"),
    (["--lockstep-period", "nan"], "--lockstep-period nan: must be a finite number > 0"),
    (["--duration", "nan"], "--duration nan: must be a finite number >= 0"),
    (["--lockstep-clients", "0"], "--lockstep-clients 0: at least 1"),
    (["--stats-out", "{tmp}/no/such/dir/s.json"], "cannot write there"),
])
def test_sitl_vehicle_bad_options_are_one_line_and_exit_2(argv, want, tmp_path):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "vehicle", "--no-udp", "--no-camera",
                        *argv], env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("sitl vehicle: ") and want in lines[0], lines
