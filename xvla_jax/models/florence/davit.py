"""DaViT, the Florence-2 vision tower (as `transformers`' Florence-2 `vision_tower`), on NHWC activations.

Per stage: a conv embedding (stage 0: conv then LayerNorm; later stages: LayerNorm then conv), then `depth` units
of (spatial block, channel block). Each block is
    x += dwconv3x3(x); x += drop_path(attn(LN x)); x += dwconv3x3(x); x += drop_path(mlp(LN x))
with window attention (zero-padded `window_size`² windows, pad tokens NOT masked, scale head_dim^-0.5) in the
spatial block and grouped channel attention (q scaled by N^-0.5, N = spatial tokens) in the channel block.
Exact (erf) GELU. The units of one stage are stacked on a "layers" axis (`layers.StackedBlocks`).

Kernel layouts (for the converter): convs `[kh, kw, in, out]`, depthwise `[3, 3, 1, C]` with
feature_group_count=C, attention qkv `[C, 3, n, h]` (torch `[3C, C]` split `(3, n, h)`), output `[n, h, C]`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax.models import layers
from xvla_jax.models.florence import config as _config

_normal = nnx.initializers.normal(0.02)


def drop_path(x: jax.Array, rate, *, train: bool, rng: jax.Array | None) -> jax.Array:
    """Stochastic depth: zero whole samples with probability `rate` (may be traced), scale survivors."""
    if not train or rng is None:
        return x
    keep = layers.hash_uniform(rng, (x.shape[0],) + (1,) * (x.ndim - 1)) >= rate
    return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


def _pad_hw(x: jax.Array, p: int) -> jax.Array:
    return jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))


def _shifted_sum(xp: jax.Array, kernel: jax.Array, h: int, w: int) -> jax.Array:
    """Σ_ij xp[:, i:i+h, j:j+w] · kernel[i, j, 0] over the k² offsets (`kernel [k, k, 1, C]`)."""
    k = kernel.shape[0]
    y = None
    for i in range(k):
        for j in range(k):
            term = xp[:, i : i + h, j : j + w, :] * kernel[i, j, 0]
            y = term if y is None else y + term
    return y


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _depthwise_shifted(x: jax.Array, kernel: jax.Array, padding: int) -> jax.Array:
    """Depthwise conv as k² shifted multiply-adds over the zero-padded map (`kernel [k, k, 1, C]`).

    The backward is written out: dx is the same shifted sum over the padded cotangent with the flipped kernel, and
    the kernel gradient multiplies x by the k² shifted views of that padded cotangent, so both read one padded map.
    Autodiff instead reduces x's k² shifted views against the cotangent, and XLA:CPU writes each view out as a full
    copy before its reduction kernel.
    """
    k = kernel.shape[0]
    return _shifted_sum(_pad_hw(x, padding), kernel, x.shape[1] + 2 * padding - k + 1, x.shape[2] + 2 * padding - k + 1)


def _depthwise_shifted_fwd(x, kernel, padding):
    return _depthwise_shifted(x, kernel, padding), (x, kernel)


def _depthwise_shifted_bwd(padding, res, g):
    x, kernel = res
    k, (h, w) = kernel.shape[0], x.shape[1:3]
    q = k - 1 - padding
    gp = _pad_hw(g, q)  # [b, h + k - 1, w + k - 1, C]
    dx = _shifted_sum(gp, kernel[::-1, ::-1], h, w)
    dk = jnp.stack(
        [
            jnp.sum(
                x * gp[:, k - 1 - i : k - 1 - i + h, k - 1 - j : k - 1 - j + w, :], axis=(0, 1, 2), dtype=jnp.float32
            )
            for i in range(k)
            for j in range(k)
        ]
    )
    return dx.astype(x.dtype), dk.reshape(kernel.shape).astype(kernel.dtype)


_depthwise_shifted.defvjp(_depthwise_shifted_fwd, _depthwise_shifted_bwd)


def _lax_conv(x: jax.Array, kernel: jax.Array, stride: int, padding: int, groups: int = 1) -> jax.Array:
    """XLA's convolution on NHWC with symmetric zero padding: the accelerators' path for every DaViT conv."""
    return jax.lax.conv_general_dilated(
        x,
        kernel,
        (stride, stride),
        ((padding, padding), (padding, padding)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=groups,
    )


def _depthwise_xla(x: jax.Array, kernel: jax.Array, padding: int) -> jax.Array:
    return _lax_conv(x, kernel, 1, padding, groups=x.shape[-1])


# XLA:CPU lowers grouped convolutions (and their gradients) to a slow generic loop; accelerators (cuDNN, TPU
# convolution units) run them natively. Both compute the same sums; `impl="auto"` picks by backend at trace time.
DEPTHWISE_IMPLS = {"shifted": _depthwise_shifted, "xla": _depthwise_xla}


def depthwise_conv(x: jax.Array, kernel: jax.Array, padding: int, impl: str = "auto") -> jax.Array:
    """Stride-1 depthwise conv on NHWC, kernel `[k, k, 1, C]`, symmetric zero padding."""
    if impl == "auto":
        impl = "shifted" if jax.default_backend() == "cpu" else "xla"
    if impl not in DEPTHWISE_IMPLS:
        raise ValueError(f"depthwise_conv impl={impl!r}; expected 'auto' or one of {sorted(DEPTHWISE_IMPLS)}")
    return DEPTHWISE_IMPLS[impl](x, kernel, padding)


def _dense_conv_im2col(x: jax.Array, kernel: jax.Array, stride: int, padding: int) -> jax.Array:
    return layers.im2col_conv(x, kernel, stride, ((padding, padding), (padding, padding)))


# The stage-to-stage patch embeddings (3x3, stride 2, 32..2048 channels) run 1.5-2x faster forward + backward as
# one matmul on XLA:CPU (0.9B: 664 -> 392 ms for the three per step); the 7x7 stem on 3 input channels does not
# (shape a 36 -> 64 ms, 0.9B 54 -> 53 ms), so it keeps XLA's convolution, as do accelerators.
DENSE_CONV_IMPLS = {"im2col": _dense_conv_im2col, "xla": _lax_conv}
IM2COL_MIN_CHANNELS = 32


def dense_conv(x: jax.Array, kernel: jax.Array, stride: int, padding: int, impl: str = "auto") -> jax.Array:
    """Ungrouped conv on NHWC, kernel `[k, k, in, out]`, symmetric zero padding."""
    if impl == "auto":
        cpu, wide = jax.default_backend() == "cpu", kernel.shape[2] >= IM2COL_MIN_CHANNELS
        impl = "im2col" if cpu and wide and kernel.shape[0] > 1 else "xla"
    if impl not in DENSE_CONV_IMPLS:
        raise ValueError(f"dense_conv impl={impl!r}; expected 'auto' or one of {sorted(DENSE_CONV_IMPLS)}")
    return DENSE_CONV_IMPLS[impl](x, kernel, stride, padding)


class Conv(nnx.Module):
    """2-D convolution on NHWC with torch-style symmetric padding; kernel `[k, k, in/groups, out]`."""

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel: int,
        *,
        stride: int = 1,
        padding: int = 0,
        groups: int = 1,
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.kernel = layers.param(rngs, _normal, (kernel, kernel, cin // groups, cout), (None, None, None, "embed"))
        self.bias = layers.param(rngs, layers.zeros, (cout,), ("embed",))
        self.stride, self.padding, self.groups = stride, padding, groups
        self.dtype = dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.padding
        x, kernel = x.astype(self.dtype), self.kernel[...].astype(self.dtype)
        if self.groups == x.shape[-1] and self.stride == 1:
            y = depthwise_conv(x, kernel, p)
        elif self.groups == 1:
            y = dense_conv(x, kernel, self.stride, p)
        else:
            y = _lax_conv(x, kernel, self.stride, p, groups=self.groups)
        return layers.add_bias(y, self.bias[...])


class ConvEmbed(nnx.Module):
    """Patch embedding of one stage; `prenorm` puts the LayerNorm (over C_in) before the conv."""

    def __init__(
        self, cin: int, cout: int, kernel: int, stride: int, padding: int, prenorm: bool, *, dtype, rngs: nnx.Rngs
    ):
        self.proj = Conv(cin, cout, kernel, stride=stride, padding=padding, dtype=dtype, rngs=rngs)
        self.norm = layers.LayerNorm(cin if prenorm else cout, dtype=dtype, rngs=rngs)
        self.prenorm = prenorm

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.prenorm:
            return self.proj(self.norm(x))
        return self.norm(self.proj(x))


class WindowAttention(nnx.Module):
    """Multi-head attention inside non-overlapping windows; H, W zero-padded right/bottom, no mask.

    Same numbers as padding the input: a zero pad token's q, k, v are just the qkv bias, so qkv is computed on the
    real tokens and the padded q/k/v slots are filled with the bias; the output projection runs on the cropped map.
    That skips the pad tokens' matmuls (at 224 px, large: 576 vs 196 tokens per stage-2 map). When the map tiles
    exactly, the input is partitioned instead (a third of the transposed bytes, forward and backward).
    """

    def __init__(self, dim: int, num_heads: int, window: int, *, dtype, rngs: nnx.Rngs):
        self.attn = layers.Attention(dim, num_heads, dtype=dtype, rngs=rngs)  # parameters only (fused layout)
        self.window = window

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        ws, a = self.window, self.attn
        dt = a.dtype
        if h % ws == 0 and w % ws == 0:  # no padding: partition the C-wide input, not the 3C-wide qkv
            win = x.astype(dt).reshape(b, h // ws, ws, w // ws, ws, c).transpose(0, 1, 3, 2, 4, 5)
            o = a(win.reshape(-1, ws * ws, c))  # [windows, ws*ws, C]
            return o.reshape(b, h // ws, w // ws, ws, ws, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, h, w, c)
        qkv = layers.dense(x.astype(dt), a.qkv_kernel[...].astype(dt))  # [b x y 3 n k]
        qkv = jnp.pad(qkv, ((0, 0), (0, -h % ws), (0, -w % ws), (0, 0), (0, 0), (0, 0)))
        qkv = layers.add_bias(qkv, a.qkv_bias[...])
        hp, wp, n, hd = qkv.shape[1], qkv.shape[2], qkv.shape[4], qkv.shape[5]
        win = qkv.reshape(b, hp // ws, ws, wp // ws, ws, 3, n, hd).transpose(0, 1, 3, 2, 4, 5, 6, 7)
        win = win.reshape(-1, ws * ws, 3, n, hd)
        o = layers.dot_product_attention(
            win[:, :, 0], win[:, :, 1], win[:, :, 2], dropout_rate=0.0, train=False, rng=None
        )  # [windows, ws*ws, n, hd]
        o = o.reshape(b, hp // ws, wp // ws, ws, ws, n, hd).transpose(0, 1, 3, 2, 4, 5, 6).reshape(b, hp, wp, n, hd)
        o = o[:, :h, :w]
        return layers.add_bias(layers.dense(o, a.out_kernel[...].astype(dt), 2), a.out_bias[...])


class ChannelAttention(nnx.Module):
    """Grouped channel attention: per group, a `[C/g, C/g]` softmax((q N^-0.5)ᵀ k) mixing channels."""

    def __init__(self, dim: int, groups: int, *, dtype, rngs: nnx.Rngs):
        # Same parameter layout as layers.Attention (groups in the "heads" slot) so the converter shares transforms.
        gd = dim // groups
        self.qkv_kernel = layers.param(rngs, _normal, (dim, 3, groups, gd), ("embed", None, "heads", "kv"))
        self.qkv_bias = layers.param(rngs, layers.zeros, (3, groups, gd), (None, "heads", "kv"))
        self.out_kernel = layers.param(rngs, _normal, (groups, gd, dim), ("heads", "kv", "embed"))
        self.out_bias = layers.param(rngs, layers.zeros, (dim,), ("embed",))
        self.dtype = dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        n = h * w
        dt = self.dtype
        x = x.reshape(b, n, c).astype(dt)
        qkv = layers.add_bias(layers.dense(x, self.qkv_kernel[...].astype(dt)), self.qkv_bias[...])  # [b s 3 g k]
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [b n g k]
        logits = jnp.einsum("bsgi,bsgj->bgij", q * (float(n) ** -0.5), k).astype(jnp.float32)
        probs = jax.nn.softmax(logits, axis=-1).astype(dt)
        o = jnp.einsum("bgij,bsgj->bsgi", probs, v)
        y = layers.add_bias(layers.dense(o, self.out_kernel[...].astype(dt), 2), self.out_bias[...])
        return y.reshape(b, h, w, c)


class Block(nnx.Module):
    """Spatial (window attention) or channel (channel attention) block with depthwise-conv residuals."""

    def __init__(self, dim: int, mixer: nnx.Module, mlp_ratio: float, *, dtype, rngs: nnx.Rngs):
        self.conv1 = Conv(dim, dim, 3, padding=1, groups=dim, dtype=dtype, rngs=rngs)
        self.norm1 = layers.LayerNorm(dim, dtype=dtype, rngs=rngs)
        self.attn = mixer
        self.conv2 = Conv(dim, dim, 3, padding=1, groups=dim, dtype=dtype, rngs=rngs)
        self.norm2 = layers.LayerNorm(dim, dtype=dtype, rngs=rngs)
        self.ffn = layers.Mlp(dim, int(dim * mlp_ratio), approximate_gelu=False, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, rate, *, train: bool, rng) -> jax.Array:
        r1, r2 = layers.split_rng(rng, 2)
        x = x + self.conv1(x)
        x = x + drop_path(self.attn(self.norm1(x)), rate, train=train, rng=r1)
        x = x + self.conv2(x)
        return x + drop_path(self.ffn(self.norm2(x)), rate, train=train, rng=r2)


class Unit(nnx.Module):
    def __init__(self, dim: int, heads: int, groups: int, window: int, mlp_ratio: float, *, dtype, rngs: nnx.Rngs):
        self.spatial = Block(
            dim, WindowAttention(dim, heads, window, dtype=dtype, rngs=rngs), mlp_ratio, dtype=dtype, rngs=rngs
        )
        self.channel = Block(
            dim, ChannelAttention(dim, groups, dtype=dtype, rngs=rngs), mlp_ratio, dtype=dtype, rngs=rngs
        )

    def __call__(self, x: jax.Array, rates: jax.Array, *, train: bool, rng) -> jax.Array:
        r1, r2 = layers.split_rng(rng, 2)
        x = self.spatial(x, rates[0], train=train, rng=r1)
        return self.channel(x, rates[1], train=train, rng=r2)


class DaViT(nnx.Module):
    """Image `[b h w 3]` → final-stage feature map `[b h' w' C]` (no head, no final norm: X-VLA deletes them)."""

    def __init__(self, cfg: _config.FlorenceConfig, *, dtype=jnp.float32, remat: bool = False, rngs: nnx.Rngs):
        self.num_stages = len(cfg.embed_dim)
        rates = _config.drop_path_rates(cfg)
        cin = 3
        for i, c in enumerate(cfg.embed_dim):
            # Named attributes, not an nnx.List: checkpoints and the converter key parameters by strings, and a
            # list's integer keys come back from Orbax as strings ("0"), which no longer match the model's tree.
            setattr(
                self,
                f"embed{i}",
                ConvEmbed(
                    cin,
                    c,
                    cfg.patch_size[i],
                    cfg.patch_stride[i],
                    cfg.patch_padding[i],
                    cfg.patch_prenorm[i],
                    dtype=dtype,
                    rngs=rngs,
                ),
            )
            make = lambda r, c=c, i=i: Unit(
                c, cfg.num_heads[i], cfg.num_groups[i], cfg.window_size, cfg.mlp_ratio, dtype=dtype, rngs=r
            )
            # The units of a stage are stacked; remat matters most here (the high-resolution stages dominate).
            stage = layers.StackedBlocks(make, cfg.depths[i], remat=remat, layer_args=rates[i], rngs=rngs)
            setattr(self, f"stage{i}", stage)
            cin = c
        self.drop_path_rate = cfg.drop_path_rate

    def __call__(self, x: jax.Array, *, train: bool = False, rng=None, return_stages: bool = False):
        """With `return_stages`, also returns each stage's output map (for parity tests)."""
        if train and rng is None and self.drop_path_rate > 0:
            raise ValueError("DaViT in train mode with drop_path_rate > 0 needs an rng key (pass rng=)")
        keys = layers.split_rng(rng if train else None, self.num_stages)
        stages = []
        for i in range(self.num_stages):
            x = getattr(self, f"embed{i}")(x)
            x = getattr(self, f"stage{i}")(x, train=train, rng=keys[i])
            stages.append(x)
        return (x, stages) if return_stages else x
