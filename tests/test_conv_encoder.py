"""The conv_text encoder: token shapes, masks, gradients into every parameter, and that it localizes."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from xvla_jax import sharding
from xvla_jax.models import config as _config
from xvla_jax.models import conv_encoder, encoders, layers, xvla
from xvla_jax.training import fake_data

ENC = {"kind": "conv_text", "channels": (8, 16), "strides": (2, 2), "keypoints": 4, "map_grid": 2, "output_dim": 32}


def _model_cfg(**enc):
    return _config.variant(
        "tiny",
        num_views=2,
        image_size=16,
        text_len=8,
        encoder=dict(ENC, **enc),
        transformer=dict(depth=1, max_len_seq=64, dropout=0.0),
    )


def test_token_counts_zeroed_missing_views_and_named_param_axes():
    cfg = _model_cfg()
    assert encoders.tokens_per_image(cfg.encoder, 16) == 1 + 4 + 4
    model = xvla.create(cfg)
    b = fake_data.make_batch(cfg, 2)
    mask = b.observation.image_mask.copy()
    mask[0, 1] = False  # a missing aux view gives zero tokens, as the other encoders
    both = jax.tree.map(lambda x, y: np.concatenate([x, y]), b.observation, b.observation.replace(image_mask=mask))
    vl, aux = nnx.jit(lambda m, o: m.encode_observation(o))(model, both)  # one compile (eager is slow on 2 cores)
    assert vl.shape == (4, 9 + 8, 32) and aux.shape == (4, 9, 32)
    np.testing.assert_allclose(np.asarray(vl[2:]), np.asarray(vl[:2]), atol=1e-6)  # main views unchanged
    aux2 = aux[2:]
    assert np.all(np.asarray(aux2[0]) == 0) and np.any(np.asarray(aux2[1]) != 0)
    keys = [
        k
        for path, _ in jax.tree_util.tree_leaves_with_path(nnx.state(model.encoder, nnx.Param).to_pure_dict())
        for k in path
    ]
    assert all(isinstance(k.key, str) for k in keys)  # no list indices: Orbax restores those as strings
    specs = sharding.logical_specs(nnx.state(model.encoder, nnx.Param))
    assert all(
        len(s) == len(p.shape) for s, p in zip(jax.tree.leaves(specs), jax.tree.leaves(nnx.state(model.encoder)))
    )


@pytest.mark.slow  # ~10 s on a loaded machine: a full loss + grad compile
def test_gradients_reach_every_encoder_parameter():
    cfg = _model_cfg()
    model = xvla.create(cfg)
    b = fake_data.make_batch(cfg, 2)
    graphdef, params = nnx.split(model, nnx.Param)

    def loss(p):
        return jnp.mean(nnx.merge(graphdef, p).compute_loss(jax.random.key(0), b)[0])

    grads = jax.jit(jax.grad(loss))(params)
    enc = jax.tree_util.tree_leaves_with_path(grads["encoder"])
    dead = [jax.tree_util.keystr(k) for k, g in enc if not np.any(np.asarray(g) != 0)]
    assert not dead, f"no gradient reaches {dead}"


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="channels"):
        conv_encoder.config_from_dict({"channels": (8, 16), "strides": (2,)})
    with pytest.raises(ValueError, match="map_grid"), nnx.use_eager_sharding(False):
        conv_encoder.Encoder(
            conv_encoder.ConvTextConfig(channels=(8,), strides=(2,), map_grid=3),
            image_size=16,
            text_len=4,
            rngs=nnx.Rngs(0),
        )


def test_kernels_set_each_convs_size_and_a_patchify_first_conv_keeps_the_map_size():
    with pytest.raises(ValueError, match="kernels"):
        conv_encoder.config_from_dict({"channels": (8, 16), "strides": (2, 2), "kernels": (4,)})
    assert conv_encoder.config_from_dict({"channels": (8, 16), "strides": (2, 2)}).kernels == (3, 3)
    cfg = conv_encoder.ConvTextConfig(channels=(8, 16), strides=(4, 2), kernels=(4, 3), map_grid=0)
    with nnx.use_eager_sharding(False):
        enc = conv_encoder.Encoder(cfg, image_size=32, text_len=4, rngs=nnx.Rngs(0))
    assert enc.conv0.kernel.shape == (4, 4, 3, 8) and enc.conv1.kernel.shape == (3, 3, 8, 16)
    f = enc.feature_map(jax.random.normal(jax.random.key(0), (2, 32, 32, 3)))
    assert f.shape == (2, 4, 4, 16) == (2, conv_encoder.feature_size(cfg, 32), conv_encoder.feature_size(cfg, 32), 16)


def test_relu_stem_is_nonnegative_and_unknown_activation_is_refused():
    with pytest.raises(ValueError, match="activation"):
        conv_encoder.config_from_dict({"activation": "swish"})
    with nnx.use_eager_sharding(False):
        enc = conv_encoder.Encoder(
            conv_encoder.ConvTextConfig(channels=(8,), strides=(2,), activation="relu"),
            image_size=16,
            text_len=4,
            rngs=nnx.Rngs(0),
        )
    f = enc.feature_map(jax.random.normal(jax.random.key(0), (2, 16, 16, 3)))
    assert float(jnp.min(f)) == 0.0 and float(jnp.max(f)) > 0.0  # GELU would give negatives


def test_text_depth_zero_has_no_text_blocks_and_no_empty_params():
    # zero-size stacked blocks cannot be checkpointed (Orbax: "Cannot save arrays with zero size")
    model = xvla.abstract(_model_cfg(text_depth=0))
    leaves = jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.Param).to_pure_dict())
    assert all(int(np.prod(v.shape)) > 0 for _, v in leaves)
    assert not any("'text'" in jax.tree_util.keystr(k) for k, _ in leaves)
    obs = fake_data.make_batch(_model_cfg(text_depth=0), 1).observation
    vl, _ = nnx.eval_shape(lambda m: m.encode_observation(obs), model)
    assert vl.shape[1] == conv_encoder.tokens_per_image(model.encoder.cfg, 16) + 8


def test_spatial_softmax_reads_coordinates():
    logits = jnp.full((1, 4, 5, 1), -1e4).at[0, 3, 1, 0].set(0.0)  # all mass at row 3 (bottom), column 1
    xy, f = conv_encoder.spatial_softmax(logits, jnp.arange(20.0).reshape(1, 4, 5, 1))
    np.testing.assert_allclose(np.asarray(xy[0, 0]), [-0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(f[0, 0]), [16.0])


def test_learns_where_a_dot_is():
    """Regress a bright dot's (x, y) from the keypoint tokens: the thing the patch ViT could not learn here."""
    cfg = conv_encoder.ConvTextConfig(channels=(8, 16), strides=(2, 1), keypoints=4, map_grid=0, output_dim=16)
    with nnx.use_eager_sharding(False):
        enc = conv_encoder.Encoder(cfg, image_size=16, text_len=1, rngs=nnx.Rngs(0))
    head = nnx.Linear(16 * 5, 2, rngs=nnx.Rngs(1))
    rng = np.random.default_rng(0)
    pos = rng.integers(1, 14, size=(32, 2))
    imgs = np.full((32, 16, 16, 3), -1.0, np.float32)
    for i, (r, c) in enumerate(pos):
        imgs[i, r : r + 2, c : c + 2] = 2.0
    target = jnp.asarray(pos / 14.0 * 2 - 1, jnp.float32)
    models = nnx.List([enc, head])
    opt = nnx.Optimizer(models, optax.adam(1e-2), wrt=nnx.Param)

    @nnx.jit
    def step(models, opt):
        def loss_fn(m):
            tok = m[0].image_tokens(jnp.asarray(imgs))
            return jnp.mean(jnp.square(m[1](tok.reshape(32, -1)) - target))

        loss, g = nnx.value_and_grad(loss_fn)(models)
        opt.update(models, g)
        return loss

    first = float(step(models, opt))
    for _ in range(100):
        last = float(step(models, opt))
    assert last < 0.1 * float(jnp.var(target)) and last < first / 10, (first, last)


