"""A deterministic, checkpointable iterator of random batches shaped by `XVLAConfig.inputs_spec`.

The one fake-batch generator, for tests, benchmarks and `fake_data=True` runs: global batch i depends only on (seed, i); each process yields its
rows `[p·b, (p+1)·b)` of it, so 2 processes × 4 devices see the same global batches as 1 × 8. The iterator
state is `{"next_index": i}` (the same on every process), saved in the checkpoint's data item
(`data.sharded.checkpoint_state`) like a Grain iterator's. Targets are a fixed function of the observation, so a model can learn them.
"""

from __future__ import annotations

import json

import jax
import numpy as np
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import transforms as _transforms
from xvla_jax.models import config as _config
from xvla_jax.models import xvla as _xvla


def vocab_size(cfg: _config.XVLAConfig) -> int | None:
    """Rows of the model's token embedding (the parameter whose leading logical axis is "vocab"), or None."""
    return _transforms.vocab_rows(nnx.split(_xvla.abstract(cfg), nnx.Param)[1])


def make_batch(
    cfg: _config.XVLAConfig,
    batch_size: int,
    seed: int = 0,
    index: int = 0,
    *,
    num_domains: int | None = None,
    vocab: int = 100,
) -> _batch.Batch:
    """Global batch `index` of size `batch_size`; text ids are drawn from [0, vocab) (keep it <= the model's)."""
    rng = np.random.default_rng([seed, index])
    spec = cfg.inputs_spec(batch_size)
    k = num_domains or cfg.transformer.num_domains
    o = spec.observation
    domain_id = rng.integers(0, k, (batch_size,)).astype(np.int32)
    proprio = rng.normal(size=o.proprio.shape).astype(np.float32)
    # Learnable target: a smooth chunk from proprio and the domain (so loss can fall on fake data).
    t = np.linspace(0.0, 1.0, spec.actions.shape[1], dtype=np.float32)[None, :, None]
    actions = (0.1 * proprio[:, None, : spec.actions.shape[2]] * (1.0 + t) + 0.05 * domain_id[:, None, None]).astype(
        np.float32
    )
    obs = _batch.Observation(
        images=rng.integers(0, 256, o.images.shape, dtype=np.uint8),
        image_mask=np.ones(o.image_mask.shape, bool),
        text_ids=rng.integers(0, vocab, o.text_ids.shape).astype(np.int32),
        proprio=proprio,
        domain_id=domain_id,
    )
    return _batch.Batch(observation=obs, actions=actions, action_mask=np.ones(spec.actions.shape, bool))


class FakeIterator:
    """Infinite iterator of host batches; `get_state()`/`set_state()` like a Grain iterator (bytes state)."""

    def __init__(
        self,
        cfg: _config.XVLAConfig,
        batch_size: int,
        *,
        seed: int = 0,
        num_domains: int | None = None,
        process_index: int = 0,
        process_count: int = 1,
    ):
        """`batch_size` is this process's (local) batch."""
        self.cfg, self.batch_size, self.seed = cfg, batch_size, seed
        self.num_domains, self.process_index, self.process_count = num_domains, process_index, process_count
        self.next_index = 0
        # Ids are drawn below the model's vocabulary: an id past the embedding gathers garbage (NaN on CPU).
        rows = vocab_size(cfg)
        self.vocab = min(100, rows) if rows is not None else 100

    def __iter__(self):
        return self

    def __next__(self) -> _batch.Batch:
        b = make_batch(
            self.cfg,
            self.batch_size * self.process_count,
            self.seed,
            self.next_index,
            num_domains=self.num_domains,
            vocab=self.vocab,
        )
        self.next_index += 1
        if self.process_count == 1:
            return b
        lo = self.process_index * self.batch_size
        return jax.tree.map(lambda x: x[lo : lo + self.batch_size], b)

    def get_state(self) -> bytes:
        return json.dumps({"next_index": self.next_index}).encode()

    def set_state(self, state) -> None:
        if isinstance(state, (bytes, str)):
            state = json.loads(state)
        self.next_index = int(state["next_index"])

    def start_prefetch(self) -> None:  # called by grain's checkpoint handler after a restore
        pass
