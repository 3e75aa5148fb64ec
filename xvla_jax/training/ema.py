"""An exponential moving average of the trained weights, updated inside the jitted train step.

    ema <- d_s * ema + (1 - d_s) * params,   d_s = min(decay, (1 + s) / (10 + s))   (s = optimizer updates so far)

The warm-up `(1 + s) / (10 + s)` (TensorFlow's `ExponentialMovingAverage(num_updates=...)`) keeps the average
from being dominated by the random init in short runs. With `config.ema.decay > 0` the checkpoint's `params`
item holds the average — what eval, serving (`Policy.from_checkpoint`) and fine-tuning restore — and the online
weights the optimizer trains travel in the `train_state` item (`online_params`), so a run resumes exactly.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def check_decay(decay: float) -> float:
    decay = float(decay)
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"config.ema.decay={decay} must be in [0, 1) (0 = no EMA)")
    return decay


def decay_at(step: jax.Array, decay: float) -> jax.Array:
    """The decay used for the update after `step` optimizer updates (warm-up, then `decay`)."""
    s = jnp.asarray(step, jnp.float32)
    return jnp.minimum(jnp.float32(decay), (1.0 + s) / (10.0 + s))


def update(ema: Any, params: Any, step: jax.Array, decay: float) -> Any:
    """One EMA step (float32 accumulation, stored in each leaf's dtype)."""
    d = decay_at(step, decay)
    return jax.tree.map(
        lambda e, p: (d * e.astype(jnp.float32) + (1.0 - d) * p.astype(jnp.float32)).astype(e.dtype), ema, params
    )


def init(params: Any) -> Any:
    """A copy of `params` with its own buffers (the train state is donated: no buffer may appear twice)."""
    return jax.tree.map(jnp.copy, params)
