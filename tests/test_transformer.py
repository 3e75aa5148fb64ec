import contextlib
import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from xvla_jax.models import config, layers, transformer, xvla
from xvla_jax.training import fake_data

TINY = config.TransformerConfig(
    hidden_size=16, depth=2, num_heads=2, num_domains=3, len_soft_prompts=4, max_len_seq=64, vl_dim=8, num_actions=5
)


def _make(cfg=TINY):
    with nnx.use_eager_sharding(False):
        return transformer.SoftPromptedTransformer(cfg, rngs=nnx.Rngs(0))


def _inputs(cfg, b=2, s_vl=6, s_aux=4, seed=0):
    r = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(r.normal(size=s).astype(np.float32))
    return dict(
        domain_id=jnp.asarray([2, 0][:b], jnp.int32),
        vlm_features=f(b, s_vl, cfg.vl_dim),
        aux_visual_inputs=f(b, s_aux, cfg.vl_dim),
        noisy_action=f(b, cfg.num_actions, cfg.dim_action),
        proprio=f(b, cfg.dim_proprio),
        t=jnp.asarray([0.25, 0.75][:b]),
    )


def test_token_order_positional_embedding_and_prompts(monkeypatch):
    """Blocks see [action | vl | aux] + pos_emb, then the domain's prompts with no positional embedding."""
    cfg = TINY
    model = _make()
    inp = _inputs(cfg)
    seen = {}

    def capture(self, x, **kw):
        seen["x"] = np.asarray(x)
        return x

    monkeypatch.setattr(layers.StackedBlocks, "__call__", capture)
    model(**inp)
    x = seen["x"]
    t, s_vl, s_aux, p = cfg.num_actions, 6, 4, cfg.len_soft_prompts
    assert x.shape == (2, t + s_vl + s_aux + p, cfg.hidden_size)
    pos = np.asarray(model.pos_emb[...])
    ids = np.asarray(inp["domain_id"])
    # Action tokens: encoder input order is [noisy action (20), proprio (20), time (32)].
    time_emb = np.asarray(layers.timestep_embedding(inp["t"], cfg.dim_time))
    k, bias = np.asarray(model.action_encoder.kernel[...]), np.asarray(model.action_encoder.bias[...])
    for i, d in enumerate(ids):
        tok = np.concatenate(
            [
                np.asarray(inp["noisy_action"][i]),
                np.repeat(np.asarray(inp["proprio"][i])[None], t, 0),
                np.repeat(time_emb[i][None], t, 0),
            ],
            -1,
        )
        np.testing.assert_allclose(x[i, :t], tok @ k[d] + bias[d] + pos[:t], rtol=1e-5, atol=1e-5)
    vl = np.asarray(model.vlm_proj(inp["vlm_features"]))
    np.testing.assert_allclose(x[:, t : t + s_vl], vl + pos[t : t + s_vl], rtol=1e-5, atol=1e-5)
    aux = np.asarray(model.aux_visual_proj(inp["aux_visual_inputs"]))
    np.testing.assert_allclose(
        x[:, t + s_vl : t + s_vl + s_aux], aux + pos[t + s_vl : t + s_vl + s_aux], rtol=1e-5, atol=1e-5
    )
    prompts = np.asarray(model.soft_prompts.table[...])
    np.testing.assert_array_equal(x[:, -p:], prompts[ids])


def test_output_uses_domain_decoder_and_only_action_tokens():
    cfg = TINY
    model = _make()
    inp = _inputs(cfg)
    out = model(**inp)
    assert out.shape == (2, cfg.num_actions, cfg.dim_action)
    # Changing another domain's decoder row leaves these samples untouched; changing theirs does not.
    model.action_decoder.bias[...] = model.action_decoder.bias[...].at[1].set(5.0)
    np.testing.assert_allclose(np.asarray(model(**inp)), np.asarray(out), atol=1e-6)
    model.action_decoder.bias[...] = model.action_decoder.bias[...].at[2].set(5.0)
    changed = np.asarray(model(**inp))
    np.testing.assert_allclose(changed[0], np.asarray(out)[0] + 5.0, atol=1e-5)
    np.testing.assert_allclose(changed[1], np.asarray(out)[1], atol=1e-6)


def test_sequence_longer_than_positional_table_is_rejected():
    cfg = dataclasses.replace(TINY, max_len_seq=12)
    with pytest.raises(ValueError, match="max_len_seq"):
        _make(cfg)(**_inputs(cfg))


