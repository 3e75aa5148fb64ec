"""benchmarks/serve_latency.py: the sweep's CPU split by thread group, read from /proc."""

import importlib.util
import os
import threading
import time

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_serve_latency", os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "serve_latency.py")
)
serve_latency = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(serve_latency)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="per-thread CPU is read from Linux's /proc")
def test_thread_cpu_charges_a_busy_thread_to_its_group():
    spun, read = threading.Event(), threading.Event()

    def spin():  # burns 0.3 s of its own CPU time, however loaded the machine is, then waits to be read
        while time.thread_time() < 0.3:
            pass
        spun.set()
        read.wait(60)

    before = serve_latency._thread_cpu()
    worker = threading.Thread(target=spin, name="AnyIO worker thread")
    worker.start()
    assert spun.wait(120)
    after = serve_latency._thread_cpu()  # while it is alive: an ended thread leaves /proc/self/task
    read.set()
    worker.join()
    by = serve_latency._cpu_by_group(before, after, n_requests=10)
    assert set(by) == {"xla_pool", "request_workers", "batcher", "event_loop", "other"}
    # 0.3 s over 10 requests is 30 ms per request; /proc counts in clock ticks (10 ms here)
    assert 28.0 <= by["request_workers"] <= 33.0, by
    assert by["batcher"] == 0.0 and by["event_loop"] == 0.0
