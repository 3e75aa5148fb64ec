"""The policy's transforms: observation dicts → the model's input batch, and its outputs → each domain's actions.

    inputs = InputTransform(cfg, registry, tokenizer)      # {"images", "instruction", "proprio", "domain"} dicts
    obs, domains = inputs([observation, ...])              # a host (numpy) `batch.Observation` + each one's Domain
    actions = OutputTransform()(raw, domains)               # [t, a_domain] per observation

The steps are the training pipeline's, so a served observation reaches the model exactly as a training frame
did: views decoded and bicubic-resized to the model's image size (`data.images.preprocess`, without the
training-only jitter), missing views as zero images with mask False, the instruction tokenized and padded to
`text_len` (`data.tokenizer`), proprio standardized and normalized for its domain (`normalization.proprio`).
Outputs are un-normalized and cut to the domain's real dims (`auto` mode). ImageNet normalization runs on
device inside the model.

The views may come in any of these containers (`view_list` turns each into one list, view index → image):

    [main, wrist]                   # a list or tuple, main camera first; None marks a missing view
    main                            # one HWC array, or the encoded PNG/JPEG bytes of one image
    np.stack([main, wrist])         # a [v, h, w, 3] stack
    {0: main, 2: wrist}             # by view index, or by the /act field names {"image0": ..., "image2": ...}
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import normalization as _normalization
from xvla_jax import sharding as _sharding
from xvla_jax.data import images as _images
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.input_errors import PolicyInputError
from xvla_jax.models import config as _config
from xvla_jax.registry import Domain, Registry

FIELDS = ("images", "instruction", "proprio", "domain")


def _view_index(key: Any) -> Any:
    if isinstance(key, str) and key[:5] == "image" and key[5:].isdigit():  # the /act field names
        return int(key[5:])
    return key


def view_list(images: Any, num_views: int, where: str = "") -> list:
    """`images` in any of the containers above → a list of at most `num_views` entries (None: a missing view).

    Each entry stays what it was (uint8 HWC array or encoded bytes); `images()` decodes and resizes them.
    """
    if isinstance(images, np.ndarray) and images.ndim == 3 or isinstance(images, (bytes, bytearray)):
        images = [images]
    elif isinstance(images, np.ndarray) and images.ndim == 4:
        images = list(images)
    elif isinstance(images, Mapping):
        idx = {_view_index(k): img for k, img in images.items()}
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


def images(views: Sequence[Any], num_views: int, image_size: int, where: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Views (uint8 HWC RGB arrays or encoded bytes; None = missing) → uint8 `[v, s, s, 3]` and the view mask."""
    if not views or views[0] is None:
        raise PolicyInputError(f"{where}images: view 0 (the main camera) is required")
    out = np.zeros((num_views, image_size, image_size, 3), np.uint8)
    mask = np.zeros((num_views,), bool)
    for i, img in enumerate(views):
        if img is None:
            continue
        if not isinstance(img, (bytes, bytearray)):
            a = np.asarray(img)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3 or 0 in a.shape:
                raise PolicyInputError(
                    f"{where}images[{i}]: expected uint8 [h, w, 3] RGB, got {a.dtype} {list(a.shape)}"
                )
        try:
            out[i] = _images.preprocess(img, image_size, where=f"{where}images[{i}]")
        except ValueError as e:
            raise PolicyInputError(str(e)) from None
        mask[i] = True
    return out, mask


def text_ids(text: Any, tokenizer: _tokenizer.Tokenizer, vocab_size: int | None, where: str = "") -> np.ndarray:
    """An instruction → int32 ids `[text_len]`; ids past the model's token embedding are refused."""
    if not isinstance(text, (str, bytes)):
        raise PolicyInputError(f"{where}instruction: expected a string, got {type(text).__name__}")
    try:
        ids = tokenizer.encode(text)
    except UnicodeDecodeError as e:
        raise PolicyInputError(f"{where}instruction: not UTF-8 ({e})") from None
    if vocab_size is not None and ids.size and int(ids.max()) >= vocab_size:
        raise PolicyInputError(
            f"{where}instruction: token id {int(ids.max())} is outside the model's vocabulary "
            f"({vocab_size}); the tokenizer does not match the checkpoint"
        )
    return ids


