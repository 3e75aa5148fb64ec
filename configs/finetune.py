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

import ml_collections

from xvla_jax import config_defaults


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """Arguments: `init`, `data`, `variant` (0.9b), `demo`, `new_domain` + `copy_from`, `init_from` + `retrieval`."""
    return config_defaults.finetune_config(arg)
