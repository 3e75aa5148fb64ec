"""Action server entry point: `python -m xvla_jax.serve --checkpoint DIR [--host 127.0.0.1] [--port 8010]`.

Serves `POST /act` (the original X-VLA protocol), `GET /health`, `GET /metadata`; see `serving/server.py`.
`--info-file PATH` writes `{"host", "port"}` once the model is compiled, like the original `deploy.py`'s
`info.json` that the LIBERO/Calvin clients wait for with `--connection_info`.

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


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m xvla_jax.serve", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="workdir (with checkpoints/), or checkpoints/<step>")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; 0.0.0.0 exposes it)")
    p.add_argument("--port", type=int, default=8010)
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default=None, help="compute dtype (default: as trained)")
    p.add_argument("--tokenizer", default=None, help="tokenizer path overriding the checkpoint's")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling noise stream")
    p.add_argument("--warmup-steps", type=int, nargs="*", default=[10], help="step counts compiled at start-up")
    p.add_argument("--max-steps", type=int, default=100, help="largest accepted `steps`")
    p.add_argument(
        "--encoded-bgr",
        action="store_true",
        help="feed encoded-byte images as BGR, as the original server's cv2.imdecode did",
    )
    p.add_argument("--info-file", default=None, help="write {host, port} JSON here once ready")
    p.add_argument("--log-level", default="info")
    p.add_argument("--debug", action="store_true", help="full tracebacks for checkpoint errors (XVLA_DEBUG=1)")
    return p.parse_args(argv)


def load_policy(path: str, step: int | None = None, **kwargs):
    """`Policy.from_checkpoint` of `step`, or of the newest step that restores (damaged newer ones skipped)."""
    from xvla_jax import checkpoint as _checkpoint
    from xvla_jax import policy as _policy

    workdir, step = _policy.resolve_workdir(path, step)
    with _checkpoint.Manager(workdir, read_only=True) as m:
        steps = sorted(m.all_steps(), reverse=True)
        if step is not None or not steps:  # nothing to fall back over: the policy's own errors
            try:
                return _policy.Policy.from_checkpoint(workdir, step, **kwargs)
            except _checkpoint.CheckpointDamagedError as e:
                raise _checkpoint.damaged_step_error(m, e) from e
        return _checkpoint.newest_restorable(
            m, steps, lambda s: _policy.Policy.from_checkpoint(workdir, s, **kwargs), explicit=False
        )


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from xvla_jax import user_errors

    return user_errors.run(lambda: _run(args), prog="xvla_jax.serve", debug=args.debug)


def _run(args: argparse.Namespace) -> int:
    from xvla_jax.serving import server as _server

    pol = load_policy(args.checkpoint, args.step, dtype=args.dtype, tokenizer=args.tokenizer, seed=args.seed)
    limits = _server.Limits(max_steps=args.max_steps)
    app = _server.create_app(pol, limits=limits, encoded_bgr=args.encoded_bgr, warmup_steps=tuple(args.warmup_steps))
    if args.info_file:
        os.makedirs(os.path.dirname(os.path.abspath(args.info_file)), exist_ok=True)
        with open(args.info_file, "w") as f:
            json.dump({"host": args.host, "port": args.port}, f)
    _server.serve(app, args.host, args.port, log_level=args.log_level.lower())
    return 0


if __name__ == "__main__":
    sys.exit(main())
