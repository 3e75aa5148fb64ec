import contextlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from xvla_jax import sharding
from xvla_jax.models import domain, layers
from xvla_jax.models.florence import davit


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
    assert abs(bound - 0.00902) < 1e-4  # the bound of the released action encoder (30 rows of 72 x 1024)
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


@pytest.mark.parametrize("depth", [3, layers.UNROLL_MAX_DEPTH + 1])
def test_stacked_blocks_match_a_python_loop_and_scan_only_deep_stacks(depth):
    with nnx.use_eager_sharding(False):
        stack = layers.StackedBlocks(lambda r: layers.PreLNBlock(16, 2, 32, rngs=r), depth, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(0), (2, 5, 16))
    y = stack(x)
    # Same result as applying each layer's slice in a Python loop.
    graphdef, state = nnx.split(stack.blocks)
    h = x
    for i in range(depth):
        h = nnx.merge(graphdef, jax.tree.map(lambda a, i=i: a[i], state))(h)
    np.testing.assert_allclose(np.asarray(y), np.asarray(h), rtol=1e-5, atol=1e-5)
    # Deep stacks are a single scan over the blocks (one compiled body); shallow ones are unrolled.
    jaxpr = jax.make_jaxpr(lambda a: stack(a))(x)
    scans = sum(e.primitive.name == "scan" for e in jaxpr.jaxpr.eqns)
    assert scans == (1 if depth > layers.UNROLL_MAX_DEPTH else 0)
    assert stack.blocks.attn.qkv_kernel.shape == (depth, 16, 3, 2, 8)


def _out_tokens_case(depth: int, dropout: float):
    with nnx.use_eager_sharding(False):
        make = lambda r: layers.PreLNBlock(16, 2, 32, dropout_rate=dropout, rngs=r)
        stack = layers.StackedBlocks(make, depth, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (2, 7, 16))
    return stack, x


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("depth", [2, layers.UNROLL_MAX_DEPTH + 1])  # unrolled (last block reduced) and scanned
def test_stacked_blocks_out_tokens_are_the_full_outputs_leading_rows_with_their_gradients(depth, train):
    """`out_tokens=k`: the first k tokens of the full output, in value and in every gradient, dropout included
    (the reduced last block draws the full block's masks for its rows)."""
    stack, x = _out_tokens_case(depth, dropout=0.3)
    graphdef, params = nnx.split(stack)
    rng = jax.random.key(2) if train else None
    ct = jax.random.normal(jax.random.key(3), (2, 3, 16))

    def loss(p, x, out_tokens):
        y = nnx.merge(graphdef, p)(x, train=train, rng=rng, out_tokens=out_tokens)
        return jnp.sum(y[:, :3] * ct), y

    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True), static_argnums=2)
    (l_full, y_full), g_full = grad(params, x, None)
    (l_kept, y_kept), g_kept = grad(params, x, 3)
    assert y_full.shape == (2, 7, 16) and y_kept.shape == (2, 3, 16)
    np.testing.assert_allclose(np.asarray(y_kept), np.asarray(y_full[:, :3]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(l_kept), float(l_full), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g_kept), jax.tree.leaves(g_full)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    if train:  # the dropout really dropped something: eval differs
        y_eval = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x, out_tokens=3))(params, x)
        assert float(jnp.max(jnp.abs(y_eval - y_kept))) > 1e-3


def _mlp_widths(fn, *args):
    """The token counts of every fc1 output `[b t 32]` in fn's jaxpr (sub-jaxprs included)."""
    found = []

    def visit(jaxpr):
        for e in jaxpr.eqns:
            for sub in jax.core.jaxprs_in_params(e.params):
                visit(sub)
            for v in e.outvars:
                if e.primitive.name == "dot_general" and v.aval.shape[-1:] == (32,) and v.aval.ndim == 3:
                    found.append(v.aval.shape[1])

    visit(jax.make_jaxpr(fn)(*args).jaxpr)
    return found


