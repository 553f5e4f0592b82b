"""Wall time per stage of a process loop, for the exit summary and ``bench/sitl_run.py``.

    st = Stages()
    with st("vision"):
        ...
    st.as_dict()  # {"vision": {"s": 1.23, "n": 300}, ...}
"""

from __future__ import annotations

import time
from contextlib import contextmanager

__all__ = ["Stages"]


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
