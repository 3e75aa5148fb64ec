"""X-VLA's optimizer: global-norm clip → Adam(0.9, 0.95, eps 1e-8) → decoupled weight decay → per-group LR.

Equivalent to torch `AdamW(param_groups, betas=(0.9, 0.95))` with `clip_grad_norm_(all params, 1.0)`, as X-VLA's
`train.py` builds it (docs/xvla.md, "Optimizer"). Groups are assigned by parameter path (see `group_of`); the LR
of each group comes from `schedule.group_lrs`. The optimizer state mirrors the params tree (Adam mu/nu), so
sharding it is a path match (`sharding.derived_shardings`). We do not use `optax.multi_transform`: its state
holds masked placeholder nodes for the other groups' slots, so it no longer mirrors the params (even
`optax.tree_utils.tree_map_params` gets its structure wrong) and a path match cannot shard it.

Weight decay: the reference code's default is 0.0, the paper says 0.01; applied to every parameter (the
reference puts no exclusions in its groups) and scaled by the group LR, as torch AdamW does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from xvla_jax import pytree
from xvla_jax import sharding as _sharding
from xvla_jax.models import domain as _domain
from xvla_jax.training import schedule as _schedule


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 0.0  # code default; the paper reports 0.01
    clip_norm: float = 1.0  # global norm over all params (0 disables)
    schedule: _schedule.ScheduleConfig = dataclasses.field(default_factory=_schedule.ScheduleConfig)


def group_of(path: str) -> str:
    """Parameter path ("transformer.blocks....", "lora.encoder....") → LR group name."""
    module = _domain.domain_module(path)
    if module == _domain.SOFT_PROMPTS:
        return "soft_prompts"
    if module in _domain.ACTION_HEADS:
        return "action_heads"
    keys = path.split(".")
    for k in keys:
        if k == "encoder":
            return "vlm"
        if k == "transformer":
            return "core"
    raise ValueError(f"parameter {path!r} is neither under 'encoder' nor 'transformer'; cannot assign an LR group")


def group_labels(params: Any) -> Any:
    """Tree of group names with the structure of `params`."""
    return jax.tree_util.tree_map_with_path(lambda p, _: group_of(pytree.path_str(p)), params)


class GroupLRState(NamedTuple):
    count: jax.Array  # int32 scalar: updates applied so far


def scale_by_group_lr(
    labels: Any, lr_fn: Callable[[jax.Array, Any], dict[str, jax.Array]]
) -> optax.GradientTransformationExtraArgs:
    """updates ← −lr[group](count) · updates, one LR per group label. `lr_fn(count, total_steps)`; the update's
    keyword `total_steps` (the train step's input, traced) is passed on, None when the caller gives none."""

    def init(params):
        del params
        return GroupLRState(count=jnp.zeros((), jnp.int32))

    def update(updates, state, params=None, *, total_steps=None, **extra_args):
        del params, extra_args
        lrs = lr_fn(state.count, total_steps)
        updates = jax.tree.map(lambda u, g: (-lrs[g] * u).astype(u.dtype), updates, labels)
        return updates, GroupLRState(count=state.count + 1)

    return optax.GradientTransformationExtraArgs(init, update)


def global_norm(tree: Any, shardings: Any = None, *, small_bytes: int = _sharding.DEFAULT_MIN_BYTES) -> jax.Array:
    """‖tree‖₂ in float32. With `shardings` (a tree of `NamedSharding` like `tree`), the leaves under `small_bytes`
    that are replicated are summed as one concatenated vector and the others one by one; without, every leaf
    alone (as `optax.tree.norm`).

    On XLA:CPU a sum of squares is two or three kernels per leaf (a reduce-window tree, then a reduce): the train
    step's two norms were ~700 of shape a's 2882 kernels, for 189 leaves of which 160 are biases, norm scales and
    small tables (1.8 MB in all). Concatenating only the small ones keeps the copy negligible at any model size (the
    whole tree would be written out once more: 3.5 GB at 0.9B). Only replicated leaves, each pinned to its
    sharding: a concatenation of sharded ones, or one whose sharding GSPMD is left to choose, makes it re-shard
    the gradients (878 all-gathers instead of 104 at shape a on data 2 × fsdp 2 × tensor 2).
    """
    leaves, treedef = jax.tree.flatten(tree)
    shards = [None] * len(leaves) if shardings is None else treedef.flatten_up_to(shardings)
    small, parts = [], []
    for x, sh in zip(leaves, shards, strict=True):
        if sh is not None and sh.is_fully_replicated and x.size * x.dtype.itemsize < small_bytes:
            small.append(jax.lax.with_sharding_constraint(x, sh).astype(jnp.float32).ravel())
        else:
            parts.append(jnp.sum(jnp.square(x.astype(jnp.float32))))
    if small:
        parts.append(jnp.sum(jnp.square(jnp.concatenate(small))))
    return jnp.sqrt(sum(parts, jnp.zeros((), jnp.float32)))


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformationExtraArgs:
    """torch `clip_grad_norm_(params, max_norm)`, which X-VLA calls: g ← g · min(1, max_norm / (‖g‖ + 1e-6)).

    One scalar multiply per leaf, which XLA fuses into the Adam moment updates; `optax.clip_by_global_norm`'s
    per-leaf select-and-divide is materialized as its own kernel for every parameter (≈ 190 more kernels to
    compile at shape a) and omits torch's 1e-6.
    """

    def update(updates, state, params=None, *, grad_norm=None, **extra_args):
        del params, extra_args
        norm = global_norm(updates) if grad_norm is None else grad_norm  # the train step passes its metric's
        coef = jnp.minimum(1.0, max_norm / (norm + 1e-6))
        return jax.tree.map(lambda g: g * coef.astype(g.dtype), updates), state

    return optax.GradientTransformationExtraArgs(optax.init_empty_state, update)


def make(c: OptimizerConfig, params: Any) -> optax.GradientTransformationExtraArgs:
    """The transformation for a (trainable) params tree; `params` only provides the structure for the labels.
    `update(..., total_steps=n)` runs the schedule to `n` instead of `c.schedule.total_steps` (a traced scalar in
    the train step); `grad_norm=` hands the clip the gradients' global norm when the caller has computed it (the
    first transformation sees the gradients themselves)."""
    labels = group_labels(params)
    parts = []
    if c.clip_norm:
        parts.append(clip_by_global_norm(c.clip_norm))
    parts.append(optax.scale_by_adam(b1=c.b1, b2=c.b2, eps=c.eps))
    if c.weight_decay:
        parts.append(optax.add_decayed_weights(c.weight_decay))
    parts.append(scale_by_group_lr(labels, lambda step, total: _schedule.group_lrs(step, c.schedule, total)))
    return optax.chain(*parts)


def from_dict(d: dict) -> OptimizerConfig:
    """`config.optimizer` dict → OptimizerConfig; the schedule fields sit in the same flat dict."""
    d = dict(d)
    sched_fields = {f.name for f in dataclasses.fields(_schedule.ScheduleConfig)}
    opt_fields = {f.name for f in dataclasses.fields(OptimizerConfig)} - {"schedule"}
    unknown = sorted(set(d) - sched_fields - opt_fields)
    if unknown:
        raise ValueError(f"optimizer: unknown keys {unknown}; known: {sorted(sched_fields | opt_fields)}")
    sched = _schedule.ScheduleConfig(**{k: v for k, v in d.items() if k in sched_fields})
    return OptimizerConfig(schedule=sched, **{k: v for k, v in d.items() if k in opt_fields})
