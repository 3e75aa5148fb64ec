import functools
import math

import jax
import jax.numpy as jnp
import model_fixtures
import numpy as np
import optax
import pytest
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax.models import action_space, config, flow, patch_text_encoder, xvla
from xvla_jax.training import fake_data


@pytest.fixture(scope="module")
def tiny():
    cfg = config.variant("tiny")
    return cfg, xvla.create(cfg, seed=0)


# Jitted entry points for the tests (as the trainer and the policy call the model): run eagerly, every primitive
# of the model compiles on its own (the tiny loss: ~12 s eager vs ~3 s jitted).
@nnx.jit(static_argnames=("train",))
def _loss(model, key, batch, train):
    return model.compute_loss(key, batch, train=train)


@nnx.jit(static_argnames=("num_steps",))
def _sample(model, key, obs, num_steps, noise=None):
    return model.sample_actions(key, obs, num_steps=num_steps, noise=noise)


@nnx.jit
def _encode(model, obs):
    return model.encode_observation(obs)


@nnx.jit
def _denoise(model, obs, vl, aux, x, t):
    return model.denoise(obs, vl, aux, x, t)


def test_compute_loss_returns_per_sample_loss_and_parts(tiny):
    cfg, model = tiny
    b = fake_data.make_batch(cfg, 3)
    loss, parts = _loss(model, jax.random.key(0), b, train=True)
    assert loss.shape == (3,)
    assert set(parts) == {"position_loss", "rotate6d_loss", "gripper_loss"}
    np.testing.assert_allclose(np.asarray(sum(parts.values())), np.asarray(loss), rtol=1e-5)
    same, _ = _loss(model, jax.random.key(0), b, train=False)
    again, _ = _loss(model, jax.random.key(0), b, train=False)
    np.testing.assert_array_equal(np.asarray(same), np.asarray(again))


def test_gripper_state_in_proprio_and_noisy_action_is_not_seen(tiny):
    cfg, model = tiny
    b = fake_data.make_batch(cfg, 2)
    obs = b.observation
    vl, aux = _encode(model, obs)
    x = jax.random.normal(jax.random.key(0), (2, 30, 20))
    t = jnp.array([0.3, 0.6])
    out = _denoise(model, obs, vl, aux, x, t)
    obs2 = obs.replace(proprio=np.asarray(obs.proprio).copy())
    obs2.proprio[:, [9, 19]] += 3.0
    x2 = x.at[..., 9].add(2.0)
    np.testing.assert_allclose(np.asarray(_denoise(model, obs2, vl, aux, x2, t)), np.asarray(out), atol=1e-6)
    obs3 = obs.replace(proprio=np.asarray(obs.proprio) + 1.0)
    assert not np.allclose(np.asarray(_denoise(model, obs3, vl, aux, x, t)), np.asarray(out))


def test_missing_views_are_zero_features_whatever_their_pixels(tiny):
    cfg, model = tiny
    b = fake_data.make_batch(cfg, 2)
    obs = b.observation.replace(image_mask=np.array([[True, True, False], [True, False, False]]))
    vl, aux = model.encode_observation(obs)
    n = model.encoder.tokens_per_image
    aux = np.asarray(aux).reshape(2, cfg.num_views - 1, n, -1)
    assert np.all(aux[0, 1] == 0) and np.all(aux[1] == 0) and np.any(aux[0, 0] != 0)
    images = np.asarray(obs.images).copy()
    images[0, 2] = 255 - images[0, 2]
    _, aux2 = model.encode_observation(obs.replace(images=images))
    np.testing.assert_array_equal(np.asarray(aux2).reshape(aux.shape), aux)


def test_bad_observation_shapes_name_the_field(tiny):
    cfg, model = tiny
    b = fake_data.make_batch(cfg, 2)
    with pytest.raises(ValueError, match="text_len"):
        model.encode_observation(b.observation.replace(text_ids=np.zeros((2, 3), np.int32)))
    with pytest.raises(ValueError, match="images"):
        model.encode_observation(b.observation.replace(images=np.zeros((2, 3, 8, 8, 3), np.uint8)))


def test_sample_actions_is_the_reference_recursion_and_deterministic(tiny):
    cfg, model = tiny
    obs = fake_data.make_batch(cfg, 2).observation
    noise = jax.random.normal(jax.random.key(3), (2, 30, 20))
    a = np.asarray(_sample(model, jax.random.key(0), obs, num_steps=4, noise=noise))
    b = np.asarray(_sample(model, jax.random.key(99), obs, num_steps=4, noise=noise))
    np.testing.assert_array_equal(a, b)
    vl, aux = _encode(model, obs)
    a_hat = jnp.zeros_like(noise)
    for i in range(4, 0, -1):
        t = i / 4
        a_hat = _denoise(model, obs, vl, aux, t * noise + (1 - t) * a_hat, jnp.full((2,), t))
    expected = np.asarray(action_space.postprocess("ee6d", a_hat))
    np.testing.assert_allclose(a, expected, rtol=1e-4, atol=1e-5)
    assert np.all((a[..., [9, 19]] > 0) & (a[..., [9, 19]] < 1))
    c = np.asarray(_sample(model, jax.random.key(5), obs, num_steps=4))
    d = np.asarray(_sample(model, jax.random.key(5), obs, num_steps=4))
    np.testing.assert_array_equal(c, d)


