"""Action spaces: loss, input preprocessing and output postprocessing (reference `action_hub.py`).

`ee6d` (20-d, per arm `[xyz(3), rot6d(6), gripper(1)]`, left = 0-9, right = 10-19):
  loss = 500 * (MSE(xyz_L) + MSE(xyz_R)) + 10 * (MSE(rot_L) + MSE(rot_R)) + mean_g BCEWithLogits(grip_g),
  every MSE a mean over batch × time × dims (torch `reduction="mean"`); single-arm data still trains the
  zero right arm, as the reference does. Gripper channels are zeroed in the noisy action and in proprio before
  the encoder; `sigmoid` on the gripper channels after sampling.
`auto`: MSE on the first `real_action_dim` dims (and wherever `action_mask` is set) scaled by 100 — the official
  code's `JOINTS_SCALE`/`SCALE` (LeRobot uses 1.0); no zeroing, no sigmoid.

Losses are returned per sample (`[b]`, each a mean over that sample's entries) so that the batch mean equals the
reference's batch-mean loss and the trainer can still weight or report per domain.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

POS_IDX = np.array([0, 1, 2, 10, 11, 12])
ROT_IDX = np.array([3, 4, 5, 6, 7, 8, 13, 14, 15, 16, 17, 18])
GRIPPER_IDX = np.array([9, 19])
POS_WEIGHT, ROT_WEIGHT, GRIPPER_WEIGHT = 500.0, 10.0, 1.0
AUTO_SCALE = 100.0


def _mean_bt(x: jax.Array) -> jax.Array:
    """Mean over all but the batch axis."""
    return jnp.mean(x.reshape(x.shape[0], -1), axis=-1)


def ee6d_loss(pred: jax.Array, target: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """pred (gripper as logits) and target `[b t 20]` → per-sample loss `[b]` and its parts."""
    pred = pred.astype(jnp.float32)
    target = target.astype(jnp.float32)
    sq = jnp.square(pred - target)
    # MSE(left) + MSE(right) with equal-size halves == 2 * mean over both arms' dims.
    pos = POS_WEIGHT * 2.0 * _mean_bt(sq[..., POS_IDX])
    rot = ROT_WEIGHT * 2.0 * _mean_bt(sq[..., ROT_IDX])
    grip = GRIPPER_WEIGHT * _mean_bt(
        optax.sigmoid_binary_cross_entropy(pred[..., GRIPPER_IDX], target[..., GRIPPER_IDX])
    )
    return pos + rot + grip, {"position_loss": pos, "rotate6d_loss": rot, "gripper_loss": grip}


def auto_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, real_dim: int):
    """MSE over the real dims (first `real_dim`, and `mask`), × AUTO_SCALE."""
    m = mask.astype(jnp.float32) * (jnp.arange(pred.shape[-1]) < real_dim)
    sq = jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32)) * m
    denom = jnp.maximum(jnp.sum(m.reshape(m.shape[0], -1), axis=-1), 1.0)
    mse = AUTO_SCALE * jnp.sum(sq.reshape(sq.shape[0], -1), axis=-1) / denom
    return mse, {"auto_mse_loss": mse}


def preprocess(mode: str, noisy_action: jax.Array, proprio: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Zero the gripper channels of both inputs in ee6d mode (the model must not read the gripper state)."""
    if mode != "ee6d":
        return noisy_action, proprio
    noisy_action, proprio = jnp.asarray(noisy_action), jnp.asarray(proprio)
    return noisy_action.at[..., GRIPPER_IDX].set(0.0), proprio.at[..., GRIPPER_IDX].set(0.0)


def postprocess(mode: str, actions: jax.Array) -> jax.Array:
    """Gripper logits → probabilities in ee6d mode; identity otherwise (no clipping, as the reference)."""
    if mode != "ee6d":
        return actions
    return actions.at[..., GRIPPER_IDX].set(jax.nn.sigmoid(actions[..., GRIPPER_IDX]))


def loss(mode: str, pred, target, mask, *, real_dim: int):
    if mode == "ee6d":
        return ee6d_loss(pred, target)
    if mode == "auto":
        return auto_loss(pred, target, mask, real_dim)
    raise ValueError(f"unknown action mode {mode!r}")