def test_unrolled_stacks_run_their_last_mlp_on_the_kept_tokens_only():
    """The saving is real: with out_tokens=3 the unrolled stack's last fc1 runs on 3 tokens, not 7, also on
    weights sliced once (the sampler); a scanned stack keeps one body (all 7) and slices."""
    stack, x = _out_tokens_case(2, dropout=0.0)
    assert sorted(_mlp_widths(lambda a: stack(a, out_tokens=3), x)) == [3, 7]
    with layers.layers_sliced_once(stack):
        assert sorted(_mlp_widths(lambda a: stack(a, out_tokens=3), x)) == [3, 7]
    assert _mlp_widths(lambda a: stack(a), x) == [7, 7]
    deep, x = _out_tokens_case(layers.UNROLL_MAX_DEPTH + 1, dropout=0.0)
    assert _mlp_widths(lambda a: deep(a, out_tokens=3), x) == [7]


def test_keep_mask_rate_independence_and_sharding_invariance():
    """The hash-based dropout mask keeps the right share, decorrelates keys and neighbours, and ignores sharding."""
    shape = (64, 128, 32)
    m0 = np.asarray(layers.keep_mask(jax.random.key(0), shape, 0.9))
    m1 = np.asarray(layers.keep_mask(jax.random.key(1), shape, 0.9))
    n = m0.size
    assert abs(m0.mean() - 0.9) < 4 * math.sqrt(0.09 / n)
    assert abs(np.asarray(layers.keep_mask(jax.random.key(2), shape, 0.25)).mean() - 0.25) < 0.005
    both = (m0 & m1).mean()  # independent keys: P(both kept) = 0.81
    assert abs(both - 0.81) < 0.005
    a, b = m0.reshape(-1)[:-1].astype(float), m0.reshape(-1)[1:].astype(float)
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.01  # neighbours (same row) are uncorrelated
    folded = np.asarray(layers.keep_mask(jax.random.fold_in(jax.random.key(0), 1), shape, 0.9))
    assert (folded != m0).mean() > 0.15
    mesh = jax.make_mesh((len(jax.devices()),), ("x",))
    sharded = jax.jit(lambda k: layers.keep_mask(k, shape, 0.9), out_shardings=jax.NamedSharding(mesh, jax.P("x")))(
        jax.random.key(0)
    )
    np.testing.assert_array_equal(np.asarray(sharded), m0)
    assert layers.keep_mask(jax.random.key(0), (0, 3), 0.5).shape == (0, 3)


@pytest.mark.parametrize("impl", ["threefry2x32", "rbg"])
def test_derived_keys_are_distinct_deterministic_and_keep_the_key_impl(impl):
    """The model's dropout keys: a keyed hash of (parent, i), of the parent's PRNG implementation."""
    parent = jax.random.key(7, impl=impl)
    keys = layers.derive_keys(parent, 6)
    assert keys.shape == (6,) and jax.random.key_impl(keys) == jax.random.key_impl(parent)
    data = np.asarray(jax.random.key_data(keys))
    assert len({tuple(row) for row in data}) == 6  # distinct children
    np.testing.assert_array_equal(
        data, np.asarray(jax.random.key_data(jax.jit(layers.derive_keys, static_argnums=1)(parent, 6)))
    )
    other = np.asarray(jax.random.key_data(layers.derive_keys(jax.random.key(8, impl=impl), 6)))
    assert not (data == other).any(axis=-1).any()  # another parent shares no child word
    masks = [np.asarray(layers.keep_mask(k, (256, 256), 0.5)) for k in keys[:3]]
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        assert abs((masks[a] == masks[b]).mean() - 0.5) < 0.01  # children's masks are unrelated
    assert [k is None for k in layers.split_rng(None, 3)] == [True] * 3


