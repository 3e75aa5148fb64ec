"""Two-step adaptation from a pretrained checkpoint (X-VLA train.py; paper App. I).

    python -m xvla_jax.train --config configs/finetune.py:init=/ckpt/xvla-pt,data=/data/my_robot/data_config.json \\
        --workdir /runs/ft --config.batch_size=128

Phase 1 (`freeze_steps`, default 1000): only the soft prompts and the action encoder/decoder learn (the VLM and
the transformer core at LR 0, as the reference does it: their Adam moments still accumulate); then a linear
warm-up (`warmup_steps`) back to the base LR for joint training, optionally cosine-decayed. The new domain's
prompt rows and per-domain tables can start fresh (`init.fresh_domains`) or from another domain's rows
(`init.copy_domains={"<new id>": <source id>}`), or from the domain that prompt retrieval ranked first:

    python -m xvla_jax.prompts retrieve --workdir /ckpt/pt --data /data/new/data_config.json   # domain "new"
    python -m xvla_jax.train --config configs/finetune.py:init_from=retrieved,retrieval=/ckpt/pt/retrieval-new.json,\\
        data=/data/new/data_config.json --workdir /runs/ft

`data` is a `data_config.json` (a `DataConfig` dict, e.g. the one `python -m xvla_jax.data.synthetic` writes);
variant `demo` fine-tunes the demo run on the synthetic data.
"""

from __future__ import annotations

import json
import os

import ml_collections

from configs import common

RETRIEVAL_KEYS = ("init_workdir", "init_step", "new_domain", "ranking", "best", "copy_domains")


def read_retrieval(path: str) -> dict:
    """The JSON `python -m xvla_jax.prompts retrieve` writes (the fine-tuning initialisation), checked."""
    if not path:
        raise ValueError(
            "init_from=retrieved needs retrieval=PATH (the JSON `python -m xvla_jax.prompts retrieve` wrote)"
        )
    with open(path) as f:
        r = json.load(f)
    missing = [k for k in RETRIEVAL_KEYS if k not in r]
    if missing:
        raise ValueError(f"retrieval={path!r} lacks {missing}; not a `python -m xvla_jax.prompts retrieve` result")
    return r


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    arg = common.parse_arg(
        arg, init="", data="", variant="0.9b", demo=False, copy_from=-1, new_domain=-1, init_from="", retrieval=""
    )
    c = common.base_config()
    if arg.demo:
        from configs import demo

        d = demo.get_config()
        c.model = d.model.to_dict()
        c.synthetic = d.synthetic.to_dict()
        c.eval = d.eval.to_dict()
        c.data.color_jitter = d.data.color_jitter
        c.batch_size, c.num_steps = 16, 300
        c.optimizer.lr = 1e-3
        c.optimizer.freeze_steps, c.optimizer.warmup_steps = 100, 50
        c.init.workdir = arg.init or "workdir/demo"  # the README quick-start run
    else:
        c.model = common.model_dict(arg.variant, dtype="bfloat16", transformer={"remat": True})
        c.batch_size = 128
        c.num_steps = 60_000
        c.optimizer.lr = 1e-4
        c.optimizer.freeze_steps = 1000
        c.optimizer.warmup_steps = 1000
        c.init.workdir = arg.init
    c.optimizer.learning_coef = 0.1
    c.optimizer.use_cosine_decay = True
    c.optimizer.min_lr_ratio = 0.1
    if arg.data:
        with open(arg.data) as f:
            d = json.load(f)
        c.data.domains = d["domains"]
        c.data.tokenizer_path = d["tokenizer_path"]
    if arg.new_domain >= 0:
        if arg.copy_from >= 0:
            c.init.copy_domains = {str(arg.new_domain): arg.copy_from}
        else:
            c.init.fresh_domains = [arg.new_domain]
    if arg.init_from == "retrieved":
        r = read_retrieval(arg.retrieval)
        if arg.init and os.path.abspath(arg.init) != r["init_workdir"]:
            raise ValueError(f"init={arg.init!r} but the retrieval {arg.retrieval!r} ranked {r['init_workdir']!r}")
        c.init.workdir, c.init.step = r["init_workdir"], int(r["init_step"])
        c.init.copy_domains = {str(k): int(v) for k, v in r["copy_domains"].items()}
        c.init.fresh_domains = []
    elif arg.init_from not in ("", "fresh"):
        raise ValueError(f"init_from={arg.init_from!r}; expected 'retrieved' (with retrieval=PATH) or 'fresh'")
    c.checkpoint.every = 100 if arg.demo else 5000
    c.eval.every = 100 if arg.demo else 5000
    if not arg.demo:
        c.eval.batch_size, c.eval.num_batches = 128, 8
    c.lock()
    return c
