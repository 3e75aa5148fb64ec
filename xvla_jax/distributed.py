"""Multi-process start-up: `jax.distributed` from the environment, once, before any JAX computation.

Which cluster we are on is read from the environment, in this order:
1. explicit: `JAX_COORDINATOR_ADDRESS` (host:port), `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`, optionally
   `JAX_LOCAL_DEVICE_IDS` (comma list) — what `launch/local.sh` sets, and what any launcher can set;
2. SLURM with more than one task (`SLURM_NTASKS` > 1): `jax.distributed.initialize()` reads the node list and
   task ids itself (one process per task: per node or per GPU, whatever `srun` started);
3. a Cloud TPU VM pod slice (`TPU_WORKER_HOSTNAMES` lists more than one worker, or `MEGASCALE_*`):
   `jax.distributed.initialize()` auto-detects everything;
4. otherwise a single process: nothing to do.

On the CPU backend, cross-process collectives go through gloo (`jax_cpu_collectives_implementation`), which is how
the tests run several processes with fake CPU devices on one machine.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import sys

log = logging.getLogger(__name__)

_INFO: DistributedInfo | None = None


@dataclasses.dataclass(frozen=True)
class DistributedInfo:
    mode: str  # "single", "explicit", "slurm", "tpu"
    process_index: int
    process_count: int
    local_devices: int
    global_devices: int

    def describe(self) -> str:
        return (
            f"process {self.process_index}/{self.process_count} ({self.mode}); devices: {self.local_devices} "
            f"local, {self.global_devices} global"
        )


def _detect(env) -> tuple[str, dict]:
    if env.get("JAX_COORDINATOR_ADDRESS"):
        missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if not env.get(k)]
        if missing:
            raise ValueError(
                f"JAX_COORDINATOR_ADDRESS={env['JAX_COORDINATOR_ADDRESS']} is set but {missing} "
                "are not: set all three (coordinator host:port, process count, this process's id)"
            )
        try:
            kw = dict(
                coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                num_processes=int(env["JAX_NUM_PROCESSES"]),
                process_id=int(env["JAX_PROCESS_ID"]),
            )
        except ValueError as e:
            raise ValueError(f"JAX_NUM_PROCESSES / JAX_PROCESS_ID must be integers: {e}") from None
        if not 0 <= kw["process_id"] < kw["num_processes"]:
            raise ValueError(f"JAX_PROCESS_ID={kw['process_id']} is outside 0..{kw['num_processes'] - 1}")
        if env.get("JAX_LOCAL_DEVICE_IDS"):
            kw["local_device_ids"] = [int(i) for i in env["JAX_LOCAL_DEVICE_IDS"].split(",")]
        return "explicit", kw
    if int(env.get("SLURM_NTASKS", "1") or 1) > 1 and env.get("SLURM_JOB_ID"):
        return "slurm", {}
    workers = [w for w in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if w]
    if len(workers) > 1 or env.get("MEGASCALE_COORDINATOR_ADDRESS"):
        return "tpu", {}
    return "single", {}


def fake_cpu_device_count(env=None) -> int:
    """How many CPU devices the backend will create, as JAX decides it: `jax_num_cpu_devices` (set by
    `jax.config.update` once jax is imported, or by `JAX_NUM_CPU_DEVICES`) when it is set (≥ 0), else the last
    `--xla_force_host_platform_device_count=N` of `XLA_FLAGS`, else 1."""
    env = os.environ if env is None else env
    configured = getattr(getattr(sys.modules.get("jax"), "config", None), "jax_num_cpu_devices", -1)
    if configured < 0 and env.get("JAX_NUM_CPU_DEVICES", "").strip():
        try:
            configured = int(env["JAX_NUM_CPU_DEVICES"])
        except ValueError:
            raise ValueError(f"JAX_NUM_CPU_DEVICES must be an integer, got {env['JAX_NUM_CPU_DEVICES']!r}") from None
    if configured >= 0:
        return configured
    found = re.findall(r"--xla_force_host_platform_device_count=(\d+)", env.get("XLA_FLAGS", ""))
    return int(found[-1]) if found else 1


def size_cpu_thread_pools(env=None) -> int | None:
    """With N > 1 fake CPU devices (`fake_cpu_device_count`: `--xla_force_host_platform_device_count=N` in
    `XLA_FLAGS` as `launch/local.sh` and the tests set it, or `jax_num_cpu_devices`), set XLA:CPU's thread pools to
    2N threads (`PJRT_NPROC`, read by XLA's `DefaultThreadPoolSize`) unless `PJRT_NPROC` / `NPROC` is set; returns
    the size set, or None. Must run before the backend starts.

    Why: XLA:CPU runs a program's collectives on its intra-op pool, sized max(cores, devices), and a device holds
    its thread in an all-reduce until every device has arrived. On a machine with fewer cores than devices, N − 1
    devices waiting in an all-reduce can hold N − 1 of the N threads while the last device's work before it waits
    for a thread: a deadlock (`benchmarks/collective_deadlock.py`: 5 of 5 runs hung beside two busy loops at 8
    devices, 0 of 5 at 16 threads). With 2N threads every device keeps one to reach its collective.
    """
    env = os.environ if env is None else env
    devices = fake_cpu_device_count(env)
    if devices <= 1 or env.get("PJRT_NPROC") or env.get("NPROC"):
        return None
    threads = 2 * devices
    env["PJRT_NPROC"] = str(threads)
    return threads


def initialize(env=None) -> DistributedInfo:
    """Start `jax.distributed` if the environment says we are one of several processes; idempotent. Sizes the CPU
    thread pools for fake devices first (`size_cpu_thread_pools`)."""
    global _INFO
    if _INFO is not None:
        return _INFO
    env = os.environ if env is None else env
    size_cpu_thread_pools(env)
    import jax

    mode, kwargs = _detect(env)
    if mode != "single":
        platforms = env.get("JAX_PLATFORMS", "")
        if platforms == "cpu" or env.get("XVLA_CPU_COLLECTIVES"):
            jax.config.update("jax_cpu_collectives_implementation", env.get("XVLA_CPU_COLLECTIVES", "gloo"))
        jax.distributed.initialize(**kwargs)
    _INFO = DistributedInfo(
        mode=mode,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        local_devices=jax.local_device_count(),
        global_devices=jax.device_count(),
    )
    log.info("distributed: %s", _INFO.describe())
    return _INFO


def is_main_process() -> bool:
    """True on process 0: the one that writes logs, TensorBoard and side files."""
    import jax

    return jax.process_index() == 0


def say(msg: str) -> None:
    """Print a start-up / progress line once (process 0)."""
    if is_main_process():
        print(msg, flush=True)


def barrier(name: str) -> None:
    """Wait for every process (a no-op for one): after process 0 wrote files the others read."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
