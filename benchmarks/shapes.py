"""The model shapes and inputs the speed benchmarks share (a library for `peer_speed.py`, `device_bench.py`).

Shape a: DaViT 32/64/128/256 × depth 1 (window 7), BART d256 × 2 (vocab 1024), action transformer 256 × 4 with
8 prompts, one 224-px view, 16 text tokens, chunk 32 (8.9M parameters). Shape b: the released 0.9B
(Florence-2-large + 1024 × 24), 3 views, 50 text tokens, chunk 30.
"""

from __future__ import annotations

SHAPE_A = {
    "encoder": {
        "kind": "florence2",
        "embed_dim": [32, 64, 128, 256],
        "depths": [1, 1, 1, 1],
        "num_heads": [1, 2, 4, 8],
        "num_groups": [1, 2, 4, 8],
        "window_size": 7,
        "projection_dim": 256,
        "d_model": 256,
        "encoder_layers": 2,
        "encoder_attention_heads": 4,
        "encoder_ffn_dim": 1024,
        "vocab_size": 1024,
        "max_position_embeddings": 128,
    },
    "image_size": 224,
    "text_len": 16,
    "num_views": 1,
    "transformer": {
        "hidden_size": 256,
        "depth": 4,
        "num_heads": 8,
        "len_soft_prompts": 8,
        "num_actions": 32,
        "num_domains": 30,
    },
}


def model_config(shape: str, dtype: str, **overrides):
    from xvla_jax.models import config as mconfig

    if shape == "a":
        return mconfig.variant("small", dtype=dtype, **{**SHAPE_A, **overrides})
    if shape == "b":
        # remat as the pretrain/finetune configs: without it the fp32 step at batch 2 needs 11.8 GB of temporaries
        # on top of a 10.6 GB train state (XLA memory analysis; batch 1: 7.9 GB), more than a 24 GiB machine spares.
        overrides = {"transformer": {"remat": True, **overrides.pop("transformer", {})}, **overrides}
        return mconfig.variant("0.9b", dtype=dtype, **overrides)
    raise ValueError(f"unknown shape {shape!r}; expected 'a' or 'b'")


def host_batch(cfg, batch: int, seed: int = 0):
    """One numpy batch: random images/text/proprio, ee6d-shaped targets with gripper channels in {0, 1}."""
    import numpy as np

    from xvla_jax.training import fake_data

    b = fake_data.make_batch(cfg, batch, seed, 0, num_domains=cfg.transformer.num_domains)
    rng = np.random.default_rng(seed)
    vocab = fake_data.vocab_size(cfg) or 100  # the token embedding's rows: a larger id would embed as NaN
    text = rng.integers(0, vocab, b.observation.text_ids.shape).astype(np.int32)
    actions = b.actions.copy()
    if cfg.action_mode == "ee6d":
        actions[..., [9, 19]] = rng.integers(0, 2, actions[..., [9, 19]].shape)
    return b.replace(observation=b.observation.replace(text_ids=text), actions=actions)


def one_device_setup(cfg, device=None):
    """`state.setup` of `cfg` (default optimizer and sharding rules) on a one-device mesh: what the benchmarks time."""
    import jax

    from xvla_jax import sharding
    from xvla_jax.training import optimizer, state

    device = device if device is not None else jax.devices()[0]
    mesh = sharding.make_mesh([("data", 1), ("fsdp", 1), ("tensor", 1)], devices=[device])
    return state.setup(cfg, optimizer.OptimizerConfig(), mesh, sharding.DEFAULT_RULES)


def random_params(s):
    """Numpy-filled model params (N(0, 0.02²)) placed in the setup's shardings: no per-op init compiles."""
    import jax
    import numpy as np

    rng = np.random.default_rng(0)
    host = jax.tree.map(lambda x: (0.02 * rng.standard_normal(x.shape)).astype(x.dtype), s.model_param_shapes)
    return jax.device_put(host, s.model_param_shardings)


def train_step_flops(cfg, batch: int) -> float:
    """The model FLOPs of one train step (forward, backward, optimizer) at `batch`: the numerator of MFU.

    XLA's cost analysis counts a while loop's body once, whatever its trip count, so on the compiled step it sees
    one layer of each scanned stack (the 0.9B's 24 transformer layers and the 9 blocks of DaViT's third stage;
    shape a's stacks are unrolled). This lowers the same step with every stack unrolled and without
    rematerialization (model FLOPs, not the recomputed ones) and reads XLA's analysis of that program; nothing is
    compiled.
    """
    import dataclasses
    from unittest import mock

    from xvla_jax.models import layers
    from xvla_jax.training import step

    plain = dataclasses.replace(cfg, transformer=dataclasses.replace(cfg.transformer, remat=False))
    s = one_device_setup(plain)
    with mock.patch.object(layers, "UNROLL_MAX_DEPTH", 1 << 30):
        cost = step.lower_train_step(s, batch).cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"])
