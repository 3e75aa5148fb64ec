"""The containers a caller may hand the policy its camera views in, turned into one list (view index → image).

    views([main, wrist])            # a list or tuple, main camera first; None marks a missing view
    views(main)                     # one HWC array, or the encoded PNG/JPEG bytes of one image
    views(np.stack([main, wrist]))  # a [v, h, w, 3] stack
    views({0: main, 2: wrist})      # by view index, or by the /act wire names {"image0": ..., "image2": ...}

Each entry stays what it was (uint8 HWC array or encoded bytes); decoding and resizing are the shared
preprocessing's (`xvla_jax.transforms`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from xvla_jax.input_errors import PolicyInputError


def _index(key: Any) -> Any:
    if isinstance(key, str) and key[:5] == "image" and key[5:].isdigit():  # the /act field names
        return int(key[5:])
    return key


def views(images: Any, num_views: int, where: str = "") -> list:
    """`images` in any of the forms above → a list of at most `num_views` entries (None: a missing view)."""
    if isinstance(images, np.ndarray) and images.ndim == 3 or isinstance(images, (bytes, bytearray)):
        images = [images]
    elif isinstance(images, np.ndarray) and images.ndim == 4:
        images = list(images)
    elif isinstance(images, Mapping):
        idx = {_index(k): img for k, img in images.items()}
        bad = [k for k in idx if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < num_views]
        if bad:
            raise PolicyInputError(
                f"{where}images: mapping keys must be view indices 0..{num_views - 1} or "
                f"'image0'..'image{num_views - 1}', got {bad}"
            )
        images = [idx.get(i) for i in range(max(idx, default=-1) + 1)]
    if not isinstance(images, (list, tuple)):
        raise PolicyInputError(
            f"{where}images: expected a list of uint8 HWC arrays (or encoded bytes), got {type(images).__name__}"
        )
    if len(images) > num_views:
        raise PolicyInputError(
            f"{where}images: {len(images)} views given, the model takes at most {num_views} (model.num_views)"
        )
    return list(images)
