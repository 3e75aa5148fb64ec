"""Train-step speed and memory: measured for `small`/`base` on this machine, AOT-planned for `0.9b`.

    python benchmarks/train_step.py [--config small,base] [--batch 8] [--steps 5] [--plan 0.9b] \\
        [--fsdp 1,2,4,8] [--plan-batch 8] [--json]

Measured configs run on one device of the default backend (fp32 params, the model variant's compute dtype;
fake batches): compile time is reported separately, the step time is the median of `--steps` steady-state
steps. The plan compiles the 0.9b train step ahead of time for `fsdp` = 1, 2, 4, 8 fake CPU devices (no weights
allocated) and reports XLA's per-device memory and the per-device train state vs 1/fsdp of replicated (target:
within 10 % at fsdp = 8). With `--json` every result is one JSON object per line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from shapes import one_device_setup, random_params


def _args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="small,base", help="model variants to time (comma list; '' = none)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--plan", default="0.9b", help="variant to AOT-plan ('' = none)")
    p.add_argument("--fsdp", default="1,2,4,8")
    p.add_argument("--plan-batch", type=int, default=8)
    p.add_argument("--plan-dtype", default="bfloat16")
    p.add_argument("--json", action="store_true")
    return p.parse_args()


def _emit(res: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(res), flush=True)
    else:
        print("  ".join(f"{k}={v}" for k, v in res.items()), flush=True)


def measure(variant: str, batch: int, steps: int) -> dict:
    import jax
    import numpy as np

    from xvla_jax.models import config as mconfig
    from xvla_jax.training import fake_data, state, step

    # "base" (224 px, patch 16, 197 tokens/view) with 3 views needs 671 positions > max_len_seq 512: time 2 views
    overrides = {"base": dict(num_views=2)}.get(variant, {})
    cfg = mconfig.variant(variant, **overrides)
    s = one_device_setup(cfg)
    st = state.create(s, random_params(s), 0)
    t0 = time.time()
    fn = step.compile_train_step(s, batch)
    compile_s = time.time() - t0
    ma = fn.memory_analysis()
    it = fake_data.FakeIterator(cfg, batch)
    batches = [step.put_batch(s, next(it)) for _ in range(2)]
    total = step.total_steps_input(s)
    st, m = fn(st, batches[0], total)  # warm-up
    jax.block_until_ready(m)
    times = []
    for i in range(steps):
        t = time.time()
        st, m = fn(st, batches[i % 2], total)
        jax.block_until_ready(m["loss"])
        times.append(time.time() - t)
    med = float(np.median(times))
    return {
        "kind": "measured",
        "config": variant,
        "device": jax.devices()[0].device_kind,
        "batch": batch,
        "params": int(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(s.model_param_shapes))),
        "num_views": cfg.num_views,
        "dtype": cfg.dtype,
        "compile_s": round(compile_s, 1),
        "step_s": round(med, 4),
        "samples_per_s": round(batch / med, 2),
        "per_device_bytes": {
            "arguments": int(ma.argument_size_in_bytes),
            "outputs": int(ma.output_size_in_bytes),
            "temporaries": int(ma.temp_size_in_bytes),
        },
        "loss": float(m["loss"]),
    }


def plan(variant: str, fsdp: int, batch: int, dtype: str) -> dict:
    import math

    import jax

    from xvla_jax import sharding
    from xvla_jax.models import config as mconfig
    from xvla_jax.training import optimizer, state, step

    cfg = mconfig.variant(variant, dtype=dtype)
    mesh = sharding.make_mesh([("data", 1), ("fsdp", fsdp), ("tensor", 1)], devices=jax.devices()[:fsdp])
    s = state.setup(cfg, optimizer.OptimizerConfig(), mesh, sharding.DEFAULT_RULES)
    per_dev = sharding.bytes_per_device(s.abstract, s.shardings)
    repl = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(s.abstract))
    t0 = time.time()
    compiled = step.compile_train_step(s, batch)
    ma = compiled.memory_analysis()
    return {
        "kind": "plan",
        "config": variant,
        "encoder": dict(cfg.encoder).get("kind"),
        "dtype": dtype,
        "fsdp": fsdp,
        "batch": batch,
        "compile_s": round(time.time() - t0, 1),
        "state_bytes_per_device": int(per_dev),
        "state_bytes_replicated": int(repl),
        "state_vs_ideal": round(per_dev / (repl / fsdp), 4),
        "per_device_bytes": {
            "arguments": int(ma.argument_size_in_bytes),
            "outputs": int(ma.output_size_in_bytes),
            "temporaries": int(ma.temp_size_in_bytes),
        },
    }


def main():
    a = _args()
    fsdps = [int(x) for x in a.fsdp.split(",") if x] if a.plan else []
    n = max(fsdps + [1])
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if n > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}"
    for v in filter(None, a.config.split(",")):
        _emit(measure(v, a.batch, a.steps), a.json)
    for f in fsdps:
        _emit(plan(a.plan, f, a.plan_batch, a.plan_dtype), a.json)


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
