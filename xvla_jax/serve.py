"""Action server entry point: `python -m xvla_jax.serve --checkpoint DIR [--host 127.0.0.1] [--port 8010]`.

Serves `POST /act` (the original X-VLA protocol), `GET /health`, `GET /metadata`; see `serving/server.py`.
`--info-file PATH` writes `{"host", "port"}` once the model is compiled, like the original `deploy.py`'s
`info.json` that the LIBERO/Calvin clients wait for with `--connection_info`.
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
    p.add_argument("--encoded-bgr", action="store_true",
                   help="feed encoded-byte images as BGR, as the original server's cv2.imdecode did")
    p.add_argument("--info-file", default=None, help="write {host, port} JSON here once ready")
    p.add_argument("--log-level", default="info")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from xvla_jax import policy as _policy
    from xvla_jax.serving import server as _server

    pol = _policy.Policy.from_checkpoint(args.checkpoint, args.step, dtype=args.dtype, tokenizer=args.tokenizer,
                                         seed=args.seed)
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