@pytest.mark.parametrize(
    ("size", "kernel", "stride"), [(16, 3, 2), (15, 3, 2), (9, 3, 1), (12, 5, 3), (16, 4, 4), (18, 4, 4)]
)
def test_conv_im2col_and_xla_give_the_same_values_and_gradients(size, kernel, stride):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, size, size, 3)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(kernel, kernel, 3, 5)) * 0.3, jnp.float32)
    ct = jnp.asarray(rng.normal(size=(2, -(-size // stride), -(-size // stride), 5)), jnp.float32)

    def run(impl):
        f = lambda x, k: conv_encoder.conv2d(x, k, stride, impl)
        return jax.jit(f)(x, k), jax.jit(jax.grad(lambda x, k: jnp.sum(f(x, k) * ct), argnums=(0, 1)))(x, k)

    (y_col, g_col), (y_xla, g_xla) = run("im2col"), run("xla")
    assert y_col.shape == y_xla.shape == ct.shape
    np.testing.assert_allclose(np.asarray(y_col), np.asarray(y_xla), rtol=1e-5, atol=1e-5)
    for a, b in zip(g_col, g_xla):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="conv2d impl"):
        conv_encoder.conv2d(x, k, stride, "fft")


def test_group_norm_matches_the_textbook_formula_and_its_autodiff():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 6, 5, 8)) * 3 + 1, jnp.float32)
    scale, bias = (jnp.asarray(rng.normal(size=(8,)), jnp.float32) for _ in range(2))
    ct = jnp.asarray(rng.normal(size=x.shape), jnp.float32)

    def textbook(x, scale, bias):  # statistics over (h, w, the 2 channels of each of 4 groups)
        g = x.reshape(2, 6, 5, 4, 2)
        mean = jnp.mean(g, axis=(1, 2, 4), keepdims=True)
        var = jnp.mean(jnp.square(g - mean), axis=(1, 2, 4), keepdims=True)
        return ((g - mean) / jnp.sqrt(var + 1e-5)).reshape(x.shape) * scale + bias

    ours = lambda x, s, b: layers.group_norm(x, s, b, 4, 1e-5)
    np.testing.assert_allclose(np.asarray(ours(x, scale, bias)), np.asarray(textbook(x, scale, bias)), atol=2e-6)
    grads = [jax.grad(lambda *a, f=f: jnp.sum(f(*a) * ct), argnums=(0, 1, 2))(x, scale, bias) for f in (ours, textbook)]
    for a, b in zip(*grads):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
