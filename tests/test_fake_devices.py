"""The suite's fake CPU devices (tests/conftest.py): XLA's thread pools are sized so that collectives cannot
starve each other (benchmarks/collective_deadlock.py shows the deadlock without it)."""

import os

import jax
import pytest


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads through Linux's /proc")
def test_xla_has_twice_as_many_intra_op_threads_as_devices():
    assert jax.device_count() == 8
    names = []
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                names.append(f.read().strip())
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
    intra_op = sum(n.endswith("XLAEigen") for n in names)  # XLA:CPU's intra-op pool, where collectives wait
    assert intra_op >= 2 * jax.device_count(), f"{intra_op} XLAEigen threads for {jax.device_count()} devices"