def proprio(value: Any, domain: Domain, dim: int, where: str = "") -> np.ndarray:
    """A 1-D state (the domain's raw layout or the aligned one) → float32 `[dim]` as the model was trained on."""
    try:
        x = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise PolicyInputError(f"{where}proprio: expected a 1-D array of numbers, got {type(value).__name__}") from None
    if x.ndim != 1:
        raise PolicyInputError(f"{where}proprio: expected shape [{dim}], got {list(x.shape)}")
    if not np.all(np.isfinite(x)):
        raise PolicyInputError(f"{where}proprio: contains NaN or Inf: {x.tolist()}")
    return _normalization.proprio(x, domain, dim, where)


def vocab_rows(params: nnx.State) -> int | None:
    """Rows of the first parameter whose leading logical axis is "vocab" (the token embedding), if any."""
    specs = _sharding.tree_paths(_sharding.logical_specs(params))
    shapes = _sharding.tree_paths(nnx.to_pure_dict(params))
    for path, spec in specs.items():
        if spec and next(iter(spec)) == "vocab" and path in shapes:
            return int(shapes[path].shape[0])
    return None


class InputTransform:
    """Observation dicts → (host `Observation` batch, each sample's `Domain`); `PolicyInputError` names the field."""

    def __init__(
        self,
        cfg: _config.XVLAConfig,
        registry: Registry,
        tokenizer: _tokenizer.Tokenizer,
        *,
        vocab_size: int | None = None,
    ):
        self.cfg, self.registry, self.tokenizer, self.vocab_size = cfg, registry, tokenizer, vocab_size

    def __call__(self, observations: Sequence[Mapping[str, Any]]) -> tuple[_batch.Observation, list[Domain]]:
        cfg = self.cfg
        cols: dict[str, list] = {k: [] for k in ("images", "image_mask", "text_ids", "proprio", "domain_id")}
        doms = []
        for i, ob in enumerate(observations):
            where = f"observation[{i}]." if len(observations) > 1 else "observation."
            if not isinstance(ob, Mapping):
                raise PolicyInputError(f"{where[:-1]}: expected a dict, got {type(ob).__name__}")
            missing = [k for k in FIELDS if k not in ob]
            if missing:
                raise PolicyInputError(
                    f"{where[:-1]}: missing keys {missing}; expected images, instruction, "
                    f"proprio, domain (got {sorted(ob)})"
                )
            dom = self.registry.lookup(ob["domain"])
            imgs, mask = images(view_list(ob["images"], cfg.num_views, where), cfg.num_views, cfg.image_size, where)
            cols["images"].append(imgs)
            cols["image_mask"].append(mask)
            cols["text_ids"].append(text_ids(ob["instruction"], self.tokenizer, self.vocab_size, where))
            cols["proprio"].append(proprio(ob["proprio"], dom, cfg.transformer.dim_proprio, where))
            cols["domain_id"].append(dom.domain_id)
            doms.append(dom)
        obs = _batch.Observation(**{k: np.stack(v) for k, v in cols.items()})
        return obs.replace(domain_id=obs.domain_id.astype(np.int32)), doms


class OutputTransform:
    """Model outputs `[b t dim]` → per-sample actions in each domain's layout (un-normalized, real dims)."""

    def __call__(self, actions: np.ndarray, domains: Sequence[Domain]) -> list[np.ndarray]:
        out = []
        for a, dom in zip(np.asarray(actions, np.float32), domains):
            a = _normalization.actions(a, dom)
            out.append(a[:, : dom.action_dim(a.shape[-1])])
        return out
