"""What experiment config files build on: variant parsing, every trainer key with its default, shared recipes.

A config file is any `.py` with `get_config(arg) -> ml_collections.ConfigDict` (the ones in `configs/` or a
user's own, anywhere on disk); it imports only from `xvla_jax`, so it loads wherever it lives. `train.py`
locks it, applies `--config.a.b=value` overrides (unknown keys are rejected by ml_collections) and validates
values when it builds the typed configs (`XVLAConfig`, `DataConfig`, `OptimizerConfig`).

    from xvla_jax import config_defaults

    def get_config(arg=None):
        arg = config_defaults.parse_arg(arg, steps=600, variant="tiny")
        c = config_defaults.base_config()
        c.model = config_defaults.model_dict(arg.variant)
        c.num_steps = arg.steps
        c.lock()
        return c
"""

from __future__ import annotations

import json
import os

import ml_collections

from xvla_jax import sharding as _sharding
from xvla_jax.models import config as _model_config


def parse_arg(arg: str | None, *, lazy: bool = False, **spec) -> ml_collections.ConfigDict:
    """`"variant=tiny,runlocal"` → ConfigDict typed by the defaults in `spec` (as big_vision's config arguments).

    A bare name sets a bool default to True; `lazy=True` keeps unknown keys as strings.
    """
    out = ml_collections.ConfigDict(dict(spec))
    if not arg:
        return out
    for part in filter(None, (p.strip() for p in arg.split(","))):
        key, sep, value = part.partition("=")
        if key not in spec:
            if not lazy:
                raise ValueError(f"config argument {key!r} is unknown; known: {sorted(spec)}")
            out[key] = value
            continue
        default = spec[key]
        if isinstance(default, bool):
            out[key] = True if not sep else value.lower() in ("1", "true", "yes")
        elif isinstance(default, int):
            out[key] = int(value)
        elif isinstance(default, float):
            out[key] = float(value)
        else:
            out[key] = value
    return out


def model_dict(variant: str, **overrides) -> dict:
    """Plain dict of all `XVLAConfig` fields of a named size (overridable key by key from the CLI)."""
    return _model_config.variant(variant, **overrides).to_dict()


