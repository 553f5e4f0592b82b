"""Front-door edges (issue 13, point 9): each bad input is one clear line and an exit
status, never a traceback.  ``sitl run`` and ``gcs`` are called in-process (their
``main(argv)``); ``sitl companion`` as a process (it installs signal handlers)."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from vehicle_helpers import ROOT

ENV = dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("front")
    (d / "latin1.toml").write_bytes(b'name = "caf\xe9"\n')
    (d / "a-file").write_text("x")
    (d / "garbage.yaml").write_text("%YAML:1.0\n: : [\x01 not yaml {{{\n")
    import cv2
    import numpy as np
    cv2.imwrite(str(d / "ref.png"), np.zeros((48, 64), np.uint8))
    return d


@pytest.fixture(scope="module")
def busy_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    u.bind(("127.0.0.1", 0))
    yield s.getsockname()[1], u.getsockname()[1]
    s.close()
    u.close()


def _one_clear_line(err: str, want: str):
    assert "Traceback" not in err, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and want in lines[-1], err
    # argparse adds its usage line above the error; anything else is one line
    assert len(lines) == 1 or lines[0].startswith("usage:"), err


def _in_process(main, argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("argv,code,want", [
    (["{f}/latin1.toml", "--out", "{f}/o1"], 2, "not UTF-8"),
    (["--out", "{f}/a-file"], 2, "exists and is not a folder"),
    (["--lockstep-period", "0"], 2, "--lockstep-period 0: must be a finite number > 0"),
    (["--speed", "0"], 2, "--speed 0: must be"),
    (["--speed", "nan"], 2, "--speed nan: must be"),
    (["--sysid", "300"], 2, "1..255"),
    (["--zenoh-config", "{f}/missing.json5"], 2, "no such file"),
    (["--port", "{tcp}"], 2, "Address already in use"),
    (["--companion-args", "'unbalanced"], 2, "--companion-args"),
    (["--vehicle-args", "'unbalanced"], 2, "--vehicle-args"),
])
def test_sitl_run_edges(argv, code, want, files, busy_port, capsys):
    from vtrack.gcs.run import main
    argv = [a.format(f=files, tcp=busy_port[0]) for a in argv]
    rc, err = _in_process(main, argv, capsys)
    assert rc == code, err
    _one_clear_line(err, want)


@pytest.mark.parametrize("argv,code,want", [
    (["--sysid", "300", "status"], 2, "1..255"),
    (["--zenoh-config", "{f}/missing.json5", "status"], 2, "no such file"),
    (["--connect", "garbage", "status"], 2, "Endpoints must be of the form"),
    (["--udp", "127.0.0.1:{udp}", "--timeout", "1", "arm"], 1, "Address already in use"),
    (["takeoff", "1e39"], 2, "altitude is a finite number"),
    (["takeoff", "nan"], 2, "altitude is a finite number"),
    (["takeoff", "-5"], 2, "altitude is a finite number"),
    (["--timeout", "0", "status"], 2, "must be a finite number of seconds"),
    (["--connect", "tcp/127.0.0.1:9", "reference", "load", "{f}/ref.png", "--intrinsics",
      "{f}/garbage.yaml"], 1, "reference load"),
])
def test_gcs_edges(argv, code, want, files, busy_port, capsys):
    from vtrack.gcs.cli import main
    argv = [a.format(f=files, udp=busy_port[1]) for a in argv]
    rc, err = _in_process(main, argv, capsys)
    assert rc == code, err
    _one_clear_line(err, want)


@pytest.mark.parametrize("argv,code,want", [
    (["--scenario", "{f}/latin1.toml"], 2, "not UTF-8"),
    (["--control-rate", "0"], 2, "--control-rate 0: must be"),
    (["--sysid", "300"], 2, "1..255"),
    (["--zenoh-config", "{f}/missing.json5"], 2, "no such file"),
    (["--connect", "garbage"], 2, "Endpoints must be of the form"),
    (["--reference", "{f}/ref.png", "--intrinsics", "{f}/garbage.yaml"], 2, "garbage.yaml"),
    (["--record", "/etc/x", "--connect", "tcp/127.0.0.1:9"], 2, "outside the companion's data"),
    (["--data-dir", "{f}/a-file"], 2, "exists and is not a folder"),
    (["--vehicle-timeout", "0"], 2, "--vehicle-timeout 0: must be"),
])
def test_sitl_companion_edges(argv, code, want, files):
    argv = [a.format(f=files) for a in argv]
    p = subprocess.run([sys.executable, "-m", "vtrack.cli", "companion", *argv], env=ENV,
                       capture_output=True, text=True, timeout=120, cwd=files)
    assert p.returncode == code, p.stderr
    _one_clear_line(p.stderr, want)


@pytest.mark.slow
def test_a_second_ctrl_c_during_shutdown_still_writes_the_summary(tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "vtrack.cli", "run", "leader-follow",
                          "--duration", "600", "--out", str(out), "--no-report",
                          "--no-progress"], env=ENV, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        while not (out / "flight.mcap").is_file():  # recording: the flight is under way
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        time.sleep(0.3)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "Traceback" not in err, err
    import json
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and s["stop_reason"] == "SIGINT"
