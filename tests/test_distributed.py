import os
import socket
import subprocess
import sys
import textwrap

import jax
import pytest

from xvla_jax import distributed


def test_detects_explicit_slurm_tpu_and_single():
    mode, kw = distributed._detect(
        {
            "JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234",
            "JAX_NUM_PROCESSES": "4",
            "JAX_PROCESS_ID": "2",
            "JAX_LOCAL_DEVICE_IDS": "0,1",
        }
    )
    assert mode == "explicit"
    assert kw == dict(coordinator_address="10.0.0.1:1234", num_processes=4, process_id=2, local_device_ids=[0, 1])
    assert distributed._detect({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "16"})[0] == "slurm"
    assert distributed._detect({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"})[0] == "single"
    assert distributed._detect({"TPU_WORKER_HOSTNAMES": "w0,w1,w2,w3"})[0] == "tpu"
    assert distributed._detect({"TPU_WORKER_HOSTNAMES": "w0"})[0] == "single"
    assert distributed._detect({})[0] == "single"


def test_incomplete_or_bad_explicit_settings_are_named():
    with pytest.raises(ValueError, match=r"JAX_PROCESS_ID"):
        distributed._detect({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2"})
    with pytest.raises(ValueError, match="outside"):
        distributed._detect({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2"})
    with pytest.raises(ValueError, match="integers"):
        distributed._detect({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"})


def test_fake_cpu_devices_get_twice_as_many_xla_threads_unless_set():
    flags = "--xla_backend_optimization_level=0 --xla_force_host_platform_device_count=4"
    env = {"XLA_FLAGS": flags}
    assert distributed.size_cpu_thread_pools(env) == 8 and env["PJRT_NPROC"] == "8"
    for kept in ({"XLA_FLAGS": flags, "PJRT_NPROC": "3"}, {"XLA_FLAGS": flags, "NPROC": "3"}):
        assert distributed.size_cpu_thread_pools(dict(kept)) is None  # the user's own size stands
    for none in ({}, {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}):
        env = dict(none)
        assert distributed.size_cpu_thread_pools(env) is None and "PJRT_NPROC" not in env


def test_the_device_count_is_read_as_jax_reads_it():
    flags = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    assert distributed.fake_cpu_device_count({}) == 1
    assert distributed.fake_cpu_device_count(flags) == 4
    env = {"JAX_NUM_CPU_DEVICES": "3"}
    assert distributed.size_cpu_thread_pools(env) == 6 and env["PJRT_NPROC"] == "6"
    # jax_num_cpu_devices wins over the XLA flag when it is set, as in JAX's CPU client
    assert distributed.fake_cpu_device_count({**flags, "JAX_NUM_CPU_DEVICES": "2"}) == 2
    assert distributed.fake_cpu_device_count({**flags, "JAX_NUM_CPU_DEVICES": "-1"}) == 4
    with pytest.raises(ValueError, match="JAX_NUM_CPU_DEVICES must be an integer, got 'eight'"):
        distributed.fake_cpu_device_count({"JAX_NUM_CPU_DEVICES": "eight"})


def test_devices_set_by_jax_config_get_their_threads_too():
    # a user's script: jax imported, `jax_num_cpu_devices` set in code, then the project's start-up
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_num_cpu_devices", 5)
        from xvla_jax import distributed
        info = distributed.initialize()
        import os
        print(os.environ["PJRT_NPROC"], info.local_devices)
        """
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "NPROC", "XLA_FLAGS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["10", "5"]


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads through Linux's /proc")
def test_the_suites_fake_devices_run_on_twice_as_many_xla_threads():
    # conftest.py sizes the pools; without it 7 of the 8 devices waiting in an all-reduce could hold all but one
    # thread (benchmarks/collective_deadlock.py)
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_WORKER = textwrap.dedent("""
    import numpy as np
    from xvla_jax import distributed
    info = distributed.initialize()
    import jax, jax.numpy as jnp
    from jax.sharding import AxisType, NamedSharding, PartitionSpec as P
    mesh = jax.make_mesh((jax.device_count(),), ("data",), axis_types=(AxisType.Auto,))
    local = np.arange(4, dtype=np.float32) + 10 * info.process_index
    x = jax.make_array_from_process_local_data(NamedSharding(mesh, P("data")), local)
    print("RESULT", info.mode, info.process_index, info.process_count, info.global_devices, float(jnp.sum(x)))
""")


def test_two_processes_join_one_gloo_mesh_on_loopback():
    port = free_port()
    procs = []
    for pid in range(2):
        env = dict(
            os.environ,
            JAX_PLATFORMS="cpu",
            XLA_FLAGS="--xla_force_host_platform_device_count=4",
            JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
            JAX_NUM_PROCESSES="2",
            JAX_PROCESS_ID=str(pid),
        )
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", _WORKER], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
        )
    outs = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=120)
            outs.append(out)
            assert p.returncode == 0, out
    finally:
        for p in procs:
            p.kill()
    results = sorted(line.split()[1:] for out in outs for line in out.splitlines() if line.startswith("RESULT"))
    # Each process contributed its 4 local values to one 8-device global array: 0+1+2+3 + 10+11+12+13 = 52.
    assert results == [["explicit", "0", "2", "8", "52.0"], ["explicit", "1", "2", "8", "52.0"]]
