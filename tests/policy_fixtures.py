"""Checkpoints for the policy and server tests: a tiny model saved in the `xvla_jax.checkpoint` layout."""

from __future__ import annotations

import os

import numpy as np
import pytest
from flax import nnx

from xvla_jax import checkpoint
from xvla_jax import policy as _policy
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.models import config, xvla

INSTRUCTIONS = ["put the bowl on the plate", "open the top drawer", "pick up the red block"]


def domains_meta(stats: dict | None = None) -> dict:
    """Registry with an ee6d domain, a normalized ee6d one and an auto (7-d joints) one."""
    return {
        "libero": {
            "domain_id": 3,
            "action_mode": "ee6d",
            "real_action_dim": 20,
            "normalize": False,
            "stats": None,
            "control_hz": 30.0,
            "qdur": 1.0,
            "standardize": "ee6d",
        },
        "norm_bot": {
            "domain_id": 1,
            "action_mode": "ee6d",
            "real_action_dim": 20,
            "normalize": True,
            "stats": stats,
            "control_hz": 30.0,
            "qdur": 1.0,
            "standardize": "ee_quat",
        },
        "joints": {
            "domain_id": 2,
            "action_mode": "auto",
            "real_action_dim": 7,
            "normalize": False,
            "stats": None,
            "control_hz": 30.0,
            "qdur": 1.0,
            "standardize": "auto",
        },
    }


def fake_stats(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)

    def one():
        mean, std = rng.normal(size=20), rng.uniform(0.5, 2.0, size=20)
        return {
            "mean": mean.tolist(),
            "std": std.tolist(),
            "min": (mean - 3).tolist(),
            "max": (mean + 3).tolist(),
            "q01": (mean - 2).tolist(),
            "q99": (mean + 2).tolist(),
        }

    return {"actions": one(), "proprio": one()}


def save_checkpoint(workdir: str, model, step: int = 1, *, tokenizer: bool = True) -> dict:
    """Writes `<workdir>/checkpoints/<step>/{params, meta}` (+ `assets/tokenizer`) the way the converter does."""
    if tokenizer:
        _tokenizer.train_word_level(INSTRUCTIONS, os.path.join(workdir, "assets", "tokenizer"))
    meta = {
        "model": model.cfg.to_dict(),
        "data": None,
        "domains": domains_meta(fake_stats()),
        "tokenizer": "assets/tokenizer" if tokenizer else None,
        "versions": {},
        "step": step,
        "source": "convert",
    }
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    checkpoint.save_inference(workdir, step, params, meta)
    return meta


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """(workdir, model): the tiny model saved once per session; shared by the policy and server tests."""
    model = xvla.create(config.variant("tiny"), seed=0)
    workdir = str(tmp_path_factory.mktemp("policy_ckpt"))
    save_checkpoint(workdir, model)
    return workdir, model


@pytest.fixture(scope="session")
def tiny_policy(tiny_ckpt):
    return _policy.Policy.from_checkpoint(tiny_ckpt[0])


def observation(seed: int = 0, *, views: int = 2, domain="libero", size=(48, 64)) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": [rng.integers(0, 256, size + (3,), dtype=np.uint8) for _ in range(views)],
        "instruction": INSTRUCTIONS[seed % len(INSTRUCTIONS)],
        "proprio": rng.normal(size=20),
        "domain": domain,
    }