def test_vl_encoder_runs_once_per_sampling_call(tiny, monkeypatch):
    cfg, model = tiny
    obs = fake_data.make_batch(cfg, 1).observation
    calls = {"encode": 0, "transformer": 0}
    enc, tf = type(model.encoder).encode, type(model.transformer).__call__

    def count_enc(self, *a, **k):
        calls["encode"] += 1
        return enc(self, *a, **k)

    def count_tf(self, *a, **k):
        calls["transformer"] += 1
        return tf(self, *a, **k)

    def python_fori(lo, hi, body, init):
        x = init
        for i in range(lo, hi):
            x = body(jnp.asarray(i), x)
        return x

    monkeypatch.setattr(type(model.encoder), "encode", count_enc)
    monkeypatch.setattr(type(model.transformer), "__call__", count_tf)
    monkeypatch.setattr(flow.jax.lax, "fori_loop", python_fori)
    jax.make_jaxpr(lambda o: model.sample_actions(jax.random.key(0), o, num_steps=6))(obs)  # traced, not run
    assert calls == {"encode": 1, "transformer": 6}


def test_sample_actions_jits_with_a_static_step_count(tiny):
    """The step count is static: new observations and keys reuse the one trace; a new count traces once more."""
    cfg, model = tiny
    graphdef, state = nnx.split(model)
    traces = []

    @functools.partial(jax.jit, static_argnames="num_steps")
    def run(state, obs, key, num_steps):
        traces.append(num_steps)
        return nnx.merge(graphdef, state).sample_actions(key, obs, num_steps=num_steps)

    for seed in range(3):
        obs = jax.tree.map(jnp.asarray, fake_data.make_batch(cfg, 2, seed).observation)
        out = run(state, obs, jax.random.key(seed), num_steps=10)
        assert out.shape == (2, 30, 20) and np.all(np.isfinite(np.asarray(out)))
    assert traces == [10]
    run(state, obs, jax.random.key(0), num_steps=3)
    assert traces == [10, 3]


def _synthetic_problem(rng: np.random.Generator, b: int, cfg):
    """3 domains; the main image's colour and the domain set the goal; the chunk ramps from proprio to it."""
    colour = rng.integers(0, 2, b)
    dom = rng.integers(0, 3, b).astype(np.int32)
    images = np.zeros((b, cfg.num_views, cfg.image_size, cfg.image_size, 3), np.uint8)
    images[colour == 0, 0, ..., 0] = 220
    images[colour == 1, 0, ..., 2] = 220
    images[:, 0] += rng.integers(0, 20, images[:, 0].shape, dtype=np.uint8)
    goal = np.zeros((b, 20), np.float32)
    goal[:, 0] = np.where(colour == 0, 0.3, -0.3)
    goal[:, 1] = 0.2 * (dom - 1)
    goal[:, 3] = goal[:, 7] = 1.0  # identity rotation (row-major rot6d)
    goal[:, 9] = (colour == 0).astype(np.float32)
    proprio = goal * 0.0
    proprio[:, 3] = proprio[:, 7] = 1.0
    proprio[:, 2] = rng.uniform(-0.1, 0.1, b)
    ramp = np.linspace(1 / 30, 1.0, 30)[None, :, None]
    actions = proprio[:, None] + ramp * (goal - proprio)[:, None]
    actions[..., 9] = goal[:, None, 9]
    obs = _batch.Observation(
        images=images,
        image_mask=np.ones((b, cfg.num_views), bool),
        text_ids=np.zeros((b, cfg.text_len), np.int32),
        proprio=proprio,
        domain_id=dom,
    )
    return _batch.Batch(observation=obs, actions=actions.astype(np.float32), action_mask=np.ones(actions.shape, bool))


@pytest.mark.slow  # ~30 s: 300 training steps
def test_tiny_model_fits_a_multi_domain_problem():
    cfg = config.variant("tiny", num_views=1, transformer=dict(dropout=0.0))
    model = xvla.create(cfg, seed=0)
    graphdef, params = nnx.split(model)
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, batch, key):
        def loss_fn(p):
            loss, _ = nnx.merge(graphdef, p).compute_loss(key, batch, train=True)
            return jnp.mean(loss)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, loss

    rng = np.random.default_rng(0)
    losses = []
    for i in range(300):
        params, opt, loss = step(params, opt, _synthetic_problem(rng, 32, cfg), jax.random.key(i))
        losses.append(float(loss))
    assert np.mean(losses[-20:]) < np.mean(losses[:5]) / 20, (losses[:5], losses[-20:])

    test = _synthetic_problem(np.random.default_rng(123), 64, cfg)
    trained = nnx.merge(graphdef, params)
    pred = np.asarray(
        jax.jit(lambda o, k: trained.sample_actions(k, o, num_steps=10))(test.observation, jax.random.key(7))
    )
    # The goal-dependent dims (x from the image colour, y from the domain) against predicting their mean.
    err = np.abs(pred[..., :2] - test.actions[..., :2]).mean()
    baseline = np.abs(test.actions[..., :2] - test.actions[..., :2].mean(0)).mean()
    assert err < baseline / 5, (err, baseline)
    grip_ok = ((pred[..., 9] > 0.5) == (test.actions[..., 9] > 0.5)).mean()
    assert grip_ok > 0.95


