"""Florence-2 vision tower forward time (DaViT + image projection, what X-VLA runs per camera view).

    python benchmarks/florence_forward.py [--size large] [--batch 1] [--image-size 224] [--iters 5] [--json]

Prints the jit compile time and the steady-state time per image at fp32 on the default backend. Weights are
random (numpy-filled abstract shapes: no init compile); speed does not depend on their values.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax import xla_compile
from xvla_jax.models.florence import encoder as fenc


def build(size: str, image_size: int, dtype) -> fenc.Encoder:
    cfg = fenc.config_from_dict({"size": size})
    with nnx.use_eager_sharding(False):
        abstract = nnx.eval_shape(
            lambda: fenc.Encoder(cfg, image_size=image_size, text_len=50, dtype=dtype, rngs=nnx.Rngs(0))
        )
    graphdef, state = nnx.split(abstract)
    rng = np.random.default_rng(0)
    pure = jax.tree.map(
        lambda s: jnp.asarray(0.02 * rng.standard_normal(s.shape, dtype=np.float32)), nnx.to_pure_dict(state)
    )
    nnx.replace_by_pure_dict(state, pure)
    return nnx.merge(graphdef, state)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="large")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--json", action="store_true", help="print a JSON line last")
    args = ap.parse_args()

    dtype = jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32
    t0 = time.perf_counter()
    enc = build(args.size, args.image_size, dtype)
    build_s = time.perf_counter() - t0
    graphdef, state = nnx.split(enc)
    fwd = jax.jit(lambda st, x: nnx.merge(graphdef, st).image_features(x))
    x = jnp.asarray(
        np.random.default_rng(1).standard_normal((args.batch, args.image_size, args.image_size, 3), dtype=np.float32)
    )
    t0 = time.perf_counter()
    compiled = xla_compile.compile(fwd.lower(state, x))
    compile_s = time.perf_counter() - t0
    compiled(state, x).block_until_ready()  # warm-up
    times = []
    for _ in range(args.iters):
        t0 = time.perf_counter()
        compiled(state, x).block_until_ready()
        times.append(time.perf_counter() - t0)
    per_image = float(np.median(times)) / args.batch
    n = fenc.tokens_per_image(enc.cfg, args.image_size)
    print(
        f"florence2-{args.size} vision tower ({args.dtype}, {args.image_size}px, batch {args.batch}, "
        f"{jax.devices()[0].platform}, {jax.device_count()} device(s)) → {n} tokens/image"
    )
    print(f"  weights fill:  {build_s:8.2f} s")
    print(f"  compile:       {compile_s:8.2f} s")
    print(
        f"  forward:       {per_image * 1e3:8.1f} ms / image (median of {args.iters}; min "
        f"{min(times) / args.batch * 1e3:.1f} ms)"
    )
    if args.json:
        print(
            json.dumps(
                {
                    "size": args.size,
                    "dtype": args.dtype,
                    "image_size": args.image_size,
                    "batch": args.batch,
                    "platform": jax.devices()[0].platform,
                    "compile_s": compile_s,
                    "forward_ms_per_image": per_image * 1e3,
                    "iters": args.iters,
                }
            )
        )


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
