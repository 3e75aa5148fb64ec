import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax.models import domain, layers


def test_timestep_embedding_matches_hand_computed_values():
    # dim 4 → half 2, freqs = exp(-ln(100) * [0, 1] / 2) = [1, 0.1]; cos first, then sin.
    emb = np.asarray(layers.timestep_embedding(jnp.array([0.5, 0.0]), 4))
    expected = np.array([[math.cos(0.5), math.cos(0.05), math.sin(0.5), math.sin(0.05)], [1.0, 1.0, 0.0, 0.0]])
    np.testing.assert_allclose(emb, expected, rtol=1e-6, atol=1e-7)


def test_timestep_embedding_reference_frequencies_at_dim_32():
    emb = np.asarray(layers.timestep_embedding(jnp.array([0.3]), 32))[0]
    freqs = np.exp(-np.log(100.0) * np.arange(16) / 16)
    np.testing.assert_allclose(emb[:16], np.cos(0.3 * freqs), rtol=1e-6)
    np.testing.assert_allclose(emb[16:], np.sin(0.3 * freqs), rtol=1e-5, atol=1e-7)
    assert abs(freqs[-1] - 100 ** (-15 / 16)) < 1e-9


def test_domain_aware_linear_picks_the_row_of_each_sample():
    with nnx.use_eager_sharding(False):
        lin = domain.DomainAwareLinear(5, 3, 4, rngs=nnx.Rngs(0))
    lin.bias[...] = jax.random.normal(jax.random.key(1), lin.bias.shape)
    x = np.random.default_rng(0).normal(size=(3, 2, 5)).astype(np.float32)
    ids = np.array([2, 0, 3], np.int32)
    y = np.asarray(lin(jnp.asarray(x), jnp.asarray(ids)))
    k, b = np.asarray(lin.kernel[...]), np.asarray(lin.bias[...])
    for i, d in enumerate(ids):
        np.testing.assert_allclose(y[i], x[i] @ k[d] + b[d], rtol=1e-5, atol=1e-6)


def test_domain_aware_linear_init_bound_is_xavier_on_the_flat_table():
    with nnx.use_eager_sharding(False):
        lin = domain.DomainAwareLinear(72, 1024, 30, rngs=nnx.Rngs(0))
    bound = math.sqrt(6 / (30 + 72 * 1024))
    k = np.asarray(lin.kernel[...])
    assert abs(bound - 0.00902) < 1e-4  # REFERENCE §1.2
    assert k.max() <= bound and k.min() >= -bound and k.max() > 0.95 * bound
    assert np.all(np.asarray(lin.bias[...]) == 0)


def test_dropout_is_identity_in_eval_and_needs_a_key_in_train():
    x = jnp.ones((4, 8))
    assert np.array_equal(np.asarray(layers.dropout(x, 0.5, train=False, rng=None)), np.ones((4, 8)))
    y = np.asarray(layers.dropout(x, 0.5, train=True, rng=jax.random.key(0)))
    assert set(np.unique(y)) <= {0.0, 2.0} and 0 < (y == 0).mean() < 1
    try:
        layers.dropout(x, 0.5, train=True, rng=None)
    except ValueError as e:
        assert "rng" in str(e)
    else:
        raise AssertionError("dropout without key in train mode must raise")


def test_stacked_blocks_scan_one_block_and_match_a_python_loop():
    with nnx.use_eager_sharding(False):
        stack = layers.StackedBlocks(lambda r: layers.PreLNBlock(16, 2, 32, rngs=r), 3, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(0), (2, 5, 16))
    y = stack(x)
    # Same result as applying each layer's slice in a Python loop.
    graphdef, state = nnx.split(stack.blocks)
    h = x
    for i in range(3):
        h = nnx.merge(graphdef, jax.tree.map(lambda a: a[i], state))(h)
    np.testing.assert_allclose(np.asarray(y), np.asarray(h), rtol=1e-5, atol=1e-5)
    # The jaxpr holds a single scan over the blocks, not three unrolled copies.
    jaxpr = jax.make_jaxpr(lambda a: stack(a))(x)
    assert sum(e.primitive.name == "scan" for e in jaxpr.jaxpr.eqns) == 1
    assert stack.blocks.attn.qkv_kernel.shape == (3, 16, 3, 2, 8)
