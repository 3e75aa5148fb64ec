"""Action server entry point: `python -m xvla_jax.serve --checkpoint DIR [--host 127.0.0.1] [--port 8010]`.

Serves `POST /act` (the original X-VLA protocol), `GET /health`, `GET /metadata`; see `serving/server.py`.
`--info-file PATH` writes `{"host", "port"}` once the model is compiled and the port accepts connections, like the
original `deploy.py`'s `info.json` that the LIBERO/Calvin clients wait for with `--connection_info`; `--port 0`
picks a free port and the file names it; a previous run's file is removed at start-up. A port already taken fails at
start-up, before the model is loaded.

Requests are batched dynamically by default (`serving/batching.py`): concurrent requests arriving within
`--batch-window-ms` of each other, up to `--max-batch`, share one call of the compiled sampler (batch sizes 1, 2,
4, .. up to `--max-batch` are compiled at start-up). `--max-batch 1` serves one request at a time under a lock.

Without `--step`, a damaged newer checkpoint is skipped with a warning (the newest step that restores is served);
a damaged `--step` is an error naming the intact steps. Start-up errors: one line, exit code 2 (`--debug` or
XVLA_DEBUG=1 for the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from xvla_jax import allocator, user_errors
from xvla_jax import policy as _policy
from xvla_jax.serving import batching as _batching
from xvla_jax.serving import server as _server


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m xvla_jax.serve", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="workdir (with checkpoints/), or checkpoints/<step>")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; 0.0.0.0 exposes it)")
    p.add_argument("--port", type=int, default=8010, help="TCP port (0: a free one, named in --info-file)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default=None, help="compute dtype (default: as trained)")
    p.add_argument("--tokenizer", default=None, help="tokenizer path overriding the checkpoint's")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling noise stream")
    p.add_argument(
        "--noise-scale", type=float, default=1.0, help="sampler noise multiplier (1 = the reference, 0 = deterministic)"
    )
    p.add_argument("--warmup-steps", type=int, nargs="*", default=[10], help="step counts compiled at start-up")
    p.add_argument("--max-steps", type=int, default=100, help="largest accepted `steps`")
    p.add_argument(
        "--encoded-bgr",
        action="store_true",
        help="feed encoded-byte images as BGR, as the original server's cv2.imdecode did",
    )
    p.add_argument(
        "--max-batch",
        type=int,
        default=16,
        help="largest batch of concurrent requests sampled in one call (default 16; 1: one request at a time)",
    )
    p.add_argument(
        "--batch-window-ms",
        type=float,
        default=5.0,
        help="after a batch's first request, wait this long for more (only under concurrent traffic)",
    )
    p.add_argument(
        "--batch-hold-ms",
        type=float,
        default=None,
        help="keep a batch open up to this long for requests already arriving (default max(25, window))",
    )
    p.add_argument("--info-file", default=None, help="write {host, port} JSON here once ready")
    p.add_argument("--log-level", default="info")
    p.add_argument("--debug", action="store_true", help="full tracebacks for checkpoint errors (XVLA_DEBUG=1)")
    args = p.parse_args(argv)
    if args.max_batch < 1:
        p.error(f"--max-batch {args.max_batch}: must be >= 1 (1 serves one request at a time)")
    if args.batch_window_ms < 0:
        p.error(f"--batch-window-ms {args.batch_window_ms}: must be >= 0")
    if args.batch_hold_ms is not None and args.batch_hold_ms < args.batch_window_ms:
        p.error(f"--batch-hold-ms {args.batch_hold_ms} must be >= --batch-window-ms {args.batch_window_ms}")
    return args


def batch_config(args: argparse.Namespace) -> _batching.BatchConfig | None:
    """The server's batching from the flags: None (one request at a time under a lock) for `--max-batch 1`."""
    if args.max_batch == 1:
        return None
    hold = args.batch_hold_ms if args.batch_hold_ms is not None else max(25.0, args.batch_window_ms)
    return _batching.BatchConfig(window_ms=args.batch_window_ms, max_batch=args.max_batch, hold_ms=hold)


def describe_batching(cfg: _batching.BatchConfig | None) -> str:
    """The start-up line saying how concurrent requests are served."""
    if cfg is None:
        return "serving one request at a time (--max-batch 1: concurrent requests queue behind a lock)"
    return (
        f"dynamic batching on: up to {cfg.max_batch} concurrent requests per sampler call, window "
        f"{cfg.window_ms:g} ms, hold {cfg.hold_ms:g} ms, compiled batch sizes {list(cfg.buckets)} "
        f"(--max-batch 1 turns it off)"
    )


def load_policy(path: str, step: int | None = None, **kwargs) -> _policy.Policy:
    """`Policy.from_checkpoint` of `step`, or of the newest step that restores (damaged newer ones skipped)."""
    return _policy.Policy.from_checkpoint(path, step, **kwargs)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return user_errors.run(lambda: _run(args), prog="xvla_jax.serve", debug=args.debug)


def _run(args: argparse.Namespace) -> int:
    sock = _server.bind_socket(args.host, args.port)  # a taken port fails now, not after the compiles
    if args.info_file and os.path.exists(args.info_file):
        os.remove(args.info_file)  # a previous run's file would send clients to its port while this one compiles
    try:
        pol = load_policy(
            args.checkpoint,
            args.step,
            dtype=args.dtype,
            tokenizer=args.tokenizer,
            seed=args.seed,
            noise_scale=args.noise_scale,
        )
        limits = _server.Limits(max_steps=args.max_steps)
        batching = batch_config(args)
        print(f"xvla_jax.serve: {describe_batching(batching)}", file=sys.stderr, flush=True)
        app = _server.create_app(
            pol, limits=limits, encoded_bgr=args.encoded_bgr, warmup_steps=tuple(args.warmup_steps), batching=batching
        )
    except BaseException:
        sock.close()
        raise

    def write_info(host: str, port: int) -> None:
        print(f"xvla_jax.serve: listening on http://{_server.netloc(args.host, port)}", file=sys.stderr, flush=True)
        if args.info_file:  # written once connections are accepted, with the port bound (--port 0 picks one)
            os.makedirs(os.path.dirname(os.path.abspath(args.info_file)), exist_ok=True)
            tmp = f"{args.info_file}.tmp"
            with open(tmp, "w") as f:
                json.dump({"host": args.host, "port": port}, f)
            os.replace(tmp, args.info_file)  # a client polling for the file never reads half of it

    try:
        _server.serve(app, sock, log_level=args.log_level.lower(), on_listening=write_info)
    finally:
        if app.state.batcher is not None:
            app.state.batcher.close()
    return 0


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    sys.exit(main())