def base_config() -> ml_collections.ConfigDict:
    """Every key the trainer reads, with its default; config files change what differs."""
    c = ml_collections.ConfigDict()
    c.model = model_dict("tiny")  # all XVLAConfig fields (models/config.py)
    c.seed = 0  # params init, dropout/flow noise (fold_in per step), data order
    c.batch_size = 8  # global batch; each process feeds batch_size / process_count
    c.num_steps = 100  # total optimizer steps (resume continues to this)
    # Wall-clock budget (training/budget.py): stop cleanly (final checkpoint) when spent; a cosine schedule over
    # num_steps is fit to it from the measured steps/s. 0 = none. Counted per invocation (a resume starts anew).
    c.max_minutes = 0.0

    # Optimizer recipe (X-VLA train.py; training/optimizer.py, training/schedule.py).
    c.optimizer = dict(
        lr=1e-4,  # base LR of core + action heads
        learning_coef=0.1,  # vlm and soft prompts train at lr * learning_coef
        weight_decay=0.0,  # reference code default 0.0; the paper reports 0.01
        b1=0.9,
        b2=0.95,
        eps=1e-8,
        clip_norm=1.0,  # global-norm clip over all params (0 disables)
        freeze_steps=0,  # two-step adaptation phase 1: vlm + core at LR 0
        warmup_steps=0,  # linear warm-up after the freeze
        use_cosine_decay=False,  # cosine to min_lr_ratio * base at total_steps
        min_lr_ratio=0.1,
        total_steps=0,  # schedule length; 0 = num_steps
    )

    # Mesh and sharding (sharding.py). Axis sizes multiply to the device count; one -1 fills.
    c.mesh = [("data", -1), ("fsdp", 1), ("tensor", 1)]
    c.mesh_devices = 0  # use only the first N devices of each process (0 = all; debugging, tests)
    c.sharding_rules = [list(r) for r in _sharding.DEFAULT_RULES]  # params + batch: logical → mesh axes
    c.activation_rules = [list(r) for r in _sharding.DEFAULT_ACTIVATION_RULES]  # activation hints
    c.sharding_min_bytes = _sharding.DEFAULT_MIN_BYTES  # smaller params are replicated
    c.sharding_replicate = list(_sharding.DEFAULT_REPLICATE)  # path regexes of params always replicated

    # Data: DataConfig fields (data/config.py) except image_size/text_len/num_views/num_domains (from the model).
    c.data = ml_collections.ConfigDict()
    c.data.domains = []  # list of DomainSpec dicts
    # The same from the command line (replaces `domains` and the synthetic set): a JSON list of DomainSpec dicts or
    # {"domains": [...], "tokenizer_path": ...}, inline or a path to a .json file (README "Your own dataset").
    c.data.domains_json = ""
    c.data.tokenizer_path = ""
    c.data.frames_per_episode = 8
    c.data.frames_by_length = False  # K per episode read scales with its length (every frame equally likely)
    c.data.shuffle_window = 512
    c.data.balance_by_transitions = False
    c.data.mixture = ""  # name in data.config.MIXTURES ("" = per-domain weights)
    c.data.num_workers = 0
    # Data shards: the global batch is num_shards shard batches; each process reads num_shards / process_count
    # of them, so the stream (and resume) does not depend on the process count. 0 = the resumed checkpoint's
    # value, else the process count.
    c.data.num_shards = 0
    c.data.read_threads = 1
    c.data.color_jitter = True
    c.data.random_shift = 0  # pixels of DrQ random shift per view in training (0 = off)
    c.data.prefetch = 2  # batches prepared ahead in a thread (num_workers == 0)
    # If set, the synthetic dataset is generated there when missing and provides domains + tokenizer
    # (a relative dir is inside the workdir).
    c.synthetic = dict(dir="", episodes=48, image_size=64)
    c.fake_data = False  # random batches from the model's inputs_spec instead of data (tests, benchmarks)
    # Skipped data in aggregate (data/skips.py): totals per dataset and reason at start-up and at each save.
    c.skips = dict(
        scan_episodes=64,  # start-up pass over the first N training episodes of each dataset (-1 = all, 0 = off)
        max_share=0.5,  # warn loudly when a dataset loses more than this share of its episodes or frames
    )

    # Initialise from a checkpoint (two-step adaptation / LoRA base). Ignored when the workdir has a checkpoint.
    c.init = dict(
        workdir="",  # checkpoint workdir (train run or converted weights); "" = fresh init
        step=-1,  # -1 = latest
        fresh_domains=[],  # domain ids whose prompt rows + tables come from the fresh init
        copy_domains={},  # {"<new id>": <source id>}: initialise a new domain's rows from another domain's
    )
    c.lora = dict(
        enabled=False,  # LoRA on all linear kernels of encoder + transformer (lora.py)
        rank=8,
        alpha=16.0,
        adapters_only=False,  # `params` checkpoints hold adapters + fully-trained modules, not merged weights
    )

    # EMA of the weights (training/ema.py): the checkpoint's `params` (eval, serving, fine-tuning) are the EMA.
    c.ema = dict(decay=0.0)  # 0 = off; e.g. 0.999
    c.compile_cache = "auto"  # persistent XLA cache: auto (user cache dir) | workdir | off | a directory
    c.log_every = 10  # host sync, NaN/Inf check, TensorBoard, progress-bar update
    c.progress_bar = True
    c.tensorboard = True
    c.checkpoint = dict(
        every=500,  # async save every N steps (and always at the end / on SIGTERM); 0 = only at the end
        keep=3,  # keep the last k
        keep_period=0,  # and every M-th step (0 = none)
        async_save=True,
    )
    c.eval = dict(
        every=0,  # validation every N steps (0 = only at the end when num_batches > 0)
        batch_size=8,
        num_batches=4,  # per evaluation (0 disables)
        num_steps=10,  # sampler steps
        frames_per_episode=4,
    )
    return c


# -- the demo's model and data settings (configs/demo.py; `configs/finetune.py:demo` continues that run) --


def demo_model(variant: str = "tiny", **overrides) -> dict:
    """The demo's model: 3 views of 32 px, 16 text tokens, 4 domain rows, no dropout; `overrides` are
    further `XVLAConfig` fields."""
    fields = dict(
        num_views=3,
        image_size=32,
        text_len=16,
        action_mode="ee6d",
        transformer=dict(dropout=0.0, num_domains=4, len_soft_prompts=4),
    )
    return model_dict(variant, **(fields | overrides))


def demo_synthetic() -> dict:
    """The demo's generated dataset: 36 episodes per embodiment, 32 px, in `<workdir>/synthetic`."""
    return dict(dir="synthetic", episodes=36, image_size=32)


def demo_eval() -> dict:
    """The demo's validation: 3 batches of 16 sampled chunks every 150 steps."""
    return dict(every=150, batch_size=16, num_batches=3, num_steps=10, frames_per_episode=4)


# -- two-step adaptation (configs/finetune.py, and configs/peft.py on top of it) --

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


def finetune_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """X-VLA's two-step adaptation from a pretrained checkpoint; `configs/finetune.py` documents the arguments."""
    arg = parse_arg(
        arg, init="", data="", variant="0.9b", demo=False, copy_from=-1, new_domain=-1, init_from="", retrieval=""
    )
    c = base_config()
    if arg.demo:
        c.model = demo_model()
        c.synthetic = demo_synthetic()
        c.eval = demo_eval()
        c.data.color_jitter = False
        c.batch_size, c.num_steps = 16, 300
        c.optimizer.lr = 1e-3
        c.optimizer.freeze_steps, c.optimizer.warmup_steps = 100, 50
        c.init.workdir = arg.init or "workdir/demo"  # the README quick-start run
    else:
        c.model = model_dict(arg.variant, dtype="bfloat16", transformer={"remat": True})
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
