"""Action-server request latency on this machine: p50/p95 of `POST /act` and where the time goes.

    python benchmarks/serve_latency.py [--variant small] [--requests 50] [--steps 10] [--json]
    python benchmarks/serve_latency.py --variant tiny --sweep 1,2,4,8,16 [--window-ms 5] [--max-batch 16]

Builds a randomly initialized model of `--variant` (no download), saves it as an inference checkpoint, serves it
on a loopback port and sends LIBERO-style requests (two 256x256 uint8 views as json-numpy strings, 20-d proprio,
domain 3, steps 10) with the stdlib client. Per request the server's `Server-Timing` header splits the time into
decode (JSON + base64 + image arrays), preprocess (resize to the model's image size, tokenize, proprio) and sample
(the compiled sampler); the rest is HTTP and response encoding. With `--json` the last line is
`{"p50_ms": .., "p95_ms": .., ...}`.

`--sweep` runs a concurrency sweep instead: for each client count, that many client processes (each with its body
JSON-encoded once) send `--requests-per-client` requests back to back (a closed loop), against the server with one request at a time
under a lock ("lock") and with dynamic batching ("batch"); it prints throughput (requests/s), p50/p95 latency and
the mean batch size per row, and the ratios the batching targets refer to (at 8 clients vs 1 client). Each row
also splits the server's CPU time per request by thread (XLA's pool, the request workers, the event loop, the
batcher; from /proc on Linux), adds the clients' own, and prints what the machine's cores could serve at that
cost (`cpu_bound_rps`): on a CPU-only machine that, not the batching, caps the throughput.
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
        if dur:  # "batch;desc=n" carries no duration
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
    p.add_argument("--sweep", default=None, help="comma-separated client counts, e.g. 1,2,4,8,16")
    p.add_argument("--requests-per-client", type=int, default=20)
    p.add_argument("--window-ms", type=float, default=5.0, help="batching window (sweep)")
    p.add_argument("--max-batch", type=int, default=16, help="largest batch (sweep)")
    p.add_argument("--hold-ms", type=float, default=25.0, help="batching hold for arrived requests (sweep)")
    p.add_argument("--modes", default="lock,batch", help="sweep modes: lock (unbatched), batch")
    p.add_argument(
        "--transport",
        choices=("http", "inprocess"),
        default="http",
        help="sweep clients: processes over HTTP, or threads calling the server's policy path directly "
        "(no HTTP/JSON: what batching does for the sampler alone)",
    )
    args = p.parse_args(argv)

    import jax
    from flax import nnx

    from xvla_jax import checkpoint, domains, policy
    from xvla_jax.data import tokenizer
    from xvla_jax.models import config, xvla
    from xvla_jax.serving import client, server

    cfg = config.variant(args.variant)
    tmp = tempfile.TemporaryDirectory(prefix="xvla_serve_bench_")
    workdir = tmp.name
    t = time.perf_counter()
    model = xvla.create(cfg, seed=0)
    tokenizer.train_word_level(
        ["put the bowl on the plate", "open the top drawer"], os.path.join(workdir, "assets", "tokenizer")
    )
    meta = {
        "model": cfg.to_dict(),
        "data": None,
        "tokenizer": "assets/tokenizer",
        "versions": checkpoint.versions(),
        "source": "convert",
        # the released libero entry (id, control rate, horizon) plus its action layout, as a converted checkpoint has
        "domains": {
            "libero": {
                **domains.by_name("libero").meta(),
                "action_mode": "ee6d",
                "real_action_dim": 20,
                "normalize": False,
                "stats": None,
                "standardize": "ee6d",
            }
        },
    }
    checkpoint.save_inference(workdir, 0, nnx.to_pure_dict(nnx.state(model, nnx.Param)), meta)
    del model
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    pol = policy.Policy.from_checkpoint(workdir)
    rng = np.random.default_rng(0)
    s = args.image_size
    payloads = [
        client.act_payload(
            [rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for _ in range(2)],
            "put the bowl on the plate",
            rng.normal(size=20),
            3,
            args.steps,
        )
        for _ in range(4)
    ]
    if args.sweep:
        res = _sweep(args, pol, server)
        tmp.cleanup()
        if args.json:
            print(json.dumps(res))
        return res
    app = server.create_app(pol, warmup_steps=(args.steps,))
    t_load = time.perf_counter() - t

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
        "variant": args.variant,
        "steps": args.steps,
        "requests": args.requests,
        "views": 2,
        "client_image": s,
        "model_image": cfg.image_size,
        "num_params": pol.metadata()["num_params"],
        "backend": jax.default_backend(),
        "devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "build_s": round(t_build, 1),
        "load_compile_s": round(t_load, 1),
    }
    print(
        f"{args.variant} ({res['num_params'] / 1e6:.1f}M params, {cfg.image_size}px, {args.steps} steps) on "
        f"{res['backend']}: p50 {res['p50_ms']} ms, p95 {res['p95_ms']} ms over {args.requests} requests"
    )
    print(
        f"  mean {client_mean:.1f} ms = decode {res['decode_ms']} + preprocess {res['preprocess_ms']} + sample "
        f"{res['sample_ms']} + http/other {res['http_other_ms']} ms; image preprocessing "
        f"{100 * res['image_preprocess_share']:.1f}%, sampling {100 * res['sample_share']:.1f}%"
    )
    print(f"  model build+save {t_build:.1f}s, restore+compile {t_load:.1f}s")
    if args.json:
        print(json.dumps(res))
    return res


def _client_process(host, port, image_size, steps, seed, n_req, barrier, results) -> None:
    """One robot: its own process (its own GIL), its body JSON-encoded once, `n_req` requests back to back."""
    from xvla_jax.serving import client

    rng = np.random.default_rng(seed)
    s = image_size
    payload = client.act_payload(
        [rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for _ in range(2)],
        "put the bowl on the plate",
        rng.normal(size=20),
        3,
        steps,
    )
    body = json.dumps(payload).encode()
    c = client.Client(host, port)
    c.post_act_body(body)  # connection and server code paths warm
    barrier.wait()
    lat = []
    cpu0 = time.process_time()
    for _ in range(n_req):
        t0 = time.perf_counter()
        c.post_act_body(body)
        lat.append(1e3 * (time.perf_counter() - t0))
    results.put((lat, time.process_time() - cpu0))


def _closed_loop(srv, args, n: int) -> tuple[list[float], float, float]:
    """`n` client processes each sending `--requests-per-client` requests → (latencies in ms, wall seconds, the
    clients' CPU seconds)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # no fork of a process running JAX threads
    barrier, results = ctx.Barrier(n + 1), ctx.Queue()
    procs = [
        ctx.Process(
            target=_client_process,
            args=(srv.host, srv.port, args.image_size, args.steps, i, args.requests_per_client, barrier, results),
        )
        for i in range(n)
    ]
    for pr in procs:
        pr.start()
    barrier.wait(timeout=300)
    t0 = time.perf_counter()
    got = [results.get(timeout=600) for _ in procs]
    wall = time.perf_counter() - t0
    for pr in procs:
        pr.join()
    return [x for lat, _ in got for x in lat], wall, sum(cpu for _, cpu in got)


def _in_process_loop(pol, batcher, args, n: int) -> tuple[list[float], float]:
    """`n` threads each sending `--requests-per-client` observations straight to the batcher (or, unbatched, to
    `Policy.predict` under one lock) → (latencies in ms, wall seconds)."""
    import threading

    rng = np.random.default_rng(0)
    s = args.image_size
    obs = {
        "images": [rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for _ in range(2)],
        "instruction": "put the bowl on the plate",
        "proprio": rng.normal(size=20),
        "domain": 3,
    }
    lock, lat, start = threading.Lock(), [], threading.Barrier(n + 1)

    def one():
        if batcher is not None:
            return batcher.submit(obs, steps=args.steps).result()
        with lock:
            return pol.predict(obs, num_steps=args.steps)

    def run():
        one()
        start.wait()
        mine = []
        for _ in range(args.requests_per_client):
            t0 = time.perf_counter()
            one()
            mine.append(1e3 * (time.perf_counter() - t0))
        lat.extend(mine)  # list.extend is atomic under the GIL

    threads = [threading.Thread(target=run) for _ in range(n)]
    for th in threads:
        th.start()
    start.wait()
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    return lat, time.perf_counter() - t0


# Threads of this process by what they do (Python thread names, else the OS name): XLA's intra-op pool runs the
# sampler, AnyIO's workers parse and preprocess requests, the server thread runs the event loop (HTTP).
_THREAD_GROUPS = (
    ("xla_pool", "tf_"),
    ("request_workers", "AnyIO"),
    ("batcher", "xvla-batcher"),
    ("event_loop", "xvla-server"),
)


def _thread_cpu() -> dict[int, tuple[str, float]]:
    """{thread id: (group, CPU seconds)} of this process from /proc (empty where there is no /proc)."""
    import threading

    names = {t.native_id: t.name for t in threading.enumerate()}
    tick, out = os.sysconf("SC_CLK_TCK"), {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = names.get(int(tid), f.read().strip())
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended
            continue
        group = next((g for g, prefix in _THREAD_GROUPS if name.startswith(prefix)), "other")
        out[int(tid)] = (group, (int(fields[11]) + int(fields[12])) / tick)  # utime + stime
    return out


def _cpu_by_group(before: dict, after: dict, n_requests: int) -> dict[str, float]:
    """CPU ms per request of each thread group between two `_thread_cpu` snapshots."""
    by = {g: 0.0 for g, _ in _THREAD_GROUPS} | {"other": 0.0}
    for tid, (group, sec) in after.items():
        by[group] += sec - before.get(tid, (group, 0.0))[1]
    return {g: round(1e3 * v / n_requests, 2) for g, v in by.items()}


def _sweep(args, pol, server) -> dict:
    """Throughput and latency for each client count, unbatched and batched."""
    from xvla_jax.serving import batching

    counts = [int(c) for c in args.sweep.split(",")]
    rows = []
    for mode in args.modes.split(","):
        cfg = (
            batching.BatchConfig(window_ms=args.window_ms, max_batch=args.max_batch, hold_ms=args.hold_ms)
            if mode == "batch"
            else None
        )
        t = time.perf_counter()
        app = server.create_app(pol, warmup_steps=(args.steps,), batching=cfg)
        t_warm = time.perf_counter() - t
        with server.BackgroundServer(app) as srv:
            for n in counts:
                batches_before = len(app.state.batcher.batch_sizes) if app.state.batcher else 0
                cpu0 = time.process_time()  # this process: the server (and, in process, the client threads)
                threads0 = _thread_cpu()
                client_cpu = None
                if args.transport == "http":
                    lat, wall, client_cpu = _closed_loop(srv, args, n)
                else:
                    lat, wall = _in_process_loop(pol, app.state.batcher, args, n)
                cpu_ms = 1e3 * (time.process_time() - cpu0) / len(lat)
                by_thread = _cpu_by_group(threads0, _thread_cpu(), len(lat))
                sizes = app.state.batcher.batch_sizes[batches_before:] if app.state.batcher else [1]
                row = {
                    "mode": mode,
                    "clients": n,
                    "requests": len(lat),
                    "throughput_rps": round(len(lat) / wall, 2),
                    "p50_ms": round(float(np.percentile(lat, 50)), 1),
                    "p95_ms": round(float(np.percentile(lat, 95)), 1),
                    "mean_batch": round(float(np.mean(sizes)), 2),
                    "server_cpu_ms_per_request": round(cpu_ms, 2),
                    "server_cpu_ms_by_thread": by_thread,
                    "warmup_s": round(t_warm, 1),
                    "load_avg_1m": round(os.getloadavg()[0], 1),
                }
                if client_cpu is not None:
                    row["client_cpu_ms_per_request"] = round(1e3 * client_cpu / len(lat), 2)
                # What the machine's cores allow at this CPU cost per request, whatever the batching does
                per_request = cpu_ms + row.get("client_cpu_ms_per_request", 0.0)
                row["cpu_bound_rps"] = round(1e3 * (os.cpu_count() or 1) / per_request, 1)
                rows.append(row)
                print(
                    f"{mode:5s} clients {n:3d}: {row['throughput_rps']:7.1f} req/s  p50 {row['p50_ms']:7.1f} ms  "
                    f"p95 {row['p95_ms']:7.1f} ms  mean batch {row['mean_batch']:5.2f}  server CPU "
                    f"{cpu_ms:5.1f} ms/request  (load {row['load_avg_1m']})",
                    flush=True,
                )
                shown = ", ".join(f"{g} {v}" for g, v in by_thread.items() if v >= 0.05)
                client = f", clients {row['client_cpu_ms_per_request']}" if client_cpu is not None else ""
                print(
                    f"      CPU ms/request: {shown}{client}; {os.cpu_count()} cores allow "
                    f"{row['cpu_bound_rps']:.0f} req/s at that cost",
                    flush=True,
                )
        if app.state.batcher:
            app.state.batcher.close()
    ratios = {}
    for mode in {r["mode"] for r in rows}:
        by_n = {r["clients"]: r for r in rows if r["mode"] == mode}
        if 1 in by_n and 8 in by_n:
            ratios[mode] = {
                "throughput_8_over_1": round(by_n[8]["throughput_rps"] / by_n[1]["throughput_rps"], 2),
                "p95_8_over_1": round(by_n[8]["p95_ms"] / by_n[1]["p95_ms"], 2),
                # the most the 8-client row's CPU cost per request lets the cores serve, over one client's rate
                "cpu_bound_8_over_1": round(by_n[8]["cpu_bound_rps"] / by_n[1]["throughput_rps"], 2),
            }
            print(
                f"{mode}: at 8 clients throughput x{ratios[mode]['throughput_8_over_1']} and p95 "
                f"x{ratios[mode]['p95_8_over_1']} of one client's; its CPU cost per request caps it at "
                f"x{ratios[mode]['cpu_bound_8_over_1']}"
            )
    import jax

    return {
        "rows": rows,
        "ratios": ratios,
        "transport": args.transport,
        "variant": args.variant,
        "steps": args.steps,
        "window_ms": args.window_ms,
        "max_batch": args.max_batch,
        "hold_ms": args.hold_ms,
        "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "load_avg": os.getloadavg(),
    }


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
