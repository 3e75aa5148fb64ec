"""Policy: restore from a checkpoint, preprocessing = training's, sampling = `XVLA.sample_actions`."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from policy_fixtures import fake_stats, observation, save_checkpoint

from xvla_jax import policy as _policy
from xvla_jax import sampler as _sampler
from xvla_jax import sharding
from xvla_jax.data import images as _images
from xvla_jax.data import normalize as _normalize
from xvla_jax.data import standardize as _standardize

_REF = {}


def _reference(model, obs, seed, num_steps=10):
    """What `model.sample_actions` itself returns (jitted once per model: eager sampling is slow on 2 cores)."""
    if id(model) not in _REF:
        _REF[id(model)] = jax.jit(functools.partial(model.sample_actions, num_steps=num_steps))
    return np.asarray(_REF[id(model)](jax.random.key(seed), jax.tree.map(jnp.asarray, obs)))


def test_predict_is_finite_seeded_and_gives_gripper_probabilities(tiny_policy):
    ob = observation(0)
    a = tiny_policy.predict(ob, seed=0)
    assert a.shape == (30, 20) and a.dtype == np.float32
    assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, tiny_policy.predict(ob, seed=0))
    assert not np.allclose(a, tiny_policy.predict(ob, seed=1))
    # ee6d: grippers come back as probabilities
    assert np.all((a[:, [9, 19]] >= 0) & (a[:, [9, 19]] <= 1))
    # without a seed: a reproducible stream of fresh noise
    b1, b2 = tiny_policy.predict(ob), tiny_policy.predict(ob)
    assert not np.allclose(b1, b2)


def test_matches_sample_actions_and_training_preprocessing(tiny_ckpt, tiny_policy):
    _, model = tiny_ckpt
    ob = observation(1, views=2)
    obs, doms = tiny_policy.preprocess([ob])
    s = model.cfg.image_size
    assert obs.images.shape == (1, 3, s, s, 3) and obs.images.dtype == np.uint8
    np.testing.assert_array_equal(obs.images[0, 0], _images.preprocess(ob["images"][0], s))
    np.testing.assert_array_equal(obs.images[0, 2], 0)
    np.testing.assert_array_equal(obs.image_mask, [[True, True, False]])
    np.testing.assert_array_equal(obs.text_ids[0], tiny_policy.tokenizer.encode(ob["instruction"]))
    assert obs.text_ids.shape == (1, model.cfg.text_len)
    np.testing.assert_allclose(obs.proprio[0], ob["proprio"].astype(np.float32))
    assert obs.domain_id.tolist() == [3] and doms[0].name == "libero"
    got = tiny_policy.predict(ob, seed=7)
    np.testing.assert_allclose(got, _reference(model, obs, 7)[0], rtol=1e-5, atol=1e-5)


def test_every_image_container_preprocesses_alike_and_unknown_keys_are_refused(tiny_policy):
    ob = observation(0, views=2)
    a, b = ob["images"]
    want, _ = tiny_policy.preprocess([ob])
    for images in ({0: a, 1: b}, {"image0": a, "image1": b}, np.stack([a, b])):
        got, _ = tiny_policy.preprocess([{**ob, "images": images}])
        np.testing.assert_array_equal(got.images, want.images)
        np.testing.assert_array_equal(got.image_mask, want.image_mask)
    got, _ = tiny_policy.preprocess([{**ob, "images": {"image0": a, "image2": b}}])  # missing middle view
    np.testing.assert_array_equal(got.image_mask, [[True, False, True]])
    with pytest.raises(_policy.PolicyInputError, match="mapping keys must be"):
        tiny_policy.preprocess([{**ob, "images": {"wrist": a}}])


def test_batch_equals_single(tiny_policy):
    obs = [observation(0), observation(1, views=1), observation(2, domain=3)]
    rng = jax.random.key(3)
    batch = tiny_policy.predict_batch(obs, rng=rng)
    assert [a.shape for a in batch] == [(30, 20)] * 3
    pre, _ = tiny_policy.preprocess(obs)
    raw = tiny_policy.sample(pre, rng=rng)
    np.testing.assert_allclose(np.stack(batch), raw, atol=1e-6)


def test_domain_by_name_or_id_gives_the_same_chunk_and_unknown_ones_list_the_known(tiny_policy):
    ob = observation(0)
    np.testing.assert_array_equal(tiny_policy.predict(ob, seed=0), tiny_policy.predict({**ob, "domain": 3}, seed=0))
    np.testing.assert_array_equal(tiny_policy.predict(ob, seed=0), tiny_policy.predict({**ob, "domain": "3"}, seed=0))
    for bad in ("widowx", 0, 17, True):
        with pytest.raises(_policy.UnknownDomainError, match=r"knows \(name: id\).*'libero': 3"):
            tiny_policy.predict({**ob, "domain": bad})


def test_auto_domain_returns_real_dims(tiny_ckpt, tiny_policy):
    _, model = tiny_ckpt
    ob = {**observation(0), "domain": "joints", "proprio": np.arange(7.0)}  # raw 7-d joints, zero-padded
    obs, _ = tiny_policy.preprocess([ob])
    np.testing.assert_array_equal(obs.proprio[0], np.r_[np.arange(7.0), np.zeros(13)].astype(np.float32))
    a = tiny_policy.predict(ob, seed=0)
    assert a.shape == (30, 7)
    np.testing.assert_allclose(a, _reference(model, obs, 0)[0, :, :7], atol=1e-5)


def test_normalized_domain_standardizes_normalizes_and_unnormalizes(tiny_ckpt, tiny_policy):
    _, model = tiny_ckpt
    stats = fake_stats()  # what policy_fixtures stored for "norm_bot"
    raw_state = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.8])  # ee_quat [xyz, quat xyzw, grip]
    ob = {**observation(0), "domain": "norm_bot", "proprio": raw_state}
    obs, _ = tiny_policy.preprocess([ob])
    mask = _normalize.default_mask("ee6d")
    want = _normalize.normalize(_standardize.apply("ee_quat", raw_state), stats["proprio"], mask)
    np.testing.assert_allclose(obs.proprio[0], want, atol=1e-6)
    assert obs.proprio[0, 9] == 1.0  # gripper binarized, not normalized
    a = tiny_policy.predict(ob, seed=0)
    ref = _normalize.unnormalize(_reference(model, obs, 0)[0], stats["actions"], mask)
    np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-4)
    # an aligned 20-d proprio skips standardization but is still normalized
    obs20, _ = tiny_policy.preprocess([{**ob, "proprio": np.ones(20)}])
    np.testing.assert_allclose(obs20.proprio[0], _normalize.normalize(np.ones(20), stats["proprio"], mask), atol=1e-6)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"images": []}, "view 0"),
        ({"images": [None, np.zeros((8, 8, 3), np.uint8)]}, "view 0"),
        ({"images": [np.zeros((8, 8, 3), np.uint8)] * 4}, "at most 3"),
        ({"images": [np.zeros((8, 8, 3), np.float32)]}, r"images\[0\]: expected uint8"),
        ({"images": [np.zeros((8, 8), np.uint8)]}, r"images\[0\]: expected uint8 \[h, w, 3\]"),
        ({"images": [b"not an image"]}, "cannot decode"),
        ({"images": "x.png"}, "expected a list"),
        ({"proprio": np.zeros(5)}, r"proprio: expected shape \[20\]"),
        ({"proprio": np.zeros((1, 20))}, r"proprio: expected shape \[20\]"),
        ({"proprio": np.full(20, np.nan)}, "NaN"),
        ({"proprio": "abc"}, "proprio"),
        ({"instruction": 3}, "instruction: expected a string"),
    ],
)
def test_bad_observations_raise_input_errors(tiny_policy, change, match):
    with pytest.raises(_policy.PolicyInputError, match=match):
        tiny_policy.predict({**observation(0), **change})


def test_a_missing_observation_key_is_named(tiny_policy):
    ob = observation(0)
    del ob["proprio"]
    with pytest.raises(_policy.PolicyInputError, match=r"missing keys \['proprio'\]"):
        tiny_policy.predict(ob)


def test_compiles_once_per_step_count(tiny_policy):
    fn = tiny_policy.compiled(10, 1)
    tiny_policy.predict(observation(0), seed=0)
    tiny_policy.predict(observation(1), seed=1)
    assert tiny_policy.compiled(10, 1) is fn
    keys = set(tiny_policy.sampler._compiled)
    a2 = tiny_policy.predict(observation(0), num_steps=2, seed=0)
    assert set(tiny_policy.sampler._compiled) == keys | {(2, 1)}
    assert not np.allclose(a2, tiny_policy.predict(observation(0), seed=0))


def test_workdir_checkpoints_or_step_dir_resolve_to_the_workdir_and_step(tiny_ckpt):
    workdir = tiny_ckpt[0]
    ck = os.path.join(workdir, "checkpoints")
    assert _policy.resolve_workdir(workdir) == (workdir, None)
    assert _policy.resolve_workdir(ck, 1) == (workdir, 1)
    assert _policy.resolve_workdir(os.path.join(ck, "1")) == (workdir, 1)
    with pytest.raises(ValueError, match="is step 1 but step=2"):
        _policy.resolve_workdir(os.path.join(ck, "1"), 2)
    with pytest.raises(FileNotFoundError, match="no checkpoints under"):
        _policy.resolve_workdir(os.path.join(workdir, "assets"))
    with pytest.raises(FileNotFoundError, match=r"step 5 not in .*checkpoints; available: \[1\]"):
        _policy.Policy.from_checkpoint(workdir, step=5)


def test_checkpoint_without_tokenizer_needs_one_and_metadata_describes_the_policy(tiny_ckpt, tmp_path):
    workdir, model = tiny_ckpt
    save_checkpoint(str(tmp_path), model, tokenizer=False)
    with pytest.raises(ValueError, match="has no tokenizer"):
        _policy.Policy.from_checkpoint(str(tmp_path))
    pol = _policy.Policy.from_checkpoint(str(tmp_path), tokenizer=os.path.join(workdir, "assets", "tokenizer"))
    assert pol.tokenizer.vocab_size > 4
    meta = pol.metadata()
    assert meta["chunk_len"] == 30 and meta["domains"]["joints"] == {
        "domain_id": 2,
        "action_mode": "auto",
        "action_dim": 7,
        "normalized": False,
    }
    assert meta["num_params"] == sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


@pytest.mark.slow
def test_bfloat16_and_sharded_policies_predict_close_to_float32(tiny_ckpt, tiny_policy):
    workdir, _ = tiny_ckpt
    ob = observation(0)
    ref = tiny_policy.predict(ob, seed=0)
    bf = _policy.Policy.from_checkpoint(workdir, dtype="bfloat16")
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(bf.sampler.params))
    a = bf.predict(ob, seed=0)
    assert a.shape == (30, 20) and np.all(np.isfinite(a))
    np.testing.assert_allclose(a, ref, atol=0.1)  # bf16 rounding only
    mesh = sharding.make_mesh([("data", 2), ("fsdp", 2), ("tensor", 2)])
    sharded = _policy.Policy.from_checkpoint(workdir, mesh=mesh)
    np.testing.assert_allclose(sharded.predict(ob, seed=0), ref, atol=1e-5)


def test_from_model_wraps_an_in_memory_model(tiny_ckpt, tiny_policy):
    _, model = tiny_ckpt
    pol = _policy.Policy.from_model(model, {"domains": {"only": {"domain_id": 0}}}, tiny_policy.tokenizer)
    assert list(pol.domains) == ["only"] and pol.domain(0).action_mode == "ee6d"
    obs, _ = pol.preprocess([observation(0, domain="only")])
    assert obs.domain_id.tolist() == [0]
    with pytest.raises(_policy.UnknownDomainError, match=r"\{'only': 0\}"):
        pol.domain("libero")
    bare = _policy.Policy.from_model(model, {}, tiny_policy.tokenizer)  # no registry: any id of the table
    assert bare.domain(2).domain_id == 2
    with pytest.raises(_policy.UnknownDomainError, match="integer id in 0..3"):
        bare.domain(4)


def test_compile_cache_is_bounded_lru(tiny_ckpt, tiny_policy, monkeypatch):
    class FakeJit:  # stands in for jax.jit(...).lower(...).compile(): the cache logic only
        def lower(self, *args, num_steps):
            return type("Lowered", (), {"compile": lambda self, options=None: f"exe{num_steps}"})()

    pol = _policy.Policy.from_model(tiny_ckpt[1], {}, tiny_policy.tokenizer)
    pol.sampler._jitted = FakeJit()
    monkeypatch.setattr(_sampler, "MAX_COMPILED", 2)
    assert pol.compiled(1) == "exe1"
    pol.compiled(2)
    pol.compiled(1)  # most recently used again
    pol.compiled(3)  # evicts steps=2
    assert list(pol.sampler._compiled) == [(1, 1), (3, 1)]
    with pytest.raises(_policy.PolicyInputError, match="num_steps must be >= 1"):
        pol.compiled(0)


def test_noise_scale_multiplies_the_reference_noise_and_zero_is_deterministic(tiny_ckpt):
    path, model = tiny_ckpt
    ob = observation(2)
    half = _policy.Policy.from_checkpoint(path, noise_scale=0.5)
    obs, _ = half.preprocess([ob])
    tc = model.cfg.transformer
    noise = 0.5 * jax.random.normal(jax.random.key(3), (1, tc.num_actions, tc.dim_action), jnp.float32)
    ref = jax.jit(lambda o, n: model.sample_actions(jax.random.key(3), o, num_steps=10, noise=n))
    want = np.asarray(ref(jax.tree.map(jnp.asarray, obs), noise))[0]
    np.testing.assert_allclose(half.predict(ob, seed=3), want, rtol=1e-5, atol=1e-5)
    # the per-request (keyed) path of the batching server draws the same scaled noise
    keyed = half.sample_keyed(obs, jax.random.key(3)[None])
    np.testing.assert_allclose(half.postprocess(keyed, half.preprocess([ob])[1])[0], want, rtol=1e-5, atol=1e-5)
    zero = _policy.Policy.from_checkpoint(path, noise_scale=0.0)
    np.testing.assert_array_equal(zero.predict(ob, seed=0), zero.predict(ob, seed=1))
    assert not np.allclose(zero.predict(ob, seed=0), half.predict(ob, seed=0))
    with pytest.raises(ValueError, match="noise_scale=-1.0"):
        _policy.Policy.from_checkpoint(path, noise_scale=-1.0)
