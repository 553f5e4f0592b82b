"""Lower a worker thread's scheduling priority (its nice), never raise anything.

A lockstep tick is a chain of hand-offs between the vehicle's and the companion's main
threads; on a 2-core box the render thread (vehicle) and the vision and recorder
threads (companion) are runnable at the same time, and a main thread woken by the
other process's tick or ack then queues behind one of them for a scheduler slice.  A
worker at a higher nice (``os.setpriority`` on its own thread id, Linux: nice is per
thread) is preempted by the woken main thread at once; it still gets every cycle the
main threads leave (the cores are ≈ 70 % busy in lockstep), and what it computes does
not change (lockstep joins its results at fixed ticks).

``$VTRACK_WORKER_NICE`` (default :data:`WORKER_NICE`; 0 leaves the threads alone)."""

from __future__ import annotations

import os

__all__ = ["WORKER_NICE", "worker_nice", "lower_this_thread"]

WORKER_NICE = 10


def worker_nice() -> int:
    """The nice increment for worker threads (``$VTRACK_WORKER_NICE``, else the default)."""
    try:
        return max(0, min(19, int(os.environ.get("VTRACK_WORKER_NICE", WORKER_NICE))))
    except ValueError:
        return WORKER_NICE


def lower_this_thread(increment: int | None = None) -> bool:
    """Add ``increment`` (default :func:`worker_nice`) to the calling thread's nice.
    Returns False where it cannot (not Linux, or refused); never raises."""
    import threading

    n = worker_nice() if increment is None else int(increment)
    if n <= 0 or not hasattr(os, "setpriority"):
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + n)
        return True
    except (OSError, AttributeError):
        return False
