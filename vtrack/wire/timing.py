"""Wall time per stage of a process loop, for the exit summary and ``bench/sitl_run.py``.

    st = Stages()
    with st("vision"):
        ...
    st.as_dict()  # {"vision": {"s": 1.23, "n": 300}, ...}
"""

from __future__ import annotations

import time
from contextlib import contextmanager

__all__ = ["Stages", "thread_cpu"]


class Stages:
    def __init__(self):
        self.s: dict[str, float] = {}
        self.n: dict[str, int] = {}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float, count: int = 1):
        self.s[name] = self.s.get(name, 0.0) + seconds
        self.n[name] = self.n.get(name, 0) + count

    def as_dict(self) -> dict:
        return {k: {"s": round(v, 4), "n": self.n[k]} for k, v in self.s.items()}


def thread_cpu() -> dict:
    """CPU seconds (user + sys) of each thread of this process by name, from
    ``/proc/self/task/*/stat`` (Linux; {} elsewhere): ``main``, Python threads by their
    ``threading`` name (``render_0``, ``vision_0``), others (zenoh's ``rx-0``, ``tx-0``,
    ...) by the kernel's; threads of one name summed.  The vehicle's and the lockstep
    companion's exit summaries carry it as ``thread_cpu_s`` (bench/sitl_run.py prints it)."""
    import os
    import threading

    names = {t.native_id: t.name for t in threading.enumerate()}
    names[threading.main_thread().native_id] = "main"
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out: dict = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat", "rb") as f:
                stat = f.read()
            # the name is in parentheses and may hold spaces: fields after the last ')'
            comm = stat[stat.index(b"(") + 1:stat.rindex(b")")].decode(errors="replace")
            fields = stat[stat.rindex(b")") + 2:].split()
            cpu = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        except (OSError, ValueError, IndexError):
            continue
        name = names.get(int(tid), comm)
        out[name] = out.get(name, 0.0) + cpu
    return out
