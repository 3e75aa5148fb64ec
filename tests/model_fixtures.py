"""Helpers shared by model tests: fake batches derived from `inputs_spec`."""

from __future__ import annotations

import numpy as np

from xvla_jax import batch as _batch
from xvla_jax.models import config as _config


def fake_batch(cfg: _config.XVLAConfig, batch_size: int, seed: int = 0, num_domains: int | None = None) -> _batch.Batch:
    """Random but valid batch with the config's shapes (uint8 images, ids in range, all views present)."""
    rng = np.random.default_rng(seed)
    spec = cfg.inputs_spec(batch_size)
    k = num_domains or cfg.transformer.num_domains
    obs = _batch.Observation(
        images=rng.integers(0, 256, spec.observation.images.shape, dtype=np.uint8),
        image_mask=np.ones(spec.observation.image_mask.shape, bool),
        text_ids=rng.integers(0, 100, spec.observation.text_ids.shape).astype(np.int32),
        proprio=rng.normal(size=spec.observation.proprio.shape).astype(np.float32),
        domain_id=rng.integers(0, k, (batch_size,)).astype(np.int32),
    )
    actions = rng.normal(size=spec.actions.shape).astype(np.float32)
    return _batch.Batch(observation=obs, actions=actions, action_mask=np.ones(spec.actions.shape, bool))
