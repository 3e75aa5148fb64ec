"""Validation l1 of sampled action chunks per domain (the X-VLA paper's pretraining metric), for the trainer and
`python -m xvla_jax.eval`.

Every held-out sample counts: a smaller last batch is padded to the compiled batch size and its padding masked
out; with several processes each one's l1 values are gathered before averaging.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.experimental import multihost_utils

from xvla_jax import sharding as _sharding
from xvla_jax.training import state as _state
from xvla_jax.training import step as _step


def to_host(x) -> np.ndarray:
    """A (possibly multi-process sharded) array → one numpy array on every process."""
    if jax.process_count() > 1 and not x.is_fully_replicated:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))


def pad_batch(b, size: int):
    """(batch padded to `size` rows by repeating its last row, mask of the real rows): one compiled eval shape."""
    n = int(b.actions.shape[0])
    if n > size:
        raise ValueError(f"eval batch has {n} samples, more than the compiled local batch size {size}")
    pad = jax.tree.map(lambda x: np.pad(np.asarray(x), [(0, size - n)] + [(0, 0)] * (np.ndim(x) - 1), mode="edge"), b)
    return pad, np.arange(size) < n


def evaluate(
    setup: _state.Setup,
    eval_fn,
    model_params,
    batches,
    names: dict[int, str],
    seed: int,
    *,
    batch_size: int | None = None,
) -> dict[str, float]:
    """Mean l1 per domain of sampled chunks over the eval batches, plus "mean" (over domains).

    `batch_size` (local): a smaller last batch is padded to it and its padding masked out. Raises ValueError
    when there is nothing to evaluate (no held-out samples at all).
    """
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    rng = jax.device_put(
        np.asarray(jax.random.key_data(jax.random.key(seed)), np.uint32), _sharding.replicated(setup.mesh)
    )
    for b in batches:
        b, valid = pad_batch(b, batch_size or int(b.actions.shape[0]))
        out = eval_fn(model_params, _step.put_batch(setup, b), rng)
        l1, dom = to_host(out["l1"]), to_host(out["domain_id"])
        if jax.process_count() > 1:
            valid = np.asarray(multihost_utils.process_allgather(valid, tiled=True))
        for v, d, ok in zip(l1, dom, valid):
            if not ok:
                continue
            n = names.get(int(d), f"domain_{int(d)}")
            sums[n] = sums.get(n, 0.0) + float(v)
            counts[n] = counts.get(n, 0) + 1
    if not counts:
        raise ValueError(
            "evaluation has nothing to evaluate: no held-out samples (every held-out episode was "
            "skipped or has no moving frames, or there are none); give the domains more held-out "
            "episodes (eval_fraction / eval_split) or set eval.num_batches=0"
        )
    res = {n: sums[n] / counts[n] for n in sorted(sums)}
    res["mean"] = float(np.mean(list(res.values())))
    return res
