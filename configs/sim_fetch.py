"""The closed-loop recipe: one multi-task X-VLA policy on scripted Fetch demos, scored in the simulator.

    python -m xvla_jax.sim.demos --tasks reach,push,pick_and_place --episodes 50 --size 128 \
        --views image,image_side --out /data/fetch
    python -m xvla_jax.train --config configs/sim_fetch.py:data=/data/fetch --workdir /runs/fetch
    python -m xvla_jax.sim.eval --workdir /runs/fetch --episodes 50 --size 128 --exec 2 --json

`data` is the demos' output directory (its `data_config.json` holds the domain: 4-d delta commands, proprio =
hand xyz + gripper = `state[0:4]`, normalized, and the cameras). The model takes one view per recorded camera:
demos written with `--views image,image_side` train a two-view policy whose second camera is an aux view. No
tokenizer is named, so the trainer builds a word-level one from the instructions. Arguments
(`configs/sim_fetch.py:data=DIR,steps=3000,chunk=8`): `steps`, `chunk` (actions predicted =
`model.transformer.num_actions`), `image` (model input size), `hidden`/`depth` (action transformer), `lr`,
`batch`, `jitter` (color jitter), `shift` (random-shift pixels, DrQ; 0 = off), `encoder`: `conv` (default:
`conv_text`, a conv stem per view with `convs` channels / `strides` / `kernels` (default 3x3), `keypoints` spatial-softmax keypoint tokens
and `grid`² pooled feature-map tokens (default 0: none); `kp_action` (default on): every view's keypoint (x, y)
also go to the action tokens beside the proprio; `act` the stem's activation, relu (default) | gelu; `tdepth`
the joint image+text blocks, default 0 = none) or `patch` (the patch ViT, `patch` / `width`; it does not
localize when trained from scratch here). `minutes` (default 15): a wall-clock budget (`config.max_minutes`,
set-up and compile included; the cosine schedule is fit to the measured steps/s; `steps` stays the upper bound;
`minutes=0` trains `steps`). `draws`: flow-matching draws per encoded sample (`model.flow_draws`). `tshift`
(default 5): flow times shifted toward noise (`model.flow_time_shift`; 1 = the reference's uniform times).
`bylen`: frames per episode read in proportion to its length (`data.frames_by_length`), so the short Reach
episodes stop filling a third of every batch (no gain measured, docs/closed_loop.md row (32)). EMA: `--config.ema.decay=0.995`.
"""

from __future__ import annotations

import json
import os

import ml_collections

from xvla_jax import config_defaults


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split("-"))


def _encoder(arg) -> dict:
    if arg.encoder == "patch":  # the patch ViT (ignores image content when trained from scratch here)
        return {
            "kind": "patch_text",
            "width": arg.width,
            "patch_size": arg.patch,
            "vision_depth": 2,
            "vision_heads": 4,
            "output_dim": arg.hidden,
            "text_depth": 1,
            "text_heads": 2,
            "vocab_size": 256,
        }
    if arg.encoder == "conv":  # conv stem + spatial-softmax keypoint tokens + pooled map tokens (localizes)
        return {
            "kind": "conv_text",
            "channels": _ints(arg.convs),
            "strides": _ints(arg.strides),
            "kernels": _ints(arg.kernels) if arg.kernels else (),
            "keypoints": arg.keypoints,
            "map_grid": arg.grid,
            "keypoints_to_action": bool(arg.kp_action and arg.keypoints),  # keypoints=0: nothing to feed
            "activation": arg.act,
            "output_dim": arg.hidden,
            "text_depth": arg.tdepth,
            "text_heads": 2,
            "vocab_size": 256,
        }
    raise ValueError(f"configs/sim_fetch.py: encoder={arg.encoder!r}; expected 'conv' or 'patch'")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    # Sized by measured throughput on 2 shared CPU cores: 128 px through a 16-32-64 conv stem per view (a 16x16
    # map) and a 64-wide, 2-block transformer, at batch 32; a 128-wide transformer halved the steps per minute.
    arg = config_defaults.parse_arg(
        arg,
        data="",
        steps=100000,  # an upper bound: `minutes` ends the run
        chunk=8,
        image=128,  # the block is 5 px wide (2-3 at 64 px): docs/closed_loop.md rows (38)-(46)
        hidden=64,
        depth=2,
        heads=2,
        patch=16,
        width=64,
        lr=2e-3,
        batch=32,  # at 128 px steps limit, not samples: 64 made half the steps and lost; 16 collapsed
        jitter=False,
        warmup=100,
        encoder="conv",
        convs="16-32-64",  # vs 32-32-64: a 30 % faster step with two views (192 vs 276 ms, same process)
        strides="2-2-2",
        kernels="",  # per conv ("": all 3x3); 4-3-3 with strides 4-2-2 (patchify, 128 px) lost 13 points
        keypoints=16,
        grid=0,  # no pooled map tokens (4: 16 per view, 9 % slower): the keypoints carry the geometry
        shift=4,
        kp_action=True,
        minutes=15.0,  # the wall-clock budget (0 = train `steps`) of the paired CNN comparison
        draws=1,
        tshift=5.0,  # flow times toward noise: +8 to +30 points in paired runs (docs/closed_loop.md)
        act="relu",
        tdepth=0,
        bylen=False,
    )
    domains = []
    if arg.data:
        with open(os.path.join(arg.data, "data_config.json")) as f:
            domains = json.load(f)["domains"]
    # One model view per camera the demos recorded (`sim.demos --views`): the main one, then aux views.
    views = max([1] + [1 + len(d.get("aux_cameras") or ()) for d in domains])
    c = config_defaults.base_config()
    c.model = config_defaults.model_dict(
        "tiny",
        num_views=views,
        image_size=arg.image,
        text_len=16,
        action_mode="auto",
        real_action_dim=4,
        encoder=_encoder(arg),
        flow_draws=arg.draws,
        flow_time_shift=arg.tshift,
        transformer={
            "hidden_size": arg.hidden,
            "depth": arg.depth,
            "num_heads": arg.heads,
            "num_domains": 2,
            "len_soft_prompts": 8,
            "num_actions": arg.chunk,
            "max_len_seq": 256,
            "dropout": 0.0,
        },
    )
    c.batch_size = arg.batch
    c.num_steps = arg.steps
    c.max_minutes = arg.minutes  # > 0: stop when spent, cosine fit to it (training/budget.py); steps = upper bound
    c.optimizer.lr = arg.lr
    c.optimizer.learning_coef = 1.0  # from scratch: the encoder learns at the full LR
    c.optimizer.warmup_steps = arg.warmup
    c.optimizer.use_cosine_decay = True
    if domains:
        c.data.domains = domains
    c.data.tokenizer_path = ""  # built from the instructions into <workdir>/auto_tokenizer
    c.data.frames_per_episode = 4
    c.data.frames_by_length = bool(arg.bylen)
    c.data.shuffle_window = 1024
    c.data.color_jitter = arg.jitter
    c.data.random_shift = arg.shift
    c.data.read_threads = 0
    c.log_every = 50
    c.checkpoint.every = 1000
    c.eval.every = 0
    c.eval.batch_size = 32
    c.eval.num_batches = 2
    c.lock()
    return c
