"""Train-step speed and memory on an accelerator: the 0.9B step in bf16 at the largest batch that fits, plus shape a.

    python benchmarks/device_bench.py [--batches 64,32,16,8,4] [--steps 5] [--json]

For each shape: compile (seconds), median step time, samples/s, MFU = model FLOPs (`shapes.train_step_flops`:
XLA's cost analysis of the step with its stacks unrolled, no remat) ÷ step time ÷ the chip's dense bf16 peak
(H100/H200 SXM: 989 TFLOP/s; `--peak-tflops` for others), and the device's peak memory.
Batches are tried from large to small; one that does not fit (RESOURCE_EXHAUSTED at compile or run) is reported
and the next is tried. One JSON line per result. Run by `benchmarks/device_check.sh`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from shapes import host_batch, model_config, one_device_setup, random_params, train_step_flops

DENSE_BF16_TFLOPS = {
    "H100": 989.0,
    "H200": 989.0,
    "A100": 312.0,
    "L4": 121.0,
    "TPU v5 lite": 197.0,
    "TPU v4": 275.0,
    "TPU v5p": 459.0,
}


def _args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", default="b,a")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--batches", default="64,32,16,8,4,2")
    p.add_argument("--a-batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--remat", type=int, default=1, help="rematerialize blocks at shape b (0/1)")
    p.add_argument("--peak-tflops", type=float, default=0.0)
    p.add_argument("--json", action="store_true")
    return p.parse_args()


def peak_flops(kind: str, override: float) -> float | None:
    if override:
        return override * 1e12
    for name, tf in DENSE_BF16_TFLOPS.items():
        if name.lower() in kind.lower():
            return tf * 1e12
    return None


def run(shape: str, dtype: str, batch: int, steps: int, remat: bool) -> dict:
    import jax
    import numpy as np

    from xvla_jax.training import state, step

    over = {"transformer": {"remat": remat}} if shape == "b" else {}  # shape b's default is remat on
    cfg = model_config(shape, dtype, **over)
    dev = jax.devices()[0]
    s = one_device_setup(cfg, dev)
    st = state.create(s, random_params(s), 0)
    t = time.perf_counter()
    fn = step.compile_train_step(s, batch)
    compile_s = time.perf_counter() - t
    flops = train_step_flops(cfg, batch)  # model FLOPs: the compiled step's analysis counts a scanned stack once
    b = step.put_batch(s, host_batch(cfg, batch))
    total = step.total_steps_input(s)
    st, m = fn(st, b, total)
    jax.block_until_ready(m)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        st, m = fn(st, b, total)
        jax.block_until_ready(m["loss"])
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    stats = dev.memory_stats() or {}
    peak = peak_flops(dev.device_kind, _ARGS.peak_tflops)
    return {
        "shape": shape,
        "dtype": dtype,
        "batch": batch,
        "remat": bool(cfg.transformer.remat),
        "device": dev.device_kind,
        "compile_s": round(compile_s, 1),
        "step_s": round(med, 4),
        "samples_per_s": round(batch / med, 1),
        "step_tflop": round(flops / 1e12, 3),
        "mfu": round(flops / med / peak, 3) if peak else None,
        "peak_memory_gib": round(stats.get("peak_bytes_in_use", 0) / 2**30, 2),
        "loss": float(m["loss"]),
        "jax": jax.__version__,
    }


_ARGS = None


def main():
    global _ARGS
    _ARGS = a = _args()
    import gc

    for shape in filter(None, a.shapes.split(",")):
        batches = [int(x) for x in a.batches.split(",")] if shape == "b" else [a.a_batch]
        for batch in batches:
            try:
                res = run(shape, a.dtype, batch, a.steps, bool(a.remat))
            except Exception as e:
                if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower():
                    raise
                print(json.dumps({"shape": shape, "batch": batch, "fits": False, "error": str(e)[:200]}), flush=True)
                gc.collect()
                continue
            print(json.dumps(res), flush=True)
            break


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
