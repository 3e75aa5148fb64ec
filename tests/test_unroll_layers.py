"""`transformer.unroll_layers`: stacks deeper than 4 layers run unrolled over one custom-VJP split of their
weights instead of a `lax.scan`; the numbers are the scan's."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax.models import config as mconfig
from xvla_jax.models import layers, xvla
from xvla_jax.training import fake_data


def test_unstack_layers_gives_each_layer_and_stacks_the_gradients_once():
    w = jax.random.normal(jax.random.key(0), (5, 3, 4))
    keys = jax.random.split(jax.random.key(1), 5)  # a non-float leaf rides along, sliced plainly

    per = layers.unstack_layers({"w": w, "k": keys}, 5)
    for i, p in enumerate(per):
        assert jnp.array_equal(jax.random.key_data(p["k"]), jax.random.key_data(keys[i]))
        assert jnp.array_equal(p["w"], w[i])

    def f(w):
        per = layers.unstack_layers({"w": w, "k": keys}, 5)
        return sum(jnp.sum(jnp.sin(p["w"]) * (i + 1)) for i, p in enumerate(per))

    def g(w):
        return sum(jnp.sum(jnp.sin(w[i]) * (i + 1)) for i in range(5))

    np.testing.assert_allclose(f(w), g(w), rtol=1e-6)
    np.testing.assert_allclose(jax.grad(f)(w), jax.grad(g)(w), rtol=1e-6)
    jaxpr = str(jax.make_jaxpr(jax.grad(f))(w))
    assert " pad[" not in jaxpr and (" stack[" in jaxpr or " concatenate[" in jaxpr)  # one stack, no padded layers


def _loss_and_grads(unroll: bool, params, batch):
    cfg = mconfig.variant("tiny", transformer={"depth": 6, "unroll_layers": unroll})
    graphdef = nnx.graphdef(xvla.abstract(cfg))

    def loss(p):
        per_sample, _ = nnx.merge(graphdef, p).compute_loss(jax.random.key(3), batch, train=True)
        return jnp.mean(per_sample)

    fn = jax.value_and_grad(loss)
    return jax.jit(fn)(params), str(jax.make_jaxpr(fn)(params))


def test_unrolled_stacks_match_the_scan_in_loss_and_gradients():
    cfg = mconfig.variant("tiny", transformer={"depth": 6})
    params = nnx.state(xvla.create(cfg, seed=0), nnx.Param)
    batch = jax.tree.map(jnp.asarray, fake_data.make_batch(cfg, 2, 0, 0, num_domains=cfg.transformer.num_domains))
    (loss_scan, g_scan), jaxpr_scan = _loss_and_grads(False, params, batch)
    (loss_unrolled, g_unrolled), jaxpr_unrolled = _loss_and_grads(True, params, batch)
    assert " scan[" in jaxpr_scan and " scan[" not in jaxpr_unrolled  # the depth-6 transformer: scanned vs not
    np.testing.assert_allclose(float(loss_unrolled), float(loss_scan), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g_unrolled), jax.tree.leaves(g_scan), strict=True):
        b = np.asarray(b)  # the unrolled layers sum in another order: float32 rounding, scaled to the leaf
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-5 * max(float(np.abs(b).max()), 1e-3))
