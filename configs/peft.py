"""LoRA fine-tuning (X-VLA's PEFT recipe, paper §4): rank 8, alpha 16 on every linear kernel of the VLM and the transformer;
soft prompts and action encoder/decoder trained in full; the same optimizer groups and freeze schedule as
`finetune.py` (LoRA factors inside the VLM are in the `vlm` group, those in the transformer in `core`).

    python -m xvla_jax.train --config configs/peft.py:init=/ckpt/xvla-pt,data=/data/my_robot/data_config.json \\
        --workdir /runs/lora [--config.lora.adapters_only=True]

`adapters_only=True` makes `params` checkpoints hold only the adapters + fully-trained modules (small);
`checkpoint.restore_params` then merges them into the base recorded in `meta.lora.base`. Otherwise `params`
holds the merged weights, ready for eval and serving.
"""

from __future__ import annotations

import ml_collections

from xvla_jax import config_defaults


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = config_defaults.finetune_config(arg)
    c.unlock()
    c.lora.enabled = True
    c.lora.rank = 8
    c.lora.alpha = 16.0
    c.num_steps = c.num_steps if "demo" in (arg or "") else 40_000  # paper: PEFT 40K steps at batch 128
    c.lock()
    return c
