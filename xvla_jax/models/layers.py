"""Building blocks shared by the action transformer and the VL encoders.

Conventions every module follows:
- Parameters are float32 `nnx.Param`s with logical axis names in `out_sharding` ("embed", "mlp", "heads",
  "kv", "vocab", "domain", "prompt", "seq", "layers", or None = never sharded). Modules never see a mesh.
- Compute dtype is a constructor argument; parameters are cast to it at use, LayerNorm and softmax run in fp32.
- Dropout is functional: `__call__(..., train, rng)` takes an explicit key, so a pure train step owns all
  randomness and modules hold parameters only.
- Linear kernels are `[in, out]` (torch `weight.T`); init = xavier-uniform, zero bias (the reference's
  `basic_init`).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

Axes = Sequence[str | None]
xavier_uniform = nnx.initializers.xavier_uniform()
zeros = nnx.initializers.zeros_init()


def param(rngs: nnx.Rngs, init, shape: Sequence[int], axes: Axes) -> nnx.Param:
    """A float32 parameter with logical axis names."""
    if len(axes) != len(shape):
        raise ValueError(f"param of shape {tuple(shape)} got {len(axes)} axis names {tuple(axes)}")
    return nnx.Param(init(rngs.params(), tuple(shape), jnp.float32), out_sharding=tuple(axes))


def _mix32(x: jax.Array) -> jax.Array:
    """A bijective 32-bit integer hash with full avalanche (Wellons' "lowbias32")."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _hash_bits(rng: jax.Array, shape: Sequence[int]) -> jax.Array:
    """uint32 `shape` bits from a counter-based hash of the element index, keyed by `rng`'s key data."""
    seed = jax.random.key_data(rng).reshape(-1).astype(jnp.uint32)
    size = math.prod(shape)
    idx = jax.lax.iota(jnp.uint32, size).reshape(shape) if size else jnp.zeros(shape, jnp.uint32)
    return _mix32(_mix32(idx ^ seed[0]) + seed[-1])


def keep_mask(rng: jax.Array, shape: Sequence[int], keep_prob: float) -> jax.Array:
    """Boolean `shape` mask, True with probability `keep_prob`, from a counter-based hash of the element index.

    Dropout masks are the bulk of a train step's random numbers (millions per step). Threefry costs ~10 ns per
    element on CPU and inlines a large integer program per call (slow compiles); a keyed hash of the flat index
    costs a few integer ops, needs no state, and, being a function of the global index, gives the same mask under
    any sharding. Its statistics are ample for dropout; sampling noise still uses `jax.random`.
    """
    threshold = min(int(round(keep_prob * 2.0**32)), 2**32 - 1)
    return _hash_bits(rng, shape) < jnp.uint32(threshold)


def hash_uniform(rng: jax.Array, shape: Sequence[int]) -> jax.Array:
    """float32 `shape` draws in [0, 1) on a 2⁻²⁴ grid from the same keyed hash (for drop-path decisions)."""
    return (_hash_bits(rng, shape) >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)


def dropout(
    x: jax.Array, rate: float, *, train: bool, rng: jax.Array | None, full_shape: Sequence[int] | None = None
) -> jax.Array:
    """Inverted dropout; identity in eval mode or at rate 0.

    `full_shape`: x is the leading corner of an array of that shape (a block that computes only the tokens its
    caller keeps) and gets that array's mask there, so both computations drop the same elements.
    """
    if not train or rate == 0.0:
        return x
    if rng is None:
        raise ValueError("dropout in train mode needs an rng key (pass rng= to the model call)")
    keep = keep_mask(rng, x.shape if full_shape is None else tuple(full_shape), 1.0 - rate)
    if full_shape is not None:
        keep = keep[tuple(slice(0, n) for n in x.shape)]  # fused into the hash: only these elements are drawn
    return jnp.where(keep, x / (1.0 - rate), 0.0).astype(x.dtype)


def derive_keys(rng: jax.Array, n: int) -> jax.Array:
    """`n` keys `[n]` (of `rng`'s PRNG implementation) whose data are keyed hashes of (rng, i).

    The model's dropout and drop-path keys: they feed only `keep_mask`/`hash_uniform`. `jax.random.split` is a
    threefry call, which XLA:CPU compiles as a while loop of small kernels; the train step split keys at every
    block (over a thousand of its instructions and 49 loops at the 8.9M-parameter Florence-2 shape). The
    flow-matching noise and times still come from `jax.random`.
    """
    data = jax.random.key_data(rng)
    words = data.reshape(-1).astype(jnp.uint32)
    i = jax.lax.iota(jnp.uint32, n)[:, None]
    w = jax.lax.iota(jnp.uint32, words.shape[0])[None, :]
    h = _mix32(i * jnp.uint32(0x9E3779B9) + w * jnp.uint32(0x85EBCA6B) + jnp.uint32(1))  # [n, words] salts
    for k in range(words.shape[0]):  # every child word depends on every parent word
        h = _mix32(h ^ words[k]) + jnp.uint32(0x9E3779B9)
    return jax.random.wrap_key_data(h.reshape(n, *data.shape).astype(data.dtype), impl=jax.random.key_impl(rng))


def split_rng(rng: jax.Array | None, n: int) -> list[jax.Array | None]:
    """n independent dropout keys (`derive_keys`), or n Nones in eval mode."""
    if rng is None:
        return [None] * n
    return list(derive_keys(rng, n))


def _contract_last(x: jax.Array, w: jax.Array, n: int) -> jax.Array:
    """x's last `n` dims against w's first `n` dims."""
    return jax.lax.dot_general(x, w, ((tuple(range(x.ndim - n, x.ndim)), tuple(range(n))), ((), ())))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def dense(x: jax.Array, w: jax.Array, n: int = 1) -> jax.Array:
    """x `[..., k1..kn]` · w `[k1..kn, o1..om]` → `[..., o1..om]`: every weight contraction of the models.

    Same numbers as `jnp.einsum`/`jnp.dot`; the backward differs in form only. Autodiff's weight gradient comes out
    as `[out, in]` followed by a transpose, which XLA:CPU turns into a full-size transposed copy of the activation
    gradient (e.g. `f32[128, 25088]` per DaViT MLP) and a dot its fast matmul library does not take. Here the weight
    gradient contracts the token dims of x and of the cotangent directly into `[in, out]`. No reshapes of `w`, so
    tensor-parallel shardings of its head dims pass through unchanged.
    """
    return _contract_last(x, w, n)


def _dense_fwd(x, w, n):
    return _contract_last(x, w, n), (x, w)


def _heads_may_be_sharded() -> bool:
    """A weight's head (or mlp) dims may be split over the mesh being traced: its "tensor" axis is > 1."""
    mesh = jax.sharding.get_abstract_mesh()
    return mesh is not None and not mesh.empty and dict(mesh.shape).get("tensor", 1) > 1


def _dense_bwd(n, res, g):
    x, w = res
    lead = x.ndim - n
    if w.ndim > 2 and not _heads_may_be_sharded():
        # The weight as a matrix: with several output dims (fused qkv `[d, 3, n, h]`: dx contracts three) or
        # several input dims (attention output `[n, h, d]`: dx keeps two), XLA:CPU transposes a copy of the weight
        # into its canonical form for every dx (0.9B: [1024, 3, 16, 64] 12.8 -> 10.5 ms per layer; the output
        # projections' [16, 64, 1024] copies ~3 ms each). Merging a tensor-sharded head dim with its neighbours
        # would make GSPMD gather the weight, so not under a mesh that splits heads.
        k, out = math.prod(w.shape[:n]), math.prod(w.shape[n:])
        wf, gf = w.reshape(k, out), g.reshape(*g.shape[:lead], out)
        dx = jax.lax.dot_general(gf, wf, (((gf.ndim - 1,), (1,)), ((), ()))).reshape(x.shape)
    else:
        dx = jax.lax.dot_general(g, w, ((tuple(range(lead, g.ndim)), tuple(range(n, w.ndim))), ((), ())))
    # Token dims flattened into one: XLA:CPU runs a dot contracting several dims as a slow generic loop.
    tokens = math.prod(x.shape[:lead])
    xf, gf = x.reshape(tokens, *x.shape[lead:]), g.reshape(tokens, *g.shape[lead:])
    dw = jax.lax.dot_general(xf, gf, (((0,), (0,)), ((), ())))
    return dx.astype(x.dtype), dw.astype(w.dtype)


dense.defvjp(_dense_fwd, _dense_bwd)

_SQRT_HALF = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@jax.custom_vjp
def gelu_exact(x: jax.Array) -> jax.Array:
    """x Φ(x) (erf GELU, torch's default) with the closed-form derivative Φ(x) + x φ(x) as its backward.

    `jax.nn.gelu(approximate=False)` goes through erfc (an exp plus two polynomials on XLA:CPU, ~2× the cost of
    erf) and autodiff then differentiates that polynomial term by term (several full-size maps); Φ from erf differs
    by < 1e-6 absolute, and the closed-form backward needs one erf and one exp of the saved input.
    """
    return _gelu_cdf(x) * x


def _gelu_cdf(x: jax.Array) -> jax.Array:
    return 0.5 * (1.0 + jax.lax.erf(x * jnp.asarray(_SQRT_HALF, x.dtype)))


def _gelu_exact_fwd(x):
    return gelu_exact(x), x


def _gelu_exact_bwd(x, g):
    # The barrier keeps XLA from sharing this erf with the forward's (CSE): shared, the erf map is written out
    # and the forward's product becomes a second pass over it; recomputed, each direction is one fusion.
    x = jax.lax.optimization_barrier(x)
    pdf = jnp.exp(-0.5 * x * x) * jnp.asarray(_INV_SQRT_2PI, x.dtype)
    cdf = _gelu_cdf(x)
    return ((g * (cdf + x * pdf)).astype(x.dtype),)


gelu_exact.defvjp(_gelu_exact_fwd, _gelu_exact_bwd)


def add_bias(y: jax.Array, bias: jax.Array) -> jax.Array:
    """`y + bias` for a parameter `bias` broadcast over y's leading (or size-1) dims, computed in y's dtype.

    In float32 it is exactly `y + bias`. With lower-precision compute (bf16 activations, float32 parameters) the
    forward is `y + bias.astype(y.dtype)` as before, but the bias gradient is summed in float32: autodiff of that
    expression sums the cotangent over every token in bf16, which over a DaViT stage-0 map (25088 tokens) is off by
    ~11 % on average, where PyTorch's bf16 `sum` accumulates in float32. (On XLA:CPU the bf16 sum is also a slow
    reduce-window tree: 11.5 ms against 0.2 ms for `[8, 56, 56, 128]`.)
    """
    if y.dtype == bias.dtype:
        return y + bias
    return _add_bias_mixed(y, bias)


@jax.custom_vjp
def _add_bias_mixed(y, bias):
    return y + bias.astype(y.dtype)


def _add_bias_mixed_fwd(y, bias):
    return _add_bias_mixed(y, bias), bias


def _add_bias_mixed_bwd(bias, g):
    lead = g.ndim - bias.ndim
    db = jnp.sum(g, axis=tuple(range(lead)), dtype=jnp.float32)
    inner = tuple(i for i, d in enumerate(bias.shape) if d == 1 and db.shape[i] != 1)
    if inner:
        db = jnp.sum(db, axis=inner, keepdims=True)
    return g, db.astype(bias.dtype)


_add_bias_mixed.defvjp(_add_bias_mixed_fwd, _add_bias_mixed_bwd)


def gelu(x: jax.Array, approximate: bool) -> jax.Array:
    return jax.nn.gelu(x, approximate=True) if approximate else gelu_exact(x)


class Linear(nnx.Module):
    """y = x @ W + b with logical names on W `[in, out]`."""

    def __init__(
        self,
        din: int,
        dout: int,
        *,
        axes: Axes = (None, None),
        use_bias: bool = True,
        dtype=jnp.float32,
        kernel_init=xavier_uniform,
        rngs: nnx.Rngs,
    ):
        self.kernel = param(rngs, kernel_init, (din, dout), axes)
        self.bias = param(rngs, zeros, (dout,), (axes[1],)) if use_bias else None
        self.dtype = dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        y = dense(x.astype(self.dtype), self.kernel[...].astype(self.dtype))
        if self.bias is not None:
            y = add_bias(y, self.bias[...])
        return y


class LayerNorm(nnx.Module):
    """LayerNorm with affine scale/bias, eps 1e-5 (torch default), statistics in float32."""

    def __init__(
        self, dim: int, *, axis_name: str | None = "embed", eps: float = 1e-5, dtype=jnp.float32, rngs: nnx.Rngs
    ):
        self.scale = param(rngs, nnx.initializers.ones_init(), (dim,), (axis_name,))
        self.bias = param(rngs, zeros, (dim,), (axis_name,))
        self.eps = eps
        self.dtype = dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        return layer_norm(x, self.scale[...], self.bias[...], self.eps).astype(self.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    """float32 `(x - mean) / sqrt(var + eps) * scale + bias` over the last dim, with the textbook backward.

    Autodiff of the forward differentiates the mean and the variance as separate reductions (five passes over the
    activation per LayerNorm); the closed form `r (g' - mean(g') - x̂ mean(g' x̂))`, g' = g·scale, needs two.
    """
    return _layer_norm_stats(x, eps, barrier=False)[0] * scale + bias


def _layer_norm_stats(x, eps, *, barrier: bool):
    """(x̂ in float32, mean, rstd) over the last dim.

    Under differentiation the per-token statistics pass through `optimization_barrier`: without it XLA:CPU fuses
    their broadcast into the reduction's library kernel, which then writes the statistic at the activation's full
    size (`rstd` as a `[b, 56, 56, 32]` map at DaViT's first stage) and materializes x - mean and x̂ besides for the
    backward; with it the reductions write `[..., 1]` and each consumer recomputes x̂ in its own fusion. Inference
    keeps the fused form (there the barrier made batch-1 sampling ~14 % slower).
    """
    bar = jax.lax.optimization_barrier if barrier else (lambda v: v)
    x32 = x.astype(jnp.float32)
    mean = bar(jnp.mean(x32, axis=-1, keepdims=True))
    rstd = bar(jax.lax.rsqrt(jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True) + eps))
    return (x32 - mean) * rstd, mean, rstd


def _layer_norm_fwd(x, scale, bias, eps):
    xhat, mean, rstd = _layer_norm_stats(x, eps, barrier=True)
    return xhat * scale + bias, (x, mean, rstd, scale)


def _layer_norm_bwd(eps, res, g):
    x, mean, rstd, scale = res
    xhat = (x.astype(jnp.float32) - mean) * rstd
    lead = tuple(range(g.ndim - 1))
    gs = g * scale
    a, b = jnp.mean(gs, axis=-1, keepdims=True), jnp.mean(gs * xhat, axis=-1, keepdims=True)
    a, b = jax.lax.optimization_barrier((a, b))  # as in the forward: the two means stay `[..., 1]`
    dx = rstd * (gs - a - xhat * b)
    return dx.astype(x.dtype), jnp.sum(g * xhat, axis=lead), jnp.sum(g, axis=lead)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def group_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, groups: int, eps: float) -> jax.Array:
    """float32 GroupNorm of NHWC `x` over (h, w, the channels of each group), with the closed-form backward.

    Statistics go through per-channel sums over the positions first (`[b, c]`), then over the channels of a
    group: XLA:CPU reduces the `[b, hw, groups, c/groups]` view (axes 1 and 3) far slower, and autodiff of the
    two-moment forward costs several more passes. Same numbers either way (tests/test_conv_encoder.py).
    """
    return _group_norm_fwd(x, scale, bias, groups, eps)[0]


