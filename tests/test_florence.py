"""Florence-2 encoder: config, shapes, reference semantics and parameter counts (no torch needed).

Concrete tiny models are built as abstract shapes filled with numpy randoms: eager NNX init compiles every random
op per shape (~0.5 s each on the CI CPU), filling takes milliseconds.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from xvla_jax import pytree
from xvla_jax.models import config as _config
from xvla_jax.models import encoders, xvla
from xvla_jax.models.florence import config as fconfig
from xvla_jax.models.florence import davit
from xvla_jax.models.florence import encoder as fenc
from xvla_jax.training import fake_data


def _filled(make, seed=0):
    """Build `make()` abstractly, then fill every Param with N(0, 0.3) (LayerNorm scales 1 + N(0, 0.1))."""
    with nnx.use_eager_sharding(False):
        abstract = nnx.eval_shape(make)
    graphdef, state = nnx.split(abstract)
    rng = np.random.default_rng(seed)

    def fill(path, s):
        std = 0.1 if str(path[-1]) == "scale" else 0.3
        base = 1.0 if str(path[-1]) == "scale" else 0.0
        return jnp.asarray(base + std * rng.standard_normal(s.shape), jnp.float32)

    pure = nnx.to_pure_dict(state)
    pure = jax.tree_util.tree_map_with_path(lambda p, s: fill(pytree.path_keys(p), s), pure)
    nnx.replace_by_pure_dict(state, pure)
    return nnx.merge(graphdef, state)


# Forward tests use a 2-stage micro config: compile time, not FLOPs, dominates on the CI CPU.
MICRO = {
    "size": "tiny",
    "embed_dim": [16, 32],
    "depths": [1, 2],
    "num_heads": [2, 2],
    "num_groups": [2, 4],
    "patch_size": [7, 3],
    "patch_stride": [4, 2],
    "patch_padding": [3, 1],
    "patch_prenorm": [False, True],
    "window_size": 3,
    "drop_path_rate": 0.5,
    "dropout": 0.1,
    "attention_dropout": 0.1,
}
IMG, TXT = 32, 8


@pytest.fixture(scope="module")
def tiny():
    cfg = fenc.config_from_dict(MICRO)
    return _filled(lambda: fenc.Encoder(cfg, image_size=IMG, text_len=TXT, rngs=nnx.Rngs(0)))


@pytest.fixture(scope="module")
def inputs():
    r = np.random.default_rng(1)
    img = jnp.asarray(r.standard_normal((2, 3, IMG, IMG, 3)), jnp.float32)
    ids = jnp.asarray(r.integers(0, 1024, (2, TXT)), jnp.int32)
    return img, ids


@jax.jit
def _eval(m, img, ids, mask):
    """encode(view 0) and encode_aux(views 1..) in eval mode."""
    return m.encode(img[:, 0], ids, mask[:, 0]), m.encode_aux(img[:, 1:], mask[:, 1:])


# -- config --------------------------------------------------------------------------------------------------------


def test_florence_sizes_token_grids_and_config_errors():
    large = fenc.config_from_dict({"size": "large"})
    assert large.embed_dim == (256, 512, 1024, 2048) and large.depths == (1, 1, 9, 1)
    assert large.num_heads == large.num_groups == (8, 16, 32, 64) and large.window_size == 12
    assert (large.d_model, large.encoder_layers, large.vocab_size, large.output_dim) == (1024, 12, 51289, 1024)
    assert fconfig.stage_grids(large, 224) == [(56, 56), (28, 28), (14, 14), (7, 7)]
    assert fenc.tokens_per_image(large, 224) == 50
    assert fenc.tokens_per_image(large, (224, 320)) == 1 + 7 * 10
    assert fenc.config_from_dict({"size": "tiny", "window_size": 5}).window_size == 5
    assert fenc.config_from_dict(
        {
            "embed_dim": [8, 16],
            "depths": [1, 1],
            "num_heads": [1, 2],
            "num_groups": [1, 2],
            "patch_size": [7, 3],
            "patch_stride": [4, 2],
            "patch_padding": [3, 1],
            "patch_prenorm": [0, 1],
            "projection_dim": 8,
            "d_model": 8,
            "encoder_attention_heads": 2,
        }
    ).patch_prenorm == (False, True)
    with pytest.raises(ValueError, match="unknown keys \\['windw'\\]"):
        fenc.config_from_dict({"size": "tiny", "windw": 3})
    with pytest.raises(ValueError, match="unknown florence2 size 'huge'"):
        fenc.config_from_dict({"size": "huge"})
    with pytest.raises(ValueError, match="projection_dim=16 must equal d_model=32"):
        fenc.config_from_dict({"size": "tiny", "projection_dim": 16})
    with pytest.raises(ValueError, match="depths has 3 entries"):
        fenc.config_from_dict({"size": "tiny", "depths": [1, 1, 1]})
    # registry dispatch (models/encoders.py)
    assert encoders.output_dim({"kind": "florence2", "size": "large"}) == 1024
    assert encoders.tokens_per_image({"kind": "florence2", "size": "large"}, 224) == 50


def test_drop_path_rates_are_linspace_over_sub_blocks():
    cfg = fenc.config_from_dict({"size": "large"})
    rates = fconfig.drop_path_rates(cfg)
    flat = [r for stage in rates for unit in stage for r in unit]
    np.testing.assert_allclose(flat, np.linspace(0, 0.1, 24), atol=1e-12)
    assert [len(s) for s in rates] == [1, 1, 9, 1]


def test_too_small_position_tables_are_refused():
    for key, value, match in (
        ("image_pos_max", 3, "4x4 final grid, larger than the image position table"),
        ("max_position_embeddings", 20, "17 image \\+ 8 text tokens exceed"),
    ):
        cfg = fenc.config_from_dict({**MICRO, key: value})
        with pytest.raises(ValueError, match=match), nnx.use_eager_sharding(False):
            nnx.eval_shape(lambda c=cfg: fenc.Encoder(c, image_size=IMG, text_len=TXT, rngs=nnx.Rngs(0)))


# -- parameters ----------------------------------------------------------------------------------------------------


def test_param_counts_large_match_reference():
    """Florence-2-large parameter counts per block (from its layer shapes), from abstract shapes (no memory)."""
    cfg = _config.variant("0.9b")
    model = xvla.abstract(cfg)
    c = xvla.param_counts(model, depth=3)
    m = lambda n: round(n / 1e6, 2)
    convs = sum(c[f"encoder.vision.embed{i}"] for i in range(4))
    blocks = sum(c[f"encoder.vision.stage{i}"] for i in range(4))
    assert (m(convs), m(blocks), m(c["encoder.vision"])) == (24.82, 335.81, 360.63)
    assert m(c["encoder.image_projection"] + c["encoder.image_proj_norm"]) == 2.10
    assert c["encoder.image_pos_row"] + c["encoder.image_pos_col"] == 2 * 50 * 1024
    assert c["encoder.text.embed_tokens"] == 51289 * 1024
    assert c["encoder.text.embed_positions"] == 4098 * 1024
    assert c["encoder.text.layers"] == 12 * 12_596_224
    assert m(c["encoder.text.layers"] + c["encoder.text.layernorm_embedding"]) == 151.16
    assert round(c["encoder"] / 1e6, 1) == 570.7
    assert round(c["transformer"] / 1e6, 2) == 308.78
    assert round(c["total"] / 1e6, 1) == 879.5


def test_every_param_has_logical_axes_and_scans_are_stacked():
    cfg = fenc.config_from_dict({"size": "large"})
    with nnx.use_eager_sharding(False):
        enc = nnx.eval_shape(lambda: fenc.Encoder(cfg, image_size=224, text_len=50, rngs=nnx.Rngs(0)))
    allowed = {"embed", "mlp", "heads", "kv", "vocab", "layers", None}
    n = 0
    for path, var in nnx.to_flat_state(nnx.state(enc, nnx.Param)):
        axes = var.get_metadata().get("out_sharding")
        assert axes is not None and len(axes) == len(var.shape), (path, axes, var.shape)
        assert set(axes) <= allowed, (path, axes)
        n += 1
    assert n > 30
    qkv = enc.vision.stage2.blocks.spatial.attn.attn.qkv_kernel
    assert qkv.shape == (9, 1024, 3, 32, 32)
    assert qkv.get_metadata()["out_sharding"] == ("layers", "embed", None, "heads", "kv")
    assert enc.text.layers.blocks.fc1.kernel.shape == (12, 1024, 4096)
    assert enc.vision.stage2.blocks.channel.conv1.kernel.shape == (9, 3, 3, 1, 1024)


# -- forward semantics ---------------------------------------------------------------------------------------------


def test_encode_shapes_masks_and_zeroed_views(tiny, inputs):
    img, ids = inputs
    n = tiny.tokens_per_image
    assert n == fenc.tokens_per_image(tiny.cfg, IMG) == 1 + 4 * 4 and tiny.output_dim == 32
    mask = jnp.array([[True, True, False], [False, False, True]])
    out, aux = _eval(tiny, img, ids, mask)
    assert out.shape == (2, n + TXT, 32) and out.dtype == jnp.float32 and np.isfinite(np.asarray(out)).all()
    assert aux.shape == (2, 2 * n, 32)
    np.testing.assert_array_equal(np.asarray(aux[0, n:]), 0.0)
    np.testing.assert_array_equal(np.asarray(aux[1, :n]), 0.0)
    assert np.abs(np.asarray(aux[0, :n])).min(axis=-1).max() > 0
    # Masked views: their pixels do not matter (zero tokens); valid views are unaffected by the others' masks.
    out2, aux2 = _eval(tiny, img.at[1, 0].set(7.0).at[0, 2].set(-3.0), ids, mask)
    np.testing.assert_allclose(np.asarray(out2), np.asarray(out), atol=1e-6)
    np.testing.assert_allclose(np.asarray(aux2), np.asarray(aux), atol=1e-6)
    assert not np.allclose(np.asarray(out[0]), np.asarray(out[1]))


def test_projection_head_matches_numpy(tiny):
    """2-D position (concat column_emb[w], row_emb[h]), +1 on odd channels, [mean | cells], x @ P, LayerNorm."""
    r = np.random.default_rng(2)
    h, w, c = 2, 3, tiny.cfg.vision_dim
    feats = r.standard_normal((1, h, w, c)).astype(np.float32)
    col, row = np.asarray(tiny.image_pos_col[...]), np.asarray(tiny.image_pos_row[...])
    x = feats[0].copy()
    for i in range(h):
        for j in range(w):
            x[i, j] += np.concatenate([col[j], row[i]])
    x = x.reshape(h * w, c) + (np.arange(c) % 2)
    x = np.concatenate([x.mean(0, keepdims=True), x]) @ np.asarray(tiny.image_projection[...])
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    ref = (x - mu) / np.sqrt(var + 1e-5) * np.asarray(tiny.image_proj_norm.scale[...]) + np.asarray(
        tiny.image_proj_norm.bias[...]
    )
    np.testing.assert_allclose(np.asarray(tiny.project(jnp.asarray(feats))[0]), ref, rtol=1e-4, atol=1e-4)


def test_window_attention_pads_with_zeros_without_mask():
    """5x4 map, window 3: the pad cells (zeros) are attended to, as the reference does."""
    c = 16
    layer = _filled(lambda: davit.WindowAttention(c, 2, 3, dtype=jnp.float32, rngs=nnx.Rngs(0)))
    x = np.random.default_rng(3).standard_normal((1, 5, 4, c)).astype(np.float32)
    # Manual: zero-pad to 6x6, attend within each 3x3 window (9 tokens incl. pads), crop.
    xp = np.zeros((6, 6, c), np.float32)
    xp[:5, :4] = x[0]
    windows = xp.reshape(2, 3, 2, 3, c).transpose(0, 2, 1, 3, 4).reshape(4, 9, c)
    y, win = jax.jit(lambda m, a, w: (m(a), m.attn(w)))(layer, jnp.asarray(x), jnp.asarray(windows))
    y = np.asarray(y)
    ref = np.asarray(win).reshape(2, 2, 3, 3, c).transpose(0, 2, 1, 3, 4).reshape(6, 6, c)[None]
    np.testing.assert_allclose(y, ref[:, :5, :4], rtol=1e-4, atol=1e-5)
    # Masking the pads would change the cells of the partial windows.
    assert np.abs(y[0, 4, 0]).sum() > 0
    # An exactly tiled 6x6 map takes the partition-first path: the same numbers as the padded path gives.
    x6 = np.random.default_rng(4).standard_normal((2, 6, 6, c)).astype(np.float32)
    windows6 = x6.reshape(2, 2, 3, 2, 3, c).transpose(0, 1, 3, 2, 4, 5).reshape(8, 9, c)
    y6, win6 = jax.jit(lambda m, a, w: (m(a), m.attn(w)))(layer, jnp.asarray(x6), jnp.asarray(windows6))
    ref6 = np.asarray(win6).reshape(2, 2, 2, 3, 3, c).transpose(0, 1, 3, 2, 4, 5).reshape(2, 6, 6, c)
    np.testing.assert_allclose(np.asarray(y6), ref6, rtol=1e-4, atol=1e-5)


def test_channel_attention_matches_numpy():
    layer = _filled(lambda: davit.ChannelAttention(8, 2, dtype=jnp.float32, rngs=nnx.Rngs(0)))
    x = np.random.default_rng(4).standard_normal((1, 2, 3, 8)).astype(np.float32)
    n = 6
    t = x.reshape(n, 8)
    qkv = np.einsum("sd,dcgk->scgk", t, np.asarray(layer.qkv_kernel[...])) + np.asarray(layer.qkv_bias[...])
    out = np.zeros((n, 2, 4), np.float32)
    for g in range(2):
        q, k, v = qkv[:, 0, g] * n**-0.5, qkv[:, 1, g], qkv[:, 2, g]  # [n, 4]
        a = q.T @ k
        a = np.exp(a - a.max(-1, keepdims=True))
        a /= a.sum(-1, keepdims=True)
        out[:, g] = (a @ v.T).T
    ref = np.einsum("sgi,gid->sd", out, np.asarray(layer.out_kernel[...])) + np.asarray(layer.out_bias[...])
    np.testing.assert_allclose(np.asarray(layer(jnp.asarray(x))).reshape(n, 8), ref, rtol=1e-4, atol=1e-5)


def test_bart_positions_offset_and_post_ln(tiny):
    """Encoder input = embeds + embed_positions[2:2+s] → layernorm_embedding; post-LN layers, no final LN."""

    @jax.jit
    def both(text, x):
        h0 = text.layernorm_embedding(x + text.embed_positions[2:6])
        graphdef, st = nnx.split(text.layers.blocks)
        for i in range(2):
            layer = nnx.merge(graphdef, jax.tree.map(lambda a, i=i: a[i], st))
            a = layer.self_attn_layer_norm(h0 + layer.self_attn(h0))
            h0 = layer.final_layer_norm(a + layer.fc2(jax.nn.gelu(layer.fc1(a), approximate=False)))
        return h0, text(x)

    ref, got = both(tiny.text, jnp.asarray(np.random.default_rng(5).standard_normal((1, 4, 32)), jnp.float32))
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-4)


def test_train_mode_is_stochastic_and_needs_an_rng(tiny, inputs):
    img, ids = inputs
    mask = jnp.ones((2, 3), bool)
    train = jax.jit(lambda m, k: m.encode(img[:, 0], ids, mask[:, 0], train=True, rng=k))
    a, b = train(tiny, jax.random.key(1)), train(tiny, jax.random.key(2))
    ev, _ = _eval(tiny, img, ids, mask)
    assert a.shape == ev.shape and not np.allclose(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a), np.asarray(ev))
    with pytest.raises(ValueError, match="needs an rng"):
        jax.eval_shape(lambda m: m.encode_aux(img[:, 1:], mask[:, 1:], train=True), tiny)
    with pytest.raises(ValueError, match="dropout in train mode needs an rng"):
        jax.eval_shape(lambda m: m.text(jnp.zeros((1, 4, 32)), train=True), tiny)


def test_drop_path_scales_survivors():
    x = jnp.ones((4000, 2))
    y = np.asarray(davit.drop_path(x, 0.25, train=True, rng=jax.random.key(0)))
    kept = y[:, 0] > 0
    assert math.isclose(kept.mean(), 0.75, abs_tol=0.03)
    np.testing.assert_allclose(y[kept], 1 / 0.75, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(davit.drop_path(x, 0.25, train=False, rng=jax.random.key(0))), 1.0)


def test_bart_refuses_too_long_input(tiny):
    with pytest.raises(ValueError, match="exceeds max_position_embeddings=256"):
        tiny.text(jnp.zeros((1, 257, 32)))


def test_bfloat16_compute_gives_bf16_tokens_and_keeps_float32_params(inputs):
    img, ids = inputs
    cfg = fenc.config_from_dict(MICRO)
    with nnx.use_eager_sharding(False):
        enc = nnx.eval_shape(
            lambda: fenc.Encoder(cfg, image_size=IMG, text_len=TXT, dtype=jnp.bfloat16, rngs=nnx.Rngs(0))
        )
    out = jax.eval_shape(lambda m: m.encode(img[:, 0], ids, jnp.array([True, True])), enc)
    aux = jax.eval_shape(lambda m: m.encode_aux(img[:, 1:], jnp.ones((2, 2), bool)), enc)
    assert out.dtype == aux.dtype == jnp.bfloat16 and out.shape == (2, 17 + TXT, 32)
    assert enc.text.embed_tokens.dtype == jnp.float32  # parameters stay float32


def test_xvla_with_florence_encoder_traces_loss_and_sampling_shapes():
    """The policy with the Florence-2 encoder: loss and sampling trace with the right shapes (no compile)."""
    cfg = _config.variant("tiny", encoder={"kind": "florence2", "size": "tiny"})
    model = xvla.abstract(cfg)
    assert model.encoder.tokens_per_image == 2 and cfg.transformer.vl_dim == 32
    batch = fake_data.make_batch(cfg, 2)
    loss, _ = jax.eval_shape(lambda m: m.compute_loss(jax.random.key(0), batch, train=True), model)
    assert loss.shape == (2,)
    acts = jax.eval_shape(lambda m: m.sample_actions(jax.random.key(0), batch.observation, num_steps=2), model)
    assert acts.shape == (2, cfg.transformer.num_actions, 20)


@pytest.mark.slow  # ~20 s: two encoder-gradient compiles
def test_remat_gives_the_same_values_and_gradients(inputs):
    img, ids = inputs
    cfg = fenc.config_from_dict(MICRO)
    plain = _filled(lambda: fenc.Encoder(cfg, image_size=IMG, text_len=TXT, rngs=nnx.Rngs(0)))
    remat = _filled(lambda: fenc.Encoder(cfg, image_size=IMG, text_len=TXT, remat=True, rngs=nnx.Rngs(0)))
    mask = jnp.ones((2,), bool)
    grads = []
    for m in (plain, remat):
        graphdef, state = nnx.split(m)

        def f(s, graphdef=graphdef):
            out = nnx.merge(graphdef, s).encode(img[:, 0], ids, mask, train=True, rng=jax.random.key(0))
            return jnp.sum(out**2)

        grads.append(jax.jit(jax.value_and_grad(f))(state))
    np.testing.assert_allclose(float(grads[0][0]), float(grads[1][0]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(grads[0][1]), jax.tree.leaves(grads[1][1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-4)  # recompute reorders sums
    assert remat.vision.stage1.remat and not plain.vision.stage1.remat


@pytest.mark.parametrize("padding", [0, 1, 2])
def test_depthwise_conv_paths_agree_in_value_and_gradient(padding):
    """The CPU formulation (shifted multiply-adds) and XLA's grouped convolution compute the same conv."""
    x = jax.random.normal(jax.random.key(0), (2, 9, 11, 6))
    k = jax.random.normal(jax.random.key(1), (3, 3, 1, 6))
    outs = {}
    for impl in davit.DEPTHWISE_IMPLS:

        def f(x, k, impl=impl):
            return davit.depthwise_conv(x, k, padding, impl=impl)

        y = f(x, k)
        g = jax.grad(lambda x, k: jnp.sum(jnp.sin(f(x, k))), argnums=(0, 1))(x, k)
        outs[impl] = (y, *g)
    assert outs["shifted"][0].shape == (2, 9 + 2 * padding - 2, 11 + 2 * padding - 2, 6)
    for a, b in zip(outs["shifted"], outs["xla"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="impl='nope'"):
        davit.depthwise_conv(x, k, padding, impl="nope")


@pytest.mark.parametrize(
    ("hw", "kernel", "stride", "padding", "cin"),
    [((9, 11), 3, 2, 1, 32), ((8, 8), 2, 2, 0, 32), ((13, 10), 7, 4, 3, 3), ((6, 7), 3, 1, 1, 40)],
)
def test_dense_conv_paths_agree_and_the_cpu_picks_im2col_for_wide_inputs_only(hw, kernel, stride, padding, cin):
    """im2col (one matmul over the strided views) and XLA's convolution compute the same conv and gradients, and
    on CPU "auto" takes im2col for the stage patch embeddings (>= 32 input channels) but not for the RGB stem."""
    x = jax.random.normal(jax.random.key(0), (2, *hw, cin))
    k = 0.1 * jax.random.normal(jax.random.key(1), (kernel, kernel, cin, 16))
    outs = {}
    for impl in davit.DENSE_CONV_IMPLS:

        def f(x, k, impl=impl):
            return davit.dense_conv(x, k, stride, padding, impl=impl)

        y = f(x, k)
        g = jax.grad(lambda x, k: jnp.sum(jnp.sin(f(x, k))), argnums=(0, 1))(x, k)
        outs[impl] = (y, *g)
    for a, b in zip(outs["im2col"], outs["xla"], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4, rtol=1e-4)
    jaxpr = str(jax.make_jaxpr(lambda x, k: davit.dense_conv(x, k, stride, padding))(x, k))
    uses_conv = "conv_general_dilated" in jaxpr
    assert uses_conv == (cin < davit.IM2COL_MIN_CHANNELS)  # this suite runs on the CPU backend
    with pytest.raises(ValueError, match="impl='nope'"):
        davit.dense_conv(x, k, stride, padding, impl="nope")