def test_dropout_only_in_train_mode():
    model = _make()
    inp = _inputs(TINY)
    a = np.asarray(model(**inp))
    np.testing.assert_array_equal(a, np.asarray(model(**inp, train=False)))
    b1 = np.asarray(model(**inp, train=True, rng=jax.random.key(0)))
    b2 = np.asarray(model(**inp, train=True, rng=jax.random.key(1)))
    assert not np.allclose(a, b1) and not np.allclose(b1, b2)


def test_param_count_at_0_9b_is_the_reference_308_78m():
    with nnx.use_eager_sharding(False):
        abstract = nnx.eval_shape(
            lambda: transformer.SoftPromptedTransformer(config.TransformerConfig(), rngs=nnx.Rngs(0))
        )
    counts = xvla.param_counts(abstract, depth=1)
    assert counts["total"] == 308_775_512  # the released policy transformer: 308.78M
    assert counts["blocks"] == 24 * 12_596_224
    assert counts["action_encoder"] == 30 * 72 * 1024 + 30 * 1024
    assert counts["action_decoder"] == 30 * 1024 * 20 + 30 * 20
    per_domain = (counts["action_encoder"] + counts["action_decoder"] + counts["soft_prompts"]) // 30
    assert per_domain == 128_020


def test_every_parameter_has_logical_axis_names():
    model = xvla.abstract(config.variant("tiny"))
    for path, var in jax.tree_util.tree_leaves_with_path(
        nnx.state(model, nnx.Param), is_leaf=lambda v: isinstance(v, nnx.Variable)
    ):
        names = var.get_metadata().get("out_sharding")
        assert names is not None and len(names) == len(var.shape), (path, names, var.shape)
    blocks = model.transformer.blocks.blocks
    assert blocks.mlp.fc1.kernel.get_metadata()["out_sharding"] == ("layers", "embed", "mlp")
    assert model.transformer.soft_prompts.table.get_metadata()["out_sharding"] == ("domain", "prompt", "embed")


def test_reference_initialisation_statistics():
    model = _make(dataclasses.replace(TINY, hidden_size=64, num_heads=4))
    assert abs(float(jnp.std(model.pos_emb[...])) - 0.02) < 0.002
    assert abs(float(jnp.std(model.soft_prompts.table[...])) - 0.02) < 0.003
    fc1 = np.asarray(model.blocks.blocks.mlp.fc1.kernel[...])
    bound = np.sqrt(6 / (64 + 256))
    assert fc1.max() <= bound and fc1.max() > 0.95 * bound
    assert np.all(np.asarray(model.blocks.blocks.mlp.fc1.bias[...]) == 0)


def _weight_copies_in_loop(cfg, monkeypatch, sliced: bool):
    """(HLO lines inside the sampler's while loop that produce an fc1-kernel-shaped array, the sampled chunk)."""
    if not sliced:
        monkeypatch.setattr(layers, "layers_sliced_once", lambda module: contextlib.nullcontext())
    graphdef, params = nnx.split(xvla.create(cfg))
    obs = jax.tree.map(jnp.asarray, fake_data.make_batch(cfg, 2).observation)
    fn = jax.jit(lambda p, o, k: nnx.merge(graphdef, p).sample_actions(k, o, num_steps=3))
    compiled = fn.lower(params, obs, jax.random.key(0)).compile()
    t = cfg.transformer
    shape = rf"= f32\[{t.hidden_size},{int(t.hidden_size * t.mlp_ratio)}\]"
    lines = [ln for ln in compiled.as_text().splitlines() if "while/body" in ln and re.search(shape, ln)]
    monkeypatch.undo()
    return lines, np.asarray(compiled(params, obs, jax.random.key(0)))


@pytest.mark.parametrize("depth", [2, layers.UNROLL_MAX_DEPTH + 1])  # an unrolled and a scanned stack
def test_the_sampler_slices_the_layer_weights_once_outside_its_loop(monkeypatch, depth):
    """XLA copies a slice of a stacked weight at every while-loop iteration (static slices of an unrolled stack,
    a scan's per-layer slices); `layers_sliced_once` slices before the loop, with the same numbers."""
    cfg = config.variant(
        "tiny",
        encoder={"kind": "conv_text", "channels": (8,), "strides": (2,), "keypoints": 4, "output_dim": 32},
        transformer=dict(depth=depth, max_len_seq=64, dropout=0.0),
        num_views=1,
        image_size=16,
        text_len=8,
    )
    inside, unsliced = _weight_copies_in_loop(cfg, monkeypatch, sliced=False)
    assert inside, "without slicing once, the loop body copies each layer's fc1 kernel (the check can see copies)"
    copies, chunk = _weight_copies_in_loop(cfg, monkeypatch, sliced=True)
    assert copies == []
    np.testing.assert_array_equal(chunk, unsliced)
    assert not layers._presliced.get()  # the context is gone after the trace
