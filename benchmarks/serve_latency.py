"""Action-server request latency on this machine: p50/p95 of `POST /act` and where the time goes.

    python benchmarks/serve_latency.py [--variant small] [--requests 50] [--steps 10] [--json]

Builds a randomly initialized model of `--variant` (no download), saves it as an inference checkpoint, serves it
on a loopback port and sends LIBERO-style requests (two 256x256 uint8 views as json-numpy strings, 20-d proprio,
domain 3, steps 10) with the stdlib client. Per request the server's `Server-Timing` header splits the time into
decode (JSON + base64 + image arrays), preprocess (resize to the model's image size, tokenize, proprio) and sample
(the compiled sampler); the rest is HTTP and response encoding. With `--json` the last line is
`{"p50_ms": .., "p95_ms": .., ...}`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np


def _timings(header: str) -> dict[str, float]:
    out = {}
    for part in header.split(","):
        name, _, dur = part.strip().partition(";dur=")
        out[name] = float(dur)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="small")
    p.add_argument("--requests", type=int, default=50)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--image-size", type=int, default=256, help="side of the client's camera images")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    import jax
    from flax import nnx

    from xvla_jax import checkpoint, policy
    from xvla_jax.data import tokenizer
    from xvla_jax.models import config, xvla
    from xvla_jax.serving import client, server

    cfg = config.variant(args.variant)
    tmp = tempfile.TemporaryDirectory(prefix="xvla_serve_bench_")
    workdir = tmp.name
    t = time.perf_counter()
    model = xvla.create(cfg, seed=0)
    tokenizer.train_word_level(["put the bowl on the plate", "open the top drawer"],
                               os.path.join(workdir, "assets", "tokenizer"))
    meta = {"model": cfg.to_dict(), "data": None, "tokenizer": "assets/tokenizer", "versions": checkpoint.versions(),
            "source": "convert", "domains": {"libero": {"domain_id": 3, "action_mode": "ee6d", "real_action_dim": 20,
                                                        "normalize": False, "stats": None, "control_hz": 30.0,
                                                        "qdur": 1.0, "standardize": "ee6d"}}}
    checkpoint.save_inference(workdir, 0, nnx.to_pure_dict(nnx.state(model, nnx.Param)), meta)
    del model
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    pol = policy.Policy.from_checkpoint(workdir)
    app = server.create_app(pol, warmup_steps=(args.steps,))
    t_load = time.perf_counter() - t

    rng = np.random.default_rng(0)
    s = args.image_size
    payloads = [client.act_payload([rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for _ in range(2)],
                                   "put the bowl on the plate", rng.normal(size=20), 3, args.steps)
                for _ in range(4)]
    totals, parts = [], []
    with server.BackgroundServer(app) as srv:
        c = client.Client(srv.host, srv.port)
        for i in range(args.warmup + args.requests):
            t0 = time.perf_counter()
            action, headers = c.post_act(payloads[i % len(payloads)])
            dt = 1e3 * (time.perf_counter() - t0)
            assert action.shape == (cfg.transformer.num_actions, cfg.transformer.dim_action)
            if i >= args.warmup:
                totals.append(dt)
                parts.append(_timings(headers["server-timing"]))
    tmp.cleanup()
    totals = np.asarray(totals)
    mean = {k: float(np.mean([q[k] for q in parts])) for k in ("decode", "preprocess", "sample", "total")}
    client_mean = float(totals.mean())
    res = {
        "p50_ms": round(float(np.percentile(totals, 50)), 2),
        "p95_ms": round(float(np.percentile(totals, 95)), 2),
        "mean_ms": round(client_mean, 2),
        "decode_ms": round(mean["decode"], 2),
        "preprocess_ms": round(mean["preprocess"], 2),
        "sample_ms": round(mean["sample"], 2),
        "http_other_ms": round(client_mean - mean["decode"] - mean["preprocess"] - mean["sample"], 2),
        "image_preprocess_share": round((mean["decode"] + mean["preprocess"]) / client_mean, 3),
        "sample_share": round(mean["sample"] / client_mean, 3),
        "variant": args.variant, "steps": args.steps, "requests": args.requests, "views": 2, "client_image": s,
        "model_image": cfg.image_size, "num_params": pol.metadata()["num_params"],
        "backend": jax.default_backend(), "devices": jax.device_count(), "cpu_count": os.cpu_count(),
        "build_s": round(t_build, 1), "load_compile_s": round(t_load, 1),
    }
    print(f"{args.variant} ({res['num_params'] / 1e6:.1f}M params, {cfg.image_size}px, {args.steps} steps) on "
          f"{res['backend']}: p50 {res['p50_ms']} ms, p95 {res['p95_ms']} ms over {args.requests} requests")
    print(f"  mean {client_mean:.1f} ms = decode {res['decode_ms']} + preprocess {res['preprocess_ms']} + sample "
          f"{res['sample_ms']} + http/other {res['http_other_ms']} ms; image preprocessing "
          f"{100 * res['image_preprocess_share']:.1f}%, sampling {100 * res['sample_share']:.1f}%")
    print(f"  model build+save {t_build:.1f}s, restore+compile {t_load:.1f}s")
    if args.json:
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
