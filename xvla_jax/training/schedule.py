"""Per-group learning rates of X-VLA's two-step adaptation (X-VLA `train.py`; docs/xvla.md).

Groups: `vlm` (the VL encoder) and `soft_prompts` at `lr · learning_coef`; `core` (blocks, projections,
pos_emb, norm) and `action_heads` (action encoder/decoder) at `lr`.

- Phase 1, `step < freeze_steps`: vlm and core at LR 0 (the reference freezes by LR, so their gradients still
  feed the Adam moments and the global-norm clip); soft prompts and action heads at their base LR.
- Phase 2: every group at `base · f(step)`: a linear warm-up over `warmup_steps` from `freeze_steps`, then
  constant, or a cosine decay to `min_lr_ratio · base` at `total_steps` when `use_cosine_decay`.
  (The reference warms up only together with cosine decay; `warmup_steps=0` gives its constant variant.)

`total_steps` may be a traced scalar: the train step takes it as an input (`step.total_steps_input`), so a
budget that refits the cosine to the measured speed, or a resumed run with another `num_steps`, runs the same
compiled program.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

GROUPS = ("vlm", "soft_prompts", "core", "action_heads")


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    lr: float = 1e-4
    learning_coef: float = 0.1  # LR multiplier of the vlm and soft_prompts groups (README: 0.1, script: 1.0)
    freeze_steps: int = 0  # phase 1 length (fine-tuning default in the reference: 1000)
    warmup_steps: int = 0
    use_cosine_decay: bool = False
    min_lr_ratio: float = 0.1
    total_steps: int = 1

    def __post_init__(self):
        if self.lr < 0 or self.learning_coef < 0:
            raise ValueError(f"optimizer.lr={self.lr} and learning_coef={self.learning_coef} must be >= 0")
        if self.freeze_steps < 0 or self.warmup_steps < 0:
            raise ValueError(f"freeze_steps={self.freeze_steps}, warmup_steps={self.warmup_steps} must be >= 0")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio={self.min_lr_ratio} must be in [0, 1]")

    def base(self) -> dict[str, float]:
        coef = self.lr * self.learning_coef
        return {"vlm": coef, "soft_prompts": coef, "core": self.lr, "action_heads": self.lr}


def group_lrs(step, c: ScheduleConfig, total_steps=None) -> dict[str, jnp.ndarray]:
    """LR of each group at `step` of a schedule ending at `total_steps` (default `c.total_steps`); both may be
    jax scalars."""
    step = jnp.asarray(step, jnp.float32)
    total = c.total_steps if total_steps is None else total_steps
    since = step - c.freeze_steps  # steps into phase 2
    factor = jnp.ones((), jnp.float32)
    if c.warmup_steps > 0:
        factor = jnp.clip((since + 1.0) / c.warmup_steps, 0.0, 1.0)
    if c.use_cosine_decay:
        span = jnp.maximum(jnp.asarray(total, jnp.float32) - (c.freeze_steps + c.warmup_steps), 1.0)
        prog = jnp.clip((since - c.warmup_steps) / span, 0.0, 1.0)
        cos = c.min_lr_ratio + (1.0 - c.min_lr_ratio) * 0.5 * (1.0 + jnp.cos(math.pi * prog))
        factor = jnp.where(since < c.warmup_steps, factor, cos)
    frozen = step < c.freeze_steps
    out = {}
    for g, base in c.base().items():
        phase2 = base * factor
        phase1 = 0.0 if g in ("vlm", "core") else base
        out[g] = jnp.where(frozen, phase1, phase2).astype(jnp.float32)
    return out
