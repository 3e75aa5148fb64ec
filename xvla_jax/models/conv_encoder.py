"""A small convolutional VL encoder that localizes, for training from scratch on small images.

Why: a linear patch embedding + a 2-block ViT trained from scratch on a few thousand demo frames learns a
global image statistic, not *where* things are (swapping images between samples leaves its actions unchanged).
The classic behaviour-cloning remedy (robomimic, DrQ) is a conv stem whose feature map keeps the geometry,
read out by a spatial softmax: each keypoint channel's expected (x, y) is an explicit coordinate.

Per image the encoder emits (same interface as `patch_text_encoder`; see models/encoders.py):
  1 mean-pooled token | `keypoints` keypoint tokens | `map_grid`² feature-map tokens
- conv stem: `len(channels)` convs (3x3 unless `kernels` says otherwise, stride per `strides`, GroupNorm, GELU)
  -> feature map `[h' w' c]`; a first conv with kernel = stride (e.g. 4 and 4) is a patchify layer, which
  keeps a large image's detail at the cost of a smaller one's map;
- keypoint tokens: a 1x1 conv gives `keypoints` logit maps; softmax over positions gives the expected (x, y) in
  [-1, 1] and the expected feature vector of each; token = id embedding + Linear(Fourier(x, y)) + Linear(feature);
- map tokens: the feature map average-pooled to `map_grid x map_grid`, projected, plus a learned 2-D position
  embedding (row + column tables);
then the main view's tokens are prepended to the instruction's token embeddings and both run through
`text_depth` joint pre-LN blocks (`text_tower`, shared with patch_text; like BART over [image | text]).

`keypoints_to_action`: every view's keypoint (x, y) also go, flattened (`action_state_dim = 2 * keypoints` per
view; zeros for a missing view), into the action tokens' input beside the proprio (XVLA widens the action
encoder's input for them), the way a robomimic-style CNN policy maps keypoints + proprio straight to its
actions: the positions then need not be read back out of the VL tokens through attention. With two cameras the
two views' keypoints together fix a point in 3-D, which one oblique view cannot.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax import config_keys
from xvla_jax.models import layers, text_tower

ACTIVATIONS = {"gelu": jax.nn.gelu, "relu": jax.nn.relu}


@dataclasses.dataclass(frozen=True)
class ConvTextConfig:
    channels: tuple[int, ...] = (32, 64, 64)  # conv stem widths
    strides: tuple[int, ...] = (2, 2, 1)  # one per conv
    kernels: tuple[int, ...] = ()  # one per conv; empty: all 3x3
    group_norm_groups: int = 8
    keypoints: int = 16  # spatial-softmax keypoint tokens (0: none)
    fourier_bands: int = 4  # sin/cos frequencies per coordinate of a keypoint
    map_grid: int = 4  # feature-map tokens per side after average pooling (0: none)
    output_dim: int = 64  # width of the emitted VL tokens (= text encoder width)
    text_depth: int = 1
    text_heads: int = 2
    vocab_size: int = 256
    dropout: float = 0.0
    keypoints_to_action: bool = False  # also feed the main view's keypoint (x, y) to the action tokens (see top)
    activation: str = "gelu"  # of the conv stem: "gelu" (tanh form) or "relu" (the CNN baseline's; cheaper on CPU)

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        object.__setattr__(self, "strides", tuple(int(s) for s in self.strides))
        object.__setattr__(self, "kernels", tuple(int(k) for k in self.kernels) or (3,) * len(self.channels))
        where = "model.encoder (conv_text)"
        if not self.channels or len(self.channels) != len(self.strides):
            raise ValueError(f"{where}: channels {self.channels} and strides {self.strides} need one entry per conv")
        if len(self.kernels) != len(self.channels) or min(self.kernels) < 1:
            raise ValueError(f"{where}: kernels {self.kernels} need one size >= 1 per conv (channels {self.channels})")
        bad = [c for c in self.channels if c < 1 or c % self.group_norm_groups]
        if bad:
            raise ValueError(f"{where}: channels {bad} are not positive multiples of group_norm_groups")
        if self.keypoints < 0 or self.map_grid < 0 or self.keypoints + self.map_grid == 0:
            raise ValueError(f"{where}: keypoints={self.keypoints}, map_grid={self.map_grid}: need >= 0, not both 0")
        if self.keypoints_to_action and not self.keypoints:
            raise ValueError(f"{where}: keypoints_to_action=True needs keypoints > 0")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"{where}: activation={self.activation!r}; expected one of {sorted(ACTIVATIONS)}")
        if self.output_dim % self.text_heads:
            raise ValueError(f"{where}: output_dim={self.output_dim} not divisible by text_heads={self.text_heads}")


def config_from_dict(d: Mapping[str, Any]) -> ConvTextConfig:
    config_keys.check_keys(ConvTextConfig, d, "model.encoder (conv_text)")
    return ConvTextConfig(**dict(d))


def tokens_per_image(cfg: ConvTextConfig, image_size: int) -> int:
    del image_size
    return 1 + cfg.keypoints + cfg.map_grid**2


def feature_size(cfg: ConvTextConfig, image_size: int) -> int:
    """Side of the conv stem's feature map ("SAME" padding: ceil division per stride)."""
    n = image_size
    for s in cfg.strides:
        n = -(-n // s)
    return n


def spatial_softmax(logits: jax.Array, feats: jax.Array) -> tuple[jax.Array, jax.Array]:
    """logits `[b h w k]`, feats `[b h w c]` -> expected (x, y) `[b k 2]` in [-1, 1] and features `[b k c]`."""
    b, h, w, k = logits.shape
    p = jax.nn.softmax(logits.reshape(b, h * w, k).astype(jnp.float32), axis=1)  # over positions
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # [hw 2]
    xy = jnp.einsum("bpk,pj->bkj", p, grid)
    f = jnp.einsum("bpk,bpc->bkc", p, feats.reshape(b, h * w, -1).astype(jnp.float32))
    return xy, f


def fourier(xy: jax.Array, bands: int) -> jax.Array:
    """`[..., 2]` coordinates -> `[..., 2 + 4 * bands]`: the coordinates and sin/cos at octave frequencies."""
    freqs = math.pi * (2.0 ** jnp.arange(bands, dtype=jnp.float32))
    ang = xy[..., None] * freqs  # [..., 2, bands]
    enc = jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1).reshape(*xy.shape[:-1], -1)
    return jnp.concatenate([xy, enc], axis=-1)


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TF/XLA "SAME" padding of one spatial dim: output ceil(size / stride), the odd pixel at the end."""
    total = max((-(-size // stride) - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _conv_xla(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    return jax.lax.conv_general_dilated(
        x, kernel, window_strides=(stride, stride), padding="SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def _conv_im2col(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """The same convolution as one matmul over the k² strided views of the padded map, concatenated on channels."""
    pads = same_padding(x.shape[1], kernel.shape[0], stride), same_padding(x.shape[2], kernel.shape[1], stride)
    return layers.im2col_conv(x, kernel, stride, pads)


# XLA:CPU's convolution kernels (and above all their weight gradients, computed through transposed copies of the
# activations) run this stem's small-channel convs at 5-30 GFLOP/s; as one matmul per conv the train step is
# faster. Accelerators run convolutions natively. Both compute the same sums; "auto" picks by backend at trace time.
CONV_IMPLS = {"im2col": _conv_im2col, "xla": _conv_xla}


def conv2d(x: jax.Array, kernel: jax.Array, stride: int, impl: str = "auto") -> jax.Array:
    """NHWC convolution with "SAME" padding, kernel `[k, k, in, out]`."""
    if impl == "auto":
        impl = "im2col" if jax.default_backend() == "cpu" and kernel.shape[0] > 1 else "xla"
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv2d impl={impl!r}; expected 'auto' or one of {sorted(CONV_IMPLS)}")
    return CONV_IMPLS[impl](x, kernel, stride)


class Conv(nnx.Module):
    """3x3 (or k x k) NHWC convolution, "SAME" padding, kernel `[k k in out]`."""

    def __init__(self, cin: int, cout: int, *, kernel: int = 3, stride: int = 1, dtype=jnp.float32, rngs: nnx.Rngs):
        init = nnx.initializers.variance_scaling(2.0, "fan_in", "truncated_normal")  # He init (GELU/ReLU stems)
        self.kernel = layers.param(rngs, init, (kernel, kernel, cin, cout), (None, None, None, "embed"))
        self.bias = layers.param(rngs, layers.zeros, (cout,), ("embed",))
        self.stride, self.dtype = stride, dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        y = conv2d(x.astype(self.dtype), self.kernel[...].astype(self.dtype), self.stride)
        return layers.add_bias(y, self.bias[...])


class GroupNorm(nnx.Module):
    """GroupNorm over (h, w, channels of a group), statistics in float32, eps 1e-5 (`layers.group_norm`)."""

    def __init__(self, channels: int, groups: int, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.scale = layers.param(rngs, nnx.initializers.ones_init(), (channels,), ("embed",))
        self.bias = layers.param(rngs, layers.zeros, (channels,), ("embed",))
        self.groups, self.dtype = groups, dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        return layers.group_norm(x, self.scale[...], self.bias[...], self.groups, 1e-5).astype(self.dtype)


class Encoder(text_tower.JointTextEncoder):
    def __init__(self, cfg: ConvTextConfig, *, image_size: int, text_len: int, dtype=jnp.float32, rngs: nnx.Rngs):
        if cfg.map_grid and feature_size(cfg, image_size) % cfg.map_grid:
            raise ValueError(
                f"model.encoder (conv_text): the {feature_size(cfg, image_size)}-px feature map of a "
                f"{image_size}-px image does not pool evenly to map_grid={cfg.map_grid}"
            )
        self.cfg = cfg
        self.output_dim = d = cfg.output_dim
        self.tokens_per_image = tokens_per_image(cfg, image_size)
        # Width of the per-sample, per-view state this encoder hands to the action tokens (XVLA: x num_views).
        self.action_state_dim = 2 * cfg.keypoints if cfg.keypoints_to_action else 0
        # Named attributes (conv0, norm0, ...), not an nnx.List: a list's integer keys come back from Orbax as
        # strings, and the checkpoint then no longer matches the model's param tree.
        cin = 3
        for i, (c, s, k) in enumerate(zip(cfg.channels, cfg.strides, cfg.kernels)):
            setattr(self, f"conv{i}", Conv(cin, c, kernel=k, stride=s, dtype=dtype, rngs=rngs))
            setattr(self, f"norm{i}", GroupNorm(c, cfg.group_norm_groups, dtype=dtype, rngs=rngs))
            cin = c
        normal = nnx.initializers.normal(0.02)
        self.global_proj = layers.Linear(cin, d, axes=(None, "embed"), dtype=dtype, rngs=rngs)
        if cfg.keypoints:
            self.kp_logits = Conv(cin, cfg.keypoints, kernel=1, dtype=dtype, rngs=rngs)
            self.kp_pos_proj = layers.Linear(2 + 4 * cfg.fourier_bands, d, axes=(None, "embed"), dtype=dtype, rngs=rngs)
            self.kp_feat_proj = layers.Linear(cin, d, axes=(None, "embed"), dtype=dtype, rngs=rngs)
            self.kp_embed = layers.param(rngs, normal, (cfg.keypoints, d), (None, "embed"))
        if cfg.map_grid:
            self.map_proj = layers.Linear(cin, d, axes=(None, "embed"), dtype=dtype, rngs=rngs)
            self.map_row = layers.param(rngs, normal, (cfg.map_grid, d), (None, "embed"))
            self.map_col = layers.param(rngs, normal, (cfg.map_grid, d), (None, "embed"))
        self.image_norm = layers.LayerNorm(d, axis_name=None, dtype=dtype, rngs=rngs)
        tower = dict(heads=cfg.text_heads, depth=cfg.text_depth, vocab_size=cfg.vocab_size, dropout=cfg.dropout)
        self.init_text_tower(d, **tower, text_len=text_len, dtype=dtype, rngs=rngs)
        self.dtype = dtype

    def feature_map(self, images: jax.Array) -> jax.Array:
        """`[n h w 3]` normalized images -> conv stem features `[n h' w' c]`."""
        x, act = images, ACTIVATIONS[self.cfg.activation]
        for i in range(len(self.cfg.channels)):
            x = act(getattr(self, f"norm{i}")(getattr(self, f"conv{i}")(x)))
        return x

    def image_tokens(self, images: jax.Array) -> jax.Array:
        """`[n h w 3]` -> `[n tokens_per_image d]` (before the joint text blocks)."""
        return self.image_tokens_and_keypoints(images)[0]

    def image_tokens_and_keypoints(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`[n h w 3]` -> tokens `[n tokens_per_image d]` and keypoint (x, y) `[n keypoints 2]` in [-1, 1]."""
        cfg = self.cfg
        f = self.feature_map(images)
        n, h, w, c = f.shape
        toks = [self.global_proj(jnp.mean(f, axis=(1, 2)))[:, None]]
        xy = jnp.zeros((n, 0, 2), jnp.float32)
        if cfg.keypoints:
            xy, feat = spatial_softmax(self.kp_logits(f), f)
            kp = self.kp_pos_proj(fourier(xy, cfg.fourier_bands)) + self.kp_feat_proj(feat)
            toks.append(layers.add_bias(kp, self.kp_embed[...]))
        if cfg.map_grid:
            g = cfg.map_grid
            pooled = f.reshape(n, g, h // g, g, w // g, c).mean(axis=(2, 4)).reshape(n, g * g, c)
            pos = (self.map_row[...][:, None] + self.map_col[...][None, :]).reshape(g * g, -1)
            toks.append(layers.add_bias(self.map_proj(pooled), pos))
        return self.image_norm(jnp.concatenate(toks, axis=1)), xy

    def _views(self, images: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`[b v h w 3]` -> tokens `[b v n d]` and keypoint (x, y) `[b v 2*keypoints]`, both zero where mask is False."""
        b, v = images.shape[:2]
        tokens, xy = self.image_tokens_and_keypoints(images.reshape(b * v, *images.shape[2:]))
        tokens = tokens.reshape(b, v, self.tokens_per_image, self.output_dim)
        tokens = jnp.where(mask[:, :, None, None], tokens, 0.0).astype(self.dtype)
        return tokens, jnp.where(mask[:, :, None], xy.reshape(b, v, -1), 0.0)

    def encode_images(self, images: jax.Array, mask: jax.Array, *, train: bool = False, rng=None) -> jax.Array:
        """`[b v h w 3]` -> `[b v n d]`, zeros for views where mask is False."""
        del train, rng  # no dropout in the stem
        return self._views(images, mask)[0]

    def encode(self, main_image, text_ids, main_mask, *, train: bool = False, rng=None) -> jax.Array:
        img = self.encode_images(main_image[:, None], main_mask[:, None])[:, 0]
        return self.encode_joint(img, text_ids, train=train, rng=rng)

    def _need_state(self, method: str) -> None:
        if not self.action_state_dim:
            raise ValueError(f"model.encoder (conv_text): {method} needs keypoints_to_action=True")

    def encode_with_state(
        self, main_image, text_ids, main_mask, *, train: bool = False, rng=None
    ) -> tuple[jax.Array, jax.Array]:
        """`encode` plus the action tokens' state `[b action_state_dim]`: the main view's keypoint (x, y),
        flattened, zeros where the view is missing (one conv stem pass for both)."""
        self._need_state("encode_with_state")
        tokens, xy = self._views(main_image[:, None], main_mask[:, None])
        return self.encode_joint(tokens[:, 0], text_ids, train=train, rng=rng), xy[:, 0]

    def encode_aux_with_state(self, aux_images, aux_mask, *, train: bool = False, rng=None):
        """`encode_aux` plus the aux views' keypoint (x, y) `[b v * action_state_dim]` (zeros where missing)."""
        del train, rng  # no dropout in the stem
        self._need_state("encode_aux_with_state")
        b, v = aux_images.shape[:2]
        tokens, xy = self._views(aux_images, aux_mask)
        return tokens.reshape(b, v * self.tokens_per_image, self.output_dim), xy.reshape(b, -1)