def test_hash_uniform_is_uniform_on_0_1_and_drives_drop_path_at_a_traced_rate():
    u = np.asarray(layers.hash_uniform(jax.random.key(3), (200_000,)))
    assert u.dtype == np.float32 and u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.003 and abs(u.std() - math.sqrt(1 / 12)) < 0.003
    assert np.histogram(u, bins=10, range=(0, 1))[0].min() > 0.095 * u.size
    x = jnp.ones((20_000, 1, 1, 2))
    y = jax.jit(lambda r: davit.drop_path(x, r, train=True, rng=jax.random.key(1)))(jnp.float32(0.3))
    assert abs(float((np.asarray(y)[:, 0, 0, 0] > 0).mean()) - 0.7) < 0.015


@pytest.mark.parametrize(
    "x_shape, w_shape, n, spec",
    [
        ((4, 6, 5), (5, 7), 1, "bsd,de->bse"),  # Linear
        ((2, 3, 4, 8), (8, 3, 2, 4), 1, "bxyd,dcnk->bxycnk"),  # fused qkv on a feature map
        ((2, 5, 3, 4), (3, 4, 6), 2, "bsnh,nhd->bsd"),  # attention output projection
    ],
)
def test_dense_matches_einsum_and_its_gradients(x_shape, w_shape, n, spec):
    kx, kw, kg = jax.random.split(jax.random.key(0), 3)
    x, w = jax.random.normal(kx, x_shape), jax.random.normal(kw, w_shape)
    cot = jax.random.normal(kg, jnp.einsum(spec, x, w).shape)
    ours = lambda x, w: jnp.sum(layers.dense(x, w, n) * cot)
    ref = lambda x, w: jnp.sum(jnp.einsum(spec, x, w) * cot)
    np.testing.assert_allclose(layers.dense(x, w, n), jnp.einsum(spec, x, w), rtol=1e-5, atol=1e-5)
    for got, want in zip(jax.grad(ours, (0, 1))(x, w), jax.grad(ref, (0, 1))(x, w)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _dot_operand_shapes(fn, *args):
    """The operand shapes of each dot_general of `fn`'s jaxpr (custom VJP backwards included)."""
    shapes = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                shapes.append(tuple(tuple(v.aval.shape) for v in eqn.invars))
            for sub in jax.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return shapes


@pytest.mark.parametrize(
    "x_shape, w_shape, n, spec",
    [
        ((4, 6, 8), (8, 3, 2, 4), 1, "bsd,dcnh->bscnh"),  # fused qkv: dx contracts (3, n, h)
        ((4, 6, 2, 4), (2, 4, 8), 2, "bsnh,nhd->bsd"),  # attention output: dx keeps (n, h) of the weight
    ],
)
def test_dense_takes_the_weight_as_a_matrix_for_dx_unless_a_mesh_splits_heads(x_shape, w_shape, n, spec):
    # Without a mesh or with "tensor" 1, dx is one matrix product with the weight flattened to [in, out]; when
    # heads may be sharded the weight keeps its dims. Both give autodiff's numbers.
    kx, kw, kg = jax.random.split(jax.random.key(1), 3)
    x, w = jax.random.normal(kx, x_shape), jax.random.normal(kw, w_shape)
    cot = jax.random.normal(kg, jnp.einsum(spec, x, w).shape)
    grad = jax.jit(jax.grad(lambda x, w: jnp.sum(layers.dense(x, w, n) * cot), (0, 1)))
    want = jax.grad(lambda x, w: jnp.sum(jnp.einsum(spec, x, w) * cot), (0, 1))(x, w)
    meshes = {
        "none": None,
        "tensor 1": sharding.make_mesh([("data", -1), ("fsdp", 1), ("tensor", 1)]),
        "tensor 2": sharding.make_mesh([("data", -1), ("fsdp", 1), ("tensor", 2)]),
    }
    for name, mesh in meshes.items():
        with jax.set_mesh(mesh) if mesh is not None else contextlib.nullcontext():
            operands = _dot_operand_shapes(grad, x, w)
            got = grad(x, w)
        matrix = (math.prod(w_shape[:n]), math.prod(w_shape[n:]))
        flat = [ops for ops in operands if ops[1] == matrix]
        if name == "tensor 2":
            assert flat == [] and sum(ops[1] == w_shape for ops in operands) == 2, (name, operands)  # fwd and dx
        else:
            assert len(flat) == 1, (name, operands)  # dx: [..., out] x [in, out]
        for g, r in zip(got, want):
            np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5, err_msg=name)


