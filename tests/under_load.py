"""Run a command with both cores saturated by busy-looping processes (issue 13: tests
must hold under load).  ``python tests/under_load.py CMD ARGS...`` exits with CMD's code.

The hogs run at normal priority, one per core, and are killed when the command ends,
however it ends."""

import multiprocessing as mp
import os
import subprocess
import sys


def _spin():
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF


def main() -> int:
    if len(sys.argv) < 2:
        print("usage: under_load.py CMD [ARGS...]", file=sys.stderr)
        return 2
    hogs = [mp.Process(target=_spin, daemon=True) for _ in range(os.cpu_count() or 2)]
    for h in hogs:
        h.start()
    try:
        return subprocess.call(sys.argv[1:])
    finally:
        for h in hogs:
            h.kill()


if __name__ == "__main__":
    sys.exit(main())
