"""``vtrack.wire.timing.thread_cpu``: the CPU of each thread by name, from
/proc (the vehicle's exit summary ``thread_cpu_s``; bench/sitl_run.py prints it)."""

import sys
import threading
import time

import pytest

from vtrack.wire.timing import thread_cpu


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_busy_thread_is_counted_under_its_name_and_an_idle_one_not():
    done = threading.Event()

    def busy():
        c0 = time.thread_time()
        while time.thread_time() - c0 < 0.3:  # 0.3 s of this thread's own CPU
            pass
        done.wait()

    def idle():
        done.wait()

    threads = [threading.Thread(target=busy, name="busy_0"),
               threading.Thread(target=idle, name="idle_0")]
    for t in threads:
        t.start()
    try:
        while threads[0].is_alive() and thread_cpu().get("busy_0", 0.0) < 0.25:
            time.sleep(0.01)  # CPU time, not wall: as long as the box needs
        cpu = thread_cpu()
    finally:
        done.set()
        for t in threads:
            t.join()
    assert 0.25 <= cpu["busy_0"] <= 0.5, cpu
    assert cpu["idle_0"] < 0.05, cpu
    assert "main" in cpu and cpu["main"] >= 0.0
