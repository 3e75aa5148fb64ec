"""Plan a run on a CPU: parameter counts and the per-device memory of the compiled train step.

    python -m xvla_jax.inspect --config configs/pretrain.py --mesh data=2,fsdp=4 --batch 64 [--json]
    python -m xvla_jax.inspect --config configs/demo.py --config.model.transformer.depth=4

The train step is lowered and compiled ahead of time for fake CPU devices laid out as `--mesh` (the device count
is set from the mesh before JAX initialises); no weights are allocated: the state and the batch are abstract
`ShapeDtypeStruct`s with shardings. Memory figures are XLA's per-device analysis of that SPMD program on the
CPU backend (an accelerator compiler fuses and schedules differently, so treat temporaries as an estimate;
arguments/outputs, i.e. state + batch, are exact). With `--json` the last line is
`{"params": {"total": N, "<module>": N, ...}, "per_device_bytes": {"arguments": N, "outputs": N,
"temporaries": N, "total": N}, "mesh": {...}}`.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import jax
from absl import app, flags
from ml_collections import config_flags

from xvla_jax import allocator
from xvla_jax import sharding as _sharding
from xvla_jax.models import xvla as _xvla
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import run_state as _run_state
from xvla_jax.training import step as _step


def _set_fake_devices(n: int) -> None:
    """Must run before the first JAX operation."""
    os.environ["JAX_PLATFORMS"] = "cpu"
    kept = " ".join(
        f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")
    )
    os.environ["XLA_FLAGS"] = f"{kept} --xla_force_host_platform_device_count={n}".strip()
    jax.config.update("jax_platforms", "cpu")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as e:  # the backend is already up (e.g. imported from a test): keep what it has
        if len(jax.devices()) < n:
            raise RuntimeError(
                f"inspect needs {n} devices but JAX is already initialised with "
                f"{len(jax.devices())}; run it as `python -m xvla_jax.inspect`"
            ) from e


def plan(config, mesh_axes, batch_size: int) -> dict:
    """Param counts + per-device memory of the AOT-compiled train step (call after the devices exist)."""
    exp = _experiment.from_config(config)
    mcfg = exp.model
    mesh = _sharding.make_mesh(mesh_axes)
    _sharding.check_batch_size(batch_size, mesh, list(exp.mesh.rules))
    s, _ = _run_state.make_setup(exp, mesh)
    counts = _xvla.param_counts(_xvla.abstract(mcfg), depth=2)
    t0 = time.time()
    compiled = _step.compile_train_step(s, batch_size)
    compile_s = time.time() - t0
    ma = compiled.memory_analysis()
    args = int(ma.argument_size_in_bytes)
    outs = int(ma.output_size_in_bytes)
    temps = int(ma.temp_size_in_bytes)
    alias = int(getattr(ma, "alias_size_in_bytes", 0))
    state_bytes = _sharding.bytes_per_device(s.abstract, s.shardings)
    replicated_state = sum(math.prod(x.shape) * x.dtype.itemsize for x in _leaves(s.abstract))
    return {
        "params": {k: int(v) for k, v in counts.items()},
        "per_device_bytes": {
            "arguments": args,
            "outputs": outs,
            "temporaries": temps,
            "total": args + outs - alias + temps,
        },
        "state_bytes_per_device": int(state_bytes),
        "state_bytes_replicated": int(replicated_state),
        "mesh": {k: int(v) for k, v in mesh.shape.items()},
        "batch_size": batch_size,
        "compile_s": round(compile_s, 2),
    }


def _leaves(tree):
    return jax.tree.leaves(tree)


def _mib(n: int) -> str:
    return f"{n / 2**20:,.1f} MiB"


def main(argv) -> dict:
    from absl import flags

    cfg = flags.FLAGS.config
    axes = _sharding.parse_mesh_arg(flags.FLAGS.mesh) if flags.FLAGS.mesh else [tuple(a) for a in cfg.mesh]
    fixed = _sharding.mesh_size(axes)
    if fixed is None:
        n = int(flags.FLAGS.devices)
    else:
        n = fixed
    _set_fake_devices(n)
    batch = int(flags.FLAGS.batch or cfg.batch_size)
    res = plan(cfg, axes, batch)
    print(f"mesh {res['mesh']} ({n} fake CPU devices), batch {batch}")
    print("params by module:")
    for k, v in res["params"].items():
        print(f"  {k:40s} {v:>15,}")
    pd = res["per_device_bytes"]
    print(
        f"per device: arguments {_mib(pd['arguments'])}, outputs {_mib(pd['outputs'])}, temporaries "
        f"{_mib(pd['temporaries'])}, total {_mib(pd['total'])}; train state {_mib(res['state_bytes_per_device'])} "
        f"(replicated would be {_mib(res['state_bytes_replicated'])}); compiled in {res['compile_s']}s"
    )
    if flags.FLAGS.json:
        print(
            json.dumps(
                {k: res[k] for k in ("params", "per_device_bytes", "mesh")}
                | {"state_bytes_per_device": res["state_bytes_per_device"], "batch_size": batch}
            ),
            flush=True,
        )
    return res


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    config_flags.DEFINE_config_file(
        "config", None, "experiment config file (configs/<name>.py[:<arg>])", lock_config=True
    )
    flags.DEFINE_string("mesh", "", "mesh axes, e.g. data=2,fsdp=4 (default: the config's mesh)")
    flags.DEFINE_integer("batch", 0, "global batch size (default: the config's batch_size)")
    flags.DEFINE_integer("devices", 8, "fake device count when the mesh has a -1 axis")
    flags.DEFINE_bool("json", False, "print a JSON last line")
    flags.mark_flags_as_required(["config"])
    app.run(lambda argv: main(argv) and None)
    sys.exit(0)