def _group_mean(v: jax.Array, groups: int) -> jax.Array:
    """`[b, n, c]` -> the mean over positions and the channels of each group, per channel `[b, 1, c]`."""
    b, n, c = v.shape
    m = jnp.mean(jnp.sum(v, axis=1).reshape(b, groups, c // groups), axis=-1, keepdims=True) / n
    return jnp.broadcast_to(m, (b, groups, c // groups)).reshape(b, 1, c)


def _group_norm_fwd(x, scale, bias, groups, eps):
    b, h, w, c = x.shape
    v = x.astype(jnp.float32).reshape(b, h * w, c)
    mean = _group_mean(v, groups)
    rstd = jax.lax.rsqrt(_group_mean(jnp.square(v - mean), groups) + eps)
    y = ((v - mean) * rstd).reshape(x.shape) * scale + bias
    return y, (x, mean, rstd, scale)


def _group_norm_bwd(groups, eps, res, g):
    x, mean, rstd, scale = res
    b, h, w, c = x.shape
    xhat = (x.astype(jnp.float32).reshape(b, h * w, c) - mean) * rstd
    g32 = g.astype(jnp.float32)
    gs = (g32 * scale).reshape(xhat.shape)
    dx = rstd * (gs - _group_mean(gs, groups) - xhat * _group_mean(gs * xhat, groups))
    g_flat = g32.reshape(xhat.shape)
    return dx.reshape(x.shape).astype(x.dtype), jnp.sum(g_flat * xhat, axis=(0, 1)), jnp.sum(g_flat, axis=(0, 1))


group_norm.defvjp(_group_norm_fwd, _group_norm_bwd)


def im2col_conv(x: jax.Array, kernel: jax.Array, stride: int, padding) -> jax.Array:
    """NHWC convolution, kernel `[kh, kw, in, out]`, zero `padding` ((top, bottom), (left, right)), computed as one
    matmul over the kh·kw strided views of the padded map concatenated on channels (a reshape when the kernel
    tiles the map: stride = kernel, no overlap). The same sums as `lax.conv_general_dilated`; the callers choose it
    on XLA:CPU, whose convolution kernels and above all their gradients run these shapes slowly."""
    kh, kw, cin, cout = kernel.shape
    (pt, pb), (pl, pr) = padding
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    h, w = (xp.shape[1] - kh) // stride + 1, (xp.shape[2] - kw) // stride + 1
    if kh == kw == stride and xp.shape[1] == h * kh and xp.shape[2] == w * kw:  # patchify: no overlap, a reshape
        patches = xp.reshape(-1, h, kh, w, kw, cin).transpose(0, 1, 3, 2, 4, 5).reshape(-1, kh * kw * cin)
    else:
        views = [
            xp[:, i : i + stride * (h - 1) + 1 : stride, j : j + stride * (w - 1) + 1 : stride, :]
            for i in range(kh)
            for j in range(kw)
        ]
        patches = jnp.concatenate(views, axis=-1).reshape(-1, kh * kw * cin)  # (i, j, c) order = the kernel's
    return jnp.dot(patches, kernel.reshape(kh * kw * cin, cout)).reshape(x.shape[0], h, w, cout)


def dot_product_attention(q, k, v, *, dropout_rate: float, train: bool, rng, full_queries: int | None = None):
    """softmax(q k^T / sqrt(h)) v over `[b s n h]` tensors, fp32 softmax, no mask (as X-VLA).

    The heads are folded into the batch (`[b·n, s, h]`) for the two products: XLA:CPU's matmul library then gets
    one batch dim, and the products of both directions come out faster (fwd + bwd of one attention, same
    process: shape a's action transformer 5.54 → 5.16 ms, DaViT stage-0 windows 14.3 → 13.0, BART 2.92 → 2.33;
    at the 0.9B shapes 6–28 % faster). Not under a mesh that splits heads over "tensor": GSPMD gathers the merged
    dim there. `full_queries`: q holds the leading queries of a self-attention over that many (the dropout mask
    is theirs).
    """
    b, sq, n, h = q.shape
    sk = k.shape[1]
    folded = not _heads_may_be_sharded()
    fold = lambda t: t.transpose(0, 2, 1, 3).reshape(b * n, t.shape[1], h)
    if folded:
        logits = jnp.einsum("bqh,bkh->bqk", fold(q), fold(k)).reshape(b, n, sq, sk)
    else:
        logits = jnp.einsum("bqnh,bknh->bnqk", q, k)
    probs = jax.nn.softmax(logits.astype(jnp.float32) * (1.0 / math.sqrt(h)), axis=-1)
    full = None if full_queries is None else (b, n, full_queries, sk)
    probs = dropout(probs, dropout_rate, train=train, rng=rng, full_shape=full).astype(v.dtype)
    if not folded:
        return jnp.einsum("bnqk,bknh->bqnh", probs, v)
    o = jnp.einsum("bqk,bkh->bqh", probs.reshape(b * n, sq, sk), fold(v))
    return o.reshape(b, n, sq, h).transpose(0, 2, 1, 3)


class Attention(nnx.Module):
    """Multi-head self-attention with a fused qkv kernel `[d, 3, n, h]` and output kernel `[n, h, d]`.

    The fused layout keeps the reference's single `qkv` Linear (torch weight `[3d, d]`, split `(3, n, h)` on the
    output dim) while letting tensor parallelism shard whole heads.
    """

    def __init__(self, dim: int, num_heads: int, *, attn_dropout: float = 0.0, dtype=jnp.float32, rngs: nnx.Rngs):
        head_dim = dim // num_heads
        # xavier on the torch-shaped [3d, d] matrix: fan_in = d, fan_out = 3d.
        bound = math.sqrt(6.0 / (dim + 3 * dim))
        qkv_init = lambda key, shape, dt: jax.random.uniform(key, shape, dt, -bound, bound)
        self.qkv_kernel = param(rngs, qkv_init, (dim, 3, num_heads, head_dim), ("embed", None, "heads", "kv"))
        self.qkv_bias = param(rngs, zeros, (3, num_heads, head_dim), (None, "heads", "kv"))
        proj_bound = math.sqrt(6.0 / (2 * dim))
        proj_init = lambda key, shape, dt: jax.random.uniform(key, shape, dt, -proj_bound, proj_bound)
        self.out_kernel = param(rngs, proj_init, (num_heads, head_dim, dim), ("heads", "kv", "embed"))
        self.out_bias = param(rngs, zeros, (dim,), ("embed",))
        self.attn_dropout = attn_dropout
        self.dtype = dtype

    def __call__(self, x: jax.Array, *, train: bool = False, rng=None, queries: int | None = None) -> jax.Array:
        """Self-attention over x `[b s d]`; with `queries`, the outputs of the first `queries` tokens only (keys
        and values from all s), the same numbers as the full output's leading rows."""
        dt = self.dtype
        kernel, bias = self.qkv_kernel[...].astype(dt), self.qkv_bias[...]
        x = x.astype(dt)
        if queries is None:
            qkv = add_bias(dense(x, kernel), bias)  # [b s 3 n h]
            q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        else:
            q = add_bias(dense(x[:, :queries], kernel[:, 0]), bias[0])
            kv = add_bias(dense(x, kernel[:, 1:]), bias[1:])
            k, v = kv[:, :, 0], kv[:, :, 1]
        o = dot_product_attention(
            q,
            k,
            v,
            dropout_rate=self.attn_dropout,
            train=train,
            rng=rng,
            full_queries=None if queries is None else x.shape[1],
        )
        return add_bias(dense(o, self.out_kernel[...].astype(dt), 2), self.out_bias[...])


class Mlp(nnx.Module):
    """fc1 → GELU → dropout → fc2 → dropout."""

    def __init__(
        self,
        dim: int,
        hidden: int,
        *,
        dropout_rate: float = 0.0,
        approximate_gelu: bool = True,
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.fc1 = Linear(dim, hidden, axes=("embed", "mlp"), dtype=dtype, rngs=rngs)
        self.fc2 = Linear(hidden, dim, axes=("mlp", "embed"), dtype=dtype, rngs=rngs)
        self.dropout_rate = dropout_rate
        self.approximate_gelu = approximate_gelu

    def __call__(self, x: jax.Array, *, train: bool = False, rng=None, full_len: int | None = None) -> jax.Array:
        """`full_len`: x `[b t d]` holds the leading t tokens of a sequence of that length (dropout masks)."""
        r1, r2 = split_rng(rng, 2)
        full = lambda c: None if full_len is None else (x.shape[0], full_len, c)
        h = gelu(self.fc1(x), self.approximate_gelu)
        h = dropout(h, self.dropout_rate, train=train, rng=r1, full_shape=full(h.shape[-1]))
        y = self.fc2(h)
        return dropout(y, self.dropout_rate, train=train, rng=r2, full_shape=full(y.shape[-1]))


class PreLNBlock(nnx.Module):
    """x + attn(LN1 x), then x + mlp(LN2 x): the X-VLA policy block (tanh-GELU, dropout 0.1)."""

    def __init__(
        self, dim: int, num_heads: int, mlp_dim: int, *, dropout_rate: float = 0.0, dtype=jnp.float32, rngs: nnx.Rngs
    ):
        self.norm1 = LayerNorm(dim, dtype=dtype, rngs=rngs)
        self.attn = Attention(dim, num_heads, attn_dropout=dropout_rate, dtype=dtype, rngs=rngs)
        self.norm2 = LayerNorm(dim, dtype=dtype, rngs=rngs)
        self.mlp = Mlp(dim, mlp_dim, dropout_rate=dropout_rate, approximate_gelu=True, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, *, train: bool = False, rng=None, out_tokens: int | None = None) -> jax.Array:
        """x `[b s d]` -> `[b s d]`, or with `out_tokens` the first `out_tokens` tokens' outputs only: their
        queries, residuals and MLP (keys and values still from every token). The same numbers as the full
        output's leading rows (dropout included) for a fraction of the work when a caller keeps few tokens."""
        r1, r2 = split_rng(rng, 2)
        if out_tokens is None:
            x = x + self.attn(self.norm1(x), train=train, rng=r1)
            return x + self.mlp(self.norm2(x), train=train, rng=r2)
        s = x.shape[1]
        x = x[:, :out_tokens] + self.attn(self.norm1(x), train=train, rng=r1, queries=out_tokens)
        return x + self.mlp(self.norm2(x), train=train, rng=r2, full_len=s)


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 100.0) -> jax.Array:
    """Sinusoidal embedding of raw t in [0, 1]: `[cos(t f), sin(t f)]`, f = exp(-ln(max_period) i / half).

    Matches the reference (`transformer.py` timestep_embedding): cos first, max_period 100, t not scaled.
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


def stacked(make_module, depth: int, rngs: nnx.Rngs):
    """`depth` modules from `make_module(rngs)` with parameters stacked on a leading "layers" axis."""

    @nnx.split_rngs(splits=depth)
    @nnx.vmap(in_axes=0, out_axes=0, transform_metadata={nnx.PARTITION_NAME: "layers"})
    def create(r):
        return make_module(r)

    return create(rngs)


class StackedBlocks(nnx.Module):
    """`depth` identical blocks with parameters stacked on a leading "layers" axis, applied by `scan_layers`.

    The one implementation of repeated layers (action transformer blocks, BART layers, DaViT units). `layer_args`
    are per-layer constants passed as the block's second argument (DaViT's drop-path rates); `remat` recomputes
    each block's activations in the backward pass.
    """

    def __init__(self, make_block, depth: int, *, remat: bool = False, layer_args=None, rngs: nnx.Rngs):
        self.blocks = stacked(make_block, depth, rngs)
        self.depth = depth
        self.remat = remat
        if layer_args is not None and len(layer_args) != depth:
            raise ValueError(f"StackedBlocks: {len(layer_args)} layer_args for depth {depth}")
        self.layer_args = None if layer_args is None else tuple(tuple(float(v) for v in a) for a in layer_args)

    def __call__(
        self, x: jax.Array, *, train: bool = False, rng=None, constrain=None, out_tokens: int | None = None
    ) -> jax.Array:
        """x `[b s d]` through every layer. `out_tokens`: the caller keeps only the first `out_tokens` tokens of
        the output, which is then `[b out_tokens d]`; where the layers run unrolled the last block computes only
        those (`PreLNBlock(out_tokens=)`), a scanned stack runs one body for every layer and slices."""
        graphdef, state = nnx.split(self.blocks)
        keys = derive_keys(rng, self.depth) if (train and rng is not None) else None
        args = None if self.layer_args is None else jnp.asarray(self.layer_args, jnp.float32)
        presliced = (_presliced.get() or {}).get(id(self))

        def make_body(**block_kw):
            def body(h, xs):
                layer_state, arg, key = xs
                block = nnx.merge(graphdef, layer_state)
                if arg is None:
                    h = block(h, train=train, rng=key, **block_kw)
                else:
                    h = block(h, arg, train=train, rng=key, **block_kw)
                if constrain is not None:
                    h = constrain(h)
                return h, None

            return body

        body = make_body()
        last = body if out_tokens is None else make_body(out_tokens=out_tokens)
        if presliced is not None and keys is None:  # weights sliced once, outside the caller's loop: unrolled
            for i, layer_state in enumerate(presliced):
                x, _ = (last if i == self.depth - 1 else body)(
                    x, (layer_state, None if args is None else args[i], None)
                )
        else:
            if self.remat:
                body, last = (jax.checkpoint(f, prevent_cse=False) for f in (body, last))
            x = scan_layers(body, x, (state, args, keys), self.depth, last=last)
        return x if out_tokens is None else x[:, :out_tokens]


UNROLL_MAX_DEPTH = 4

# id(StackedBlocks) -> its per-layer weights, set by `layers_sliced_once` for the duration of a trace.
_presliced: contextvars.ContextVar[dict[int, list] | None] = contextvars.ContextVar("presliced_layers", default=None)


@contextlib.contextmanager
def layers_sliced_once(module: nnx.Module):
    """Inside: each `StackedBlocks` under `module` runs its layers unrolled on weights sliced here, once.

    For code that runs the module inside a loop (the sampler's denoise steps): XLA copies a static slice of a
    loop-invariant stacked weight at every iteration of a while loop (it does not hoist it; at the 8.9M-parameter
    shape, ~13 ms of copies per 10-step batch-1 chunk), and a scanned stack slices every layer at every step as
    well; sliced before the loop, each layer's weights enter the loop as they are. The numbers are the same. In
    eval only (a train-mode call, which has dropout keys, keeps the stacked path).
    """
    sliced = {}
    for _, m in nnx.iter_modules(module):
        if isinstance(m, StackedBlocks):
            state = nnx.split(m.blocks)[1]
            sliced[id(m)] = [jax.tree.map(lambda a, i=i: a[i], state) for i in range(m.depth)]
    token = _presliced.set({**(_presliced.get() or {}), **sliced})
    try:
        yield
    finally:
        _presliced.reset(token)


# Set by `unrolled_stacks` for the duration of a trace: deeper stacks run unrolled too.
_unroll_all: contextvars.ContextVar[bool] = contextvars.ContextVar("unroll_all_stacks", default=False)


@contextlib.contextmanager
def unrolled_stacks(enabled: bool = True):
    """Inside (when `enabled`): `scan_layers` runs stacks of any depth as a Python loop over per-layer slices that
    one custom-VJP split makes (`unstack_layers`), not as a `lax.scan`. Same numbers; no scan bookkeeping, about
    twice the compile time at the 0.9B shape (`transformer.unroll_layers`)."""
    token = _unroll_all.set(bool(enabled) or _unroll_all.get())
    try:
        yield
    finally:
        _unroll_all.reset(token)


def unstack_layers(xs, depth: int) -> list:
    """The `depth` per-layer trees of the stacked tree `xs`. The floating leaves go through one custom VJP whose
    backward stacks the layers' cotangents once: autodiff of `a[i]` would pad each layer's gradient to the whole
    stack and add the `depth` padded copies. Other leaves (dropout keys, integer tables) are sliced plainly."""
    leaves, tree = jax.tree.flatten(xs)
    floating = [k for k, a in enumerate(leaves) if jnp.issubdtype(a.dtype, jnp.floating)]

    @jax.custom_vjp
    def split(*arrays):
        return [[a[i] for a in arrays] for i in range(depth)]

    def split_fwd(*arrays):
        return split(*arrays), None

    def split_bwd(_, cts):
        return tuple(jnp.stack([cts[i][j] for i in range(depth)]) for j in range(len(cts[0])))

    split.defvjp(split_fwd, split_bwd)
    per_layer = split(*[leaves[k] for k in floating]) if floating else [[] for _ in range(depth)]
    out = []
    for i in range(depth):
        row = [a[i] for a in leaves]
        for j, k in enumerate(floating):
            row[k] = per_layer[i][j]
        out.append(jax.tree.unflatten(tree, row))
    return out


def scan_layers(body, x: jax.Array, xs, depth: int, last=None) -> jax.Array:
    """`body(x, xs[i]) -> (x, _)` over stacked layers: a Python loop up to `UNROLL_MAX_DEPTH` layers (or any depth
    inside `unrolled_stacks`), else `lax.scan`.

    A scan compiles one body whatever the depth (what 24 blocks need) but writes every residual of every
    iteration into stacked buffers for the backward pass, one dynamic-update-slice kernel each, and slices every
    layer's weights out of their stacks (forward and backward) and copies each layer's weight gradient into a
    zero-filled stack; for a few layers that bookkeeping costs more kernels, compile time and copies than the
    unrolled layers themselves. `last` replaces `body` for the final layer of the Python loop (a scan runs `body`
    throughout).
    """
    if depth > UNROLL_MAX_DEPTH and not _unroll_all.get():
        x, _ = jax.lax.scan(body, x, xs)
        return x
    if depth <= UNROLL_MAX_DEPTH:
        per_layer = [jax.tree.map(lambda a, i=i: a[i], xs) for i in range(depth)]
    else:
        per_layer = unstack_layers(xs, depth)
    for i, layer in enumerate(per_layer):
        x, _ = (last if (last is not None and i == depth - 1) else body)(x, layer)
    return x


def constrain(x: jax.Array, logical_axes: Axes) -> jax.Array:
    """Activation sharding hint by logical names; a no-op unless the caller set a mesh and logical rules.

    The trainer traces the model under `jax.set_mesh(mesh)` and `nnx.logical_axis_rules(rules)`; the model only
    names axes ("batch", "seq", "embed"), so it runs unchanged on one device.
    """
    from flax.core import spmd as _spmd

    rules = _spmd.get_logical_axis_rules()
    mesh = jax.sharding.get_abstract_mesh()
    if not rules or mesh is None or mesh.empty:
        return x
    table = dict(rules)
    spec = []
    for name in logical_axes:
        axes = table.get(name) if name is not None else None
        if axes is None:
            spec.append(None)
            continue
        axes = (axes,) if isinstance(axes, str) else tuple(axes)
        axes = tuple(a for a in axes if a in mesh.axis_names)
        spec.append(axes if len(axes) > 1 else (axes[0] if axes else None))
    return jax.lax.with_sharding_constraint(x, jax.sharding.PartitionSpec(*spec))
