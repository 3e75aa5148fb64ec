"""Typed batch containers shared by data, models, training and serving.

The data pipeline produces host numpy versions of these; the model consumes jax arrays. Dimension letters:
b batch, v views, h/w image size, l text length, t action steps (chunk), a action dim, p proprio dim.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int, UInt8

ArrayLike = Any  # jax.Array or np.ndarray: containers carry either (host batches are numpy).


@struct.dataclass
class Observation:
    """What the policy sees at one time step."""

    # Camera views, view 0 is the main camera (goes through the VL encoder with the text); RGB, uint8.
    images: UInt8[Array, "b v h w 3"]
    # True where a view exists; missing views are zero images whose features the model zeroes (as the reference).
    image_mask: Bool[Array, "b v"]
    # Instruction token ids, padded to the text length with the tokenizer's pad id (no attention mask: as X-VLA).
    text_ids: Int[Array, "b l"]
    # Current end-effector state in the aligned action layout (ee6d: 20 dims).
    proprio: Float[Array, "b p"]
    # Embodiment / dataset id selecting the soft prompts and action projections.
    domain_id: Int[Array, " b"]

    @property
    def batch_size(self) -> int:
        return self.domain_id.shape[0]

    @classmethod
    def from_dict(cls, d: Mapping[str, ArrayLike]) -> Observation:
        missing = [k for k in ("images", "image_mask", "text_ids", "proprio", "domain_id") if k not in d]
        if missing:
            raise KeyError(f"observation is missing keys {missing}; got {sorted(d)}")
        return cls(
            images=d["images"],
            image_mask=d["image_mask"],
            text_ids=d["text_ids"],
            proprio=d["proprio"],
            domain_id=d["domain_id"],
        )

    def to_dict(self) -> dict[str, ArrayLike]:
        return {
            "images": self.images,
            "image_mask": self.image_mask,
            "text_ids": self.text_ids,
            "proprio": self.proprio,
            "domain_id": self.domain_id,
        }


@struct.dataclass
class Batch:
    """A training example: observation plus the target action chunk."""

    observation: Observation
    # Target chunk (30 anchor points resampled over the domain's horizon), aligned layout.
    actions: Float[Array, "b t a"]
    # 1 where an action entry is real: all ones for ee6d, zero on padded dims in `auto` mode.
    action_mask: Bool[Array, "b t a"]

    @property
    def batch_size(self) -> int:
        return self.observation.batch_size

    @classmethod
    def from_dict(cls, d: Mapping[str, ArrayLike]) -> Batch:
        if "actions" not in d:
            raise KeyError(f"batch is missing key 'actions'; got {sorted(d)}")
        actions = d["actions"]
        mask = d.get("action_mask")
        if mask is None:
            mask = np.ones(np.shape(actions), dtype=bool)
        return cls(observation=Observation.from_dict(d), actions=actions, action_mask=mask)

    def to_dict(self) -> dict[str, ArrayLike]:
        return {**self.observation.to_dict(), "actions": self.actions, "action_mask": self.action_mask}


def batch_spec(
    batch_size: int,
    *,
    num_views: int,
    image_size: int,
    text_len: int,
    proprio_dim: int,
    chunk_len: int,
    action_dim: int,
) -> Batch:
    """Abstract shapes (`jax.ShapeDtypeStruct`) of a batch: the one source of shapes for init, fakes and AOT."""
    s = jax.ShapeDtypeStruct
    b = batch_size
    obs = Observation(
        images=s((b, num_views, image_size, image_size, 3), np.uint8),
        image_mask=s((b, num_views), np.bool_),
        text_ids=s((b, text_len), np.int32),
        proprio=s((b, proprio_dim), np.float32),
        domain_id=s((b,), np.int32),
    )
    return Batch(
        observation=obs,
        actions=s((b, chunk_len, action_dim), np.float32),
        action_mask=s((b, chunk_len, action_dim), np.bool_),
    )
