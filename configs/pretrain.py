"""The paper's pretraining recipe (paper §4 and App. I; X-VLA train.py) on a user's RLDS mixture.

    python -m xvla_jax.train --config configs/pretrain.py:data_dir=/data/rlds --workdir gs://bucket/xvla_pt \\
        --config.mesh='[("data", 8), ("fsdp", -1), ("tensor", 1)]'

0.9B policy (Florence-2-large encoder + 24-layer transformer), global batch 1024, 200K steps, AdamW
β=(0.9, 0.95), lr 1e-4, VLM and prompts at ×0.1, no freeze phase (presumably; not stated in the public code),
bf16 compute with fp32 params. The mixture is the paper's pretraining mixture (App. I; `MIXTURES
["xvla_pretrain"]`) over the domains below, which expect those datasets converted to RLDS/ArrayRecord under
`data_dir/<name>`; replace `domains` with your own mixture (ids: the released domain table, `xvla_jax.domains`). Variant `fsdp=N`
shards parameters over N devices per data-parallel replica.
"""

from __future__ import annotations

import ml_collections

from xvla_jax import config_defaults, domains

# Camera keys we expect in each converted pretraining dataset besides the main "image"; ids, control rates,
# horizons and mixture weights come from the released domain table (`xvla_jax.domains`).
AUX_CAMERAS = {
    "agibot": ("wrist_left", "wrist_right"),
    "droid_left": ("wrist",),
    "droid_right": ("wrist",),
    "robomind_franka": (),
    "robomind_ur": (),
    "robomind_agilex": ("wrist_left", "wrist_right"),
    "robomind_franka_dual": ("wrist_left", "wrist_right"),
}


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    arg = config_defaults.parse_arg(
        arg, data_dir="/data/rlds", tokenizer="/data/tokenizer/bart-large", fsdp=8, variant="0.9b"
    )
    c = config_defaults.base_config()
    # remat (transformer, BART and DaViT): AOT plan at 8 samples/device, fsdp 4: 98 GB → 14 GB of temporaries.
    c.model = config_defaults.model_dict(arg.variant, dtype="bfloat16", transformer=dict(remat=True))
    c.batch_size = 1024
    c.num_steps = 200_000
    c.optimizer.lr = 1e-4
    c.optimizer.learning_coef = 0.1
    c.optimizer.weight_decay = 0.0  # code default; the paper reports 0.01
    c.optimizer.freeze_steps = 0
    c.mesh = [("data", -1), ("fsdp", arg.fsdp), ("tensor", 1)]
    c.data.domains = [
        dict(
            name=d.dataset_name,
            tfds_name=d.dataset_name,
            data_dir=arg.data_dir,
            domain_id=d.domain_id,
            control_hz=float(d.control_hz),
            qdur=d.qdur,
            main_camera="image",
            aux_cameras=list(AUX_CAMERAS[d.dataset_name]),
            standardize="ee6d",
        )
        for d in domains.PRETRAINING
    ]
    c.data.mixture = "xvla_pretrain"
    c.data.tokenizer_path = arg.tokenizer
    c.data.num_workers = 8
    c.data.read_threads = 4
    c.data.shuffle_window = 4096
    c.log_every = 100
    c.checkpoint.every = 5000
    c.checkpoint.keep = 3
    c.checkpoint.keep_period = 50_000  # the reference saves every 50K steps
    c.eval.every = 5000
    c.eval.batch_size = 256
    c.eval.num_batches = 8
    c.lock()
    return c