def _attention_reference(q, k, v):
    q, k, v = (np.asarray(t, np.float64) for t in (q, k, v))
    logits = np.einsum("bqnh,bknh->bnqk", q, k) / math.sqrt(q.shape[-1])
    p = np.exp(logits - logits.max(-1, keepdims=True))
    return np.einsum("bnqk,bknh->bqnh", p / p.sum(-1, keepdims=True), v)


def test_attention_folds_heads_into_the_batch_unless_a_mesh_splits_heads():
    """Both formulations give the reference's numbers and the same gradients; the folded one (products over one
    `[b·n]` batch dim) is traced except where "tensor" > 1."""
    q, k, v, ct = (jax.random.normal(jax.random.key(i), (3, 5, 4, 8)) for i in range(4))
    attend = lambda q, k, v: layers.dot_product_attention(q, k, v, dropout_rate=0.0, train=False, rng=None)
    grad = jax.jit(jax.grad(lambda q, k, v: jnp.sum(attend(q, k, v) * ct), (0, 1, 2)))
    results = {}
    meshes = {"none": None, "tensor 2": sharding.make_mesh([("data", -1), ("fsdp", 1), ("tensor", 2)])}
    for name, mesh in meshes.items():
        with jax.set_mesh(mesh) if mesh is not None else contextlib.nullcontext():
            operands = _dot_operand_shapes(lambda q, k, v: attend(q, k, v), q, k, v)
            out = jax.jit(attend)(q, k, v)
            results[name] = grad(q, k, v)
        folded = (3 * 4, 5, 8)
        assert all((folded in ops) == (name == "none") for ops in operands), (name, operands)
        np.testing.assert_allclose(np.asarray(out), _attention_reference(q, k, v), rtol=1e-5, atol=1e-5)
    for a, b in zip(results["none"], results["tensor 2"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_exact_gelu_and_its_closed_form_gradient_match_autodiff_of_jax_gelu():
    x = jnp.linspace(-9.0, 9.0, 2001)
    ref = lambda v: jax.nn.gelu(v, approximate=False)
    np.testing.assert_allclose(layers.gelu_exact(x), ref(x), atol=2e-6)
    np.testing.assert_allclose(jax.vmap(jax.grad(layers.gelu_exact))(x), jax.vmap(jax.grad(ref))(x), atol=2e-6)
    # bf16 inputs keep their dtype through forward and backward
    xb = x.astype(jnp.bfloat16)
    assert layers.gelu_exact(xb).dtype == jnp.bfloat16
    assert jax.grad(lambda v: jnp.sum(layers.gelu_exact(v).astype(jnp.float32)))(xb).dtype == jnp.bfloat16


def test_layer_norm_closed_form_backward_matches_autodiff_of_the_forward():
    kx, ks, kb, kg = jax.random.split(jax.random.key(3), 4)
    x = 3.0 + 2.0 * jax.random.normal(kx, (2, 5, 16))
    scale, bias = 1.0 + 0.1 * jax.random.normal(ks, (16,)), 0.1 * jax.random.normal(kb, (16,))
    cot = jax.random.normal(kg, x.shape)

    def plain(x, s, b):
        mean = jnp.mean(x, -1, keepdims=True)
        var = jnp.mean(jnp.square(x - mean), -1, keepdims=True)
        return (x - mean) * jax.lax.rsqrt(var + 1e-5) * s + b

    ours = lambda x, s, b: jnp.sum(layers.layer_norm(x, s, b, 1e-5) * cot)
    ref = lambda x, s, b: jnp.sum(plain(x, s, b) * cot)
    np.testing.assert_allclose(layers.layer_norm(x, scale, bias, 1e-5), plain(x, scale, bias), atol=1e-5)
    for got, want in zip(jax.grad(ours, (0, 1, 2))(x, scale, bias), jax.grad(ref, (0, 1, 2))(x, scale, bias)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # a bf16 activation gets a bf16 gradient (statistics still in float32)
    gx = jax.grad(lambda x: jnp.sum(layers.layer_norm(x, scale, bias, 1e-5)))(x.astype(jnp.bfloat16))
    assert gx.dtype == jnp.bfloat16


def test_bf16_bias_gradients_are_summed_in_float32():
    # a DaViT stage-0 MLP map: 25088 tokens. Autodiff of `y + b.astype(bf16)` sums the cotangent in bf16, ~11 %
    # off on average here; PyTorch's bf16 sum (and now ours) accumulates in float32.
    rng = np.random.default_rng(0)
    g = jnp.asarray(rng.standard_normal((8, 56, 56, 128)) + 0.1, jnp.bfloat16)
    exact = np.asarray(g, np.float64).sum(axis=(0, 1, 2))
    y = jnp.zeros(g.shape, jnp.bfloat16)

    def bias_grad(add):
        return jax.grad(lambda b: jnp.vdot(add(y, b).astype(jnp.float32), g.astype(jnp.float32)))(
            jnp.zeros((128,), jnp.float32)
        )

    plain = bias_grad(lambda y, b: y + b.astype(y.dtype))
    ours = bias_grad(layers.add_bias)
    assert ours.dtype == jnp.float32
    assert np.mean(np.abs(np.asarray(plain) - exact)) > 0.05 * np.mean(np.abs(exact))  # the failure it replaces
    np.testing.assert_allclose(ours, exact, rtol=1e-5, atol=1e-3)
    # the forward is unchanged: y + bias in bf16
    b = jnp.asarray(rng.standard_normal(128), jnp.float32)
    x = jnp.asarray(rng.standard_normal((4, 128)), jnp.bfloat16)
    assert layers.add_bias(x, b).dtype == jnp.bfloat16
    np.testing.assert_array_equal(layers.add_bias(x, b), x + b.astype(jnp.bfloat16))


def test_add_bias_reduces_leading_and_size_one_dims_and_is_plain_addition_in_float32():
    rng = np.random.default_rng(1)
    y = jnp.asarray(rng.standard_normal((3, 30, 5)), jnp.float32)
    cot = jnp.asarray(rng.standard_normal((3, 30, 5)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((3, 1, 5)), jnp.float32)  # per-sample biases over 30 tokens (domain.py)
    f32 = jax.grad(lambda y, b: jnp.vdot(layers.add_bias(y, b), cot), (0, 1))(y, b)
    ref = jax.grad(lambda y, b: jnp.vdot(y + b, cot), (0, 1))(y, b)
    for got, want in zip(f32, ref):
        np.testing.assert_array_equal(got, want)
    gy, gb = jax.grad(lambda y, b: jnp.vdot(layers.add_bias(y, b).astype(jnp.float32), cot), (0, 1))(
        y.astype(jnp.bfloat16), b
    )
    assert gy.dtype == jnp.bfloat16 and gb.dtype == jnp.float32 and gb.shape == (3, 1, 5)
    want = np.asarray(cot.astype(jnp.bfloat16), np.float64).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(gb, want, rtol=1e-5, atol=1e-5)
    pos = jnp.asarray(rng.standard_normal((30, 5)), jnp.float32)  # a position table over the batch
    gp = jax.grad(lambda p: jnp.vdot(layers.add_bias(y.astype(jnp.bfloat16), p).astype(jnp.float32), cot))(pos)
    np.testing.assert_allclose(gp, np.asarray(cot.astype(jnp.bfloat16), np.float64).sum(0), rtol=1e-5, atol=1e-5)