@pytest.mark.slow  # two model inits and two loss compiles
def test_bfloat16_compute_keeps_float32_params_and_close_losses():
    cfg32 = config.variant("tiny")
    cfg16 = cfg32.replace(dtype="bfloat16")
    m32, m16 = xvla.create(cfg32, seed=0), xvla.create(cfg16, seed=0)
    assert all(v.dtype == jnp.float32 for v in jax.tree.leaves(nnx.state(m16, nnx.Param)))
    b = fake_data.make_batch(cfg32, 4)
    l32, _ = _loss(m32, jax.random.key(0), b, train=False)
    l16, _ = _loss(m16, jax.random.key(0), b, train=False)
    assert l16.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(l16), np.asarray(l32), rtol=0.05)


def _bf16_reductions(jaxpr) -> list[tuple[tuple[int, ...], int]]:
    """(input shape, terms per output element) of every reduction of bf16 values in a jaxpr, nested ones too."""
    found = []
    for e in jaxpr.eqns:
        if e.primitive.name.startswith("reduce_") and e.invars[0].aval.dtype == jnp.bfloat16:
            shape = e.invars[0].aval.shape
            found.append((shape, math.prod(shape) // max(1, math.prod(e.outvars[0].aval.shape))))
        for p in e.params.values():
            for sub in p if isinstance(p, (tuple, list)) else (p,):  # cond branches come as a tuple
                sub = getattr(sub, "jaxpr", sub)
                if hasattr(sub, "eqns"):
                    found += _bf16_reductions(sub)
    return found


@pytest.mark.parametrize("encoder", ["florence2", "conv_text", "patch_text"])
def test_bfloat16_gradients_sum_nothing_large_in_bfloat16(encoder):
    # Every bias and position table is added through `layers.add_bias`, whose gradient is summed in float32.
    # Autodiff of `y + b.astype(bf16)` sums over every token in bf16 (172 such sums in the Florence-2 case, up to
    # 6272 terms each; at shape a up to 37 % off the fp32 gradients); PyTorch's bf16 sums accumulate in float32.
    if encoder == "florence2":
        enc = dict(kind="florence2", size="tiny", window_size=7)
        cfg = config.variant("tiny", encoder=enc, image_size=224, text_len=8, num_views=1, dtype="bfloat16")
    elif encoder == "conv_text":
        cfg = model_fixtures.tiny_conv_config(image_size=64, num_views=2, dtype="bfloat16")
    else:
        cfg = config.variant("tiny", num_views=2, dtype="bfloat16")
    graphdef, params = nnx.split(xvla.abstract(cfg), nnx.Param)
    b = fake_data.make_batch(cfg, 2)
    loss = lambda p: jnp.mean(_loss(nnx.merge(graphdef, p), jax.random.key(0), b, train=True)[0])
    sums = _bf16_reductions(jax.make_jaxpr(jax.grad(loss))(params).jaxpr)
    assert all(terms <= 2 for _, terms in sums), sorted(sums, key=lambda s: -s[1])[:5]  # batch-2 sums at most


def test_patch_text_unknown_size_names_the_field_and_the_known_sizes():
    with pytest.raises(ValueError, match=r"model.encoder \(patch_text\): unknown size 'huge'; known: \["):
        patch_text_encoder.config_from_dict({"size": "huge"})


def test_abstract_traces_a_config_once_and_returns_a_fresh_module_each_call():
    cfg = config.variant("tiny", num_views=1)  # a config no other test of this file asks for
    xvla._abstract_parts.cache_clear()
    a = xvla.abstract(cfg)
    with nnx.use_eager_sharding(False):
        fresh = nnx.eval_shape(lambda: xvla.XVLA(cfg, rngs=nnx.Rngs(0)))
    b = xvla.abstract(cfg)
    assert xvla._abstract_parts.cache_info().misses == 1 and xvla._abstract_parts.cache_info().hits == 1
    assert nnx.graphdef(a) == nnx.graphdef(fresh)
    same = jax.tree.map(lambda x, y: (x.shape, x.dtype) == (y.shape, y.dtype), nnx.state(a), nnx.state(fresh))
    assert all(jax.tree.leaves(same))
    # a caller setting a Variable of its module changes neither the other modules nor later calls
    a.transformer.norm.scale.value = jax.ShapeDtypeStruct((1,), jnp.int8)
    assert b.transformer.norm.scale.value.shape == fresh.transformer.norm.scale.value.shape
    assert xvla.abstract(cfg).transformer.norm.scale.value.dtype == jnp.float32
