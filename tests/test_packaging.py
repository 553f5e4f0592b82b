"""The package works outside the checkout (issue 11): the built wheel, installed
non-editably into a fresh venv, flies ``sitl run leader-follow --duration 5`` from an
empty directory elsewhere and writes its four files; ``--version`` on both commands.

Slow: builds a wheel and installs it, without its dependencies, into a new venv that
sees the test interpreter's site-packages through a ``.pth`` line (a plain path line: the
``.pth`` files there, the checkout's editable finder among them, are not run), then
``pip check`` proves every dependency the wheel declares resolves. Installing the
dependencies afresh (≈ 70 s) is what CI's own ``pip install -e '.[test]'`` already does
on its fresh machine."""

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

import vtrack

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_wheel_installs_and_flies_outside_the_checkout(tmp_path):
    dist = tmp_path / "dist"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist),
                    str(ROOT)], check=True, env=env, timeout=600)
    wheels = list(dist.glob("vtrack-*.whl"))
    assert len(wheels) == 1, wheels
    venv = tmp_path / "venv"
    # no pip of its own (ensurepip was a third of this test): the test interpreter's pip
    # installs into it and checks it (``pip --python``, pip >= 22.3)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    vpy = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(vpy)]
    subprocess.run(pip + ["install", "-q", "--no-deps", str(wheels[0])],
                   check=True, env=env, timeout=300)
    own = subprocess.run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         env=env, capture_output=True, text=True, check=True).stdout.strip()
    deps = sysconfig.get_paths()["purelib"]
    Path(own, "vtrack-test-deps.pth").write_text(deps + "\n")
    check = subprocess.run(pip + ["check"], env=env, capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    work = tmp_path / "elsewhere"
    work.mkdir()
    # the installed package, not the checkout
    where = subprocess.run([str(vpy), "-c", "import vtrack; print(vtrack.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True)
    assert str(venv) in where.stdout and str(ROOT) not in where.stdout, where.stdout
    for cmd in ("sitl", "gcs"):
        v = subprocess.run([str(venv / "bin" / cmd), "--version"], cwd=work, env=env,
                           capture_output=True, text=True, timeout=60)
        assert v.returncode == 0 and vtrack.__version__ in v.stdout, (cmd, v.stdout, v.stderr)
    r = subprocess.run([str(venv / "bin" / "sitl"), "run", "leader-follow", "--duration", "5",
                        "--out", "run", "--no-progress"], cwd=work, env=dict(env, MPLBACKEND="Agg"),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    run = work / "run"
    for name in ("report.png", "summary.json", "flight.mcap", "flight.tlog"):
        assert (run / name).is_file() and (run / name).stat().st_size > 0, name
    summary = json.loads((run / "summary.json").read_text())
    assert summary["scenario"] == "leader-follow"
    assert summary["sim_time_s"] >= 4.5
