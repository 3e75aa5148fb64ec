"""Does an all-reduce over fake CPU devices deadlock on a busy machine, with XLA's thread pools as sized?

    python benchmarks/collective_deadlock.py [--runs 5] [--devices 8] [--threads 0,16] [--busy 2] [--json]

XLA:CPU runs a program's thunks on an intra-op thread pool of max(cores, devices) threads, collectives included,
and a device waiting in an all-reduce holds its thread until every device has arrived. On a 2-core machine with 8
fake devices (the test suite's mesh), 7 waiting devices can hold 7 of the 8 threads while the 8th device's work
before the all-reduce waits for a thread. This script runs a small step-like program (a local matmul beside a
cross-device reduction, 2000 calls) in fresh processes, with `--busy` busy loops beside it, once per pool size of
`--threads` per round (0: XLA's default; n: `PJRT_NPROC=n`), and counts the runs XLA reports stuck (its stuck
warning comes after 20 s; a run is killed after `--timeout` seconds). `xvla_jax.distributed.size_cpu_thread_pools` sets twice as many threads
as devices (the tests, `launch/local.sh` runs). With `--json` the last line is `{"hung": {"0": k, "16": k}, "runs": n, ...}`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import time

_PROGRAM = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
mesh = jax.make_mesh((jax.device_count(),), ("data",))
sh, rep = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
def f(x, w):
    y = jnp.tanh(x @ w)                   # local work, split over the intra-op pool
    n = jnp.sum(x * x) + jnp.sum(jnp.sin(x))  # cross-device reductions, independent of it
    return (y @ w.T) * n, jnp.sum(y)
g = jax.jit(f, in_shardings=(sh, rep), out_shardings=(sh, rep))
x = jax.device_put(np.random.rand(jax.device_count() * 64, 256).astype(np.float32), sh)
w = jax.device_put(np.random.rand(256, 256).astype(np.float32), rep)
for _ in range(2000):
    z, m = g(x, w)
    x = z / (1 + jnp.abs(z))
m.block_until_ready()
"""


def _busy(stop_at: float) -> None:
    while time.time() < stop_at:
        pass


def run_once(devices: int, threads: int, timeout: float) -> tuple[bool, float]:
    """(hung, seconds) of one fresh process running the program."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env.pop("PJRT_NPROC", None)
    if threads:
        env["PJRT_NPROC"] = str(threads)
    t0 = time.time()
    try:
        r = subprocess.run([sys.executable, "-c", _PROGRAM], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return True, time.time() - t0
    hung = r.returncode != 0 or "may be stuck" in r.stderr
    return hung, time.time() - t0


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5, help="rounds; each runs every --threads value once")
    p.add_argument("--devices", type=int, default=8)
    p.add_argument("--threads", default="0,16", help="comma-separated pool sizes (0: XLA's default)")
    p.add_argument("--busy", type=int, default=2, help="busy-loop processes beside each run")
    p.add_argument("--timeout", type=float, default=45.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    sizes = [int(t) for t in a.threads.split(",")]
    hung = {str(t): 0 for t in sizes}
    secs = {str(t): [] for t in sizes}
    for i in range(a.runs):
        for t in sizes:
            stop_at = time.time() + a.timeout + 5
            busy = [multiprocessing.Process(target=_busy, args=(stop_at,), daemon=True) for _ in range(a.busy)]
            for b in busy:
                b.start()
            h, s = run_once(a.devices, t, a.timeout)
            for b in busy:
                b.terminate()
            hung[str(t)] += h
            secs[str(t)].append(round(s, 1))
            print(f"round {i + 1}: threads={t or 'default'}: {'HUNG' if h else 'ok'} in {s:.1f}s", flush=True)
    out = {"hung": hung, "runs": a.runs, "devices": a.devices, "busy": a.busy, "cores": os.cpu_count(), "seconds": secs}
    print(json.dumps(out) if a.json else out)
    return out


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
