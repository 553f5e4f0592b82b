"""Start ``sitl vehicle`` as a real subprocess and talk to it (shared by the tests)."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _port_block() -> range:
    """This pytest process's own ports: a block of [10000, the kernel's ephemeral range),
    one per pytest-xdist worker (``PYTEST_XDIST_WORKER`` = gw0, gw1, ...; the serial run
    has a block of its own).  Below the ephemeral range no outgoing connection and no
    ``bind(0)`` (``sitl run``'s own) is ever given one of them."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            top = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        top = 32768
    top = max(min(top, 65536), 12000)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    index = int(worker[2:]) + 1 if worker[2:].isdigit() else 0
    size = (top - 10000) // (count + 1)
    first = 10000 + (index % (count + 1)) * size
    return range(first, first + size)


_BLOCK = _port_block()
# a random start (another pytest on the machine has the same blocks), then in turn: a
# port handed out is not handed out again before the whole block has been
_NEXT = [int.from_bytes(os.urandom(4), "little") % len(_BLOCK)]


def free_port(kind=socket.SOCK_STREAM) -> int:
    """A loopback port of ``kind`` free now, for a process the test starts to bind.

    Not ``bind(0)``: under ``pytest -n 2`` (``make test``) the other worker's ``bind(0)``,
    or any outgoing connection, may be given the same port between this close and the
    child's bind.  Each worker draws from its own block (``_port_block``), in turn, and
    keeps the first one it can bind now."""
    for _ in range(len(_BLOCK)):
        port = _BLOCK[_NEXT[0] % len(_BLOCK)]
        _NEXT[0] += 1
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise OSError(f"no free port in {_BLOCK}")


class VehicleProcess:
    def __init__(self, *args, stats=None):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.stats = stats
        cmd = [sys.executable, "-m", "vtrack.cli", "vehicle", "--listen", self.endpoint,
               *args]
        if stats:
            cmd += ["--stats-out", str(stats)]
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env=env, text=True)

    def stop(self, sig=signal.SIGINT, timeout=15):
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            raise AssertionError(f"vehicle did not stop on {sig!r}: {err[-2000:]}")
        self.stderr = err
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.stop()


def wait_until(fn, timeout, what="condition", step=0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = fn()
        if r:
            return r
        time.sleep(step)
    raise AssertionError(f"timed out waiting for {what}")


def proc_gone(pid: int) -> bool:
    """The process ``pid`` has ended (gone, or a zombie not yet reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def children_of(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (from /proc)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
                pass
    return out
