"""Proprio semantics across stats, pipeline, serving and the Policy: its own dims, standardization and mask."""

import numpy as np

from xvla_jax import policy as _policy
from xvla_jax import transforms
from xvla_jax.data import config, normalize, rlds, samples, stats, tokenizer
from xvla_jax.models import config as model_config
from xvla_jax.registry import Registry

SPEC = dict(
    name="fetch",
    tfds_name="fetch",
    data_dir="/nonexistent",
    domain_id=0,
    action_mode="auto",
    real_action_dim=4,
    standardize="auto",
    action_kind="delta",
    proprio_key="state",
    proprio_dims=(0, 1, 2, 3, 4, 5),
    normalize=True,
)
STATE = np.array([1.3, 0.7, 0.5, 0.05, 1.2, 0.8, 0.42, 9.0])  # 8 raw dims; the domain keeps the first 6


def _stats():
    mean = np.zeros(20)
    mean[:6] = [1.3, 0.75, 0.5, 0.04, 1.3, 0.75]
    std = np.ones(20)
    std[:6] = [0.1, 0.1, 0.1, 0.01, 0.1, 0.1]
    s = {"mean": mean.tolist(), "std": std.tolist()}
    return {"actions": s, "proprio": s}


def test_stats_cache_key_covers_proprio_and_action_kind():
    base = config.DomainSpec.from_dict(SPEC)
    keys = {stats._digest(base, [])}
    for change in (
        {"proprio_dims": (0, 1, 2)},
        {"proprio_standardize": "auto"},
        {"proprio_standardize": "auto", "proprio_standardize_kwargs": {"x": 1}},
        {"action_kind": "absolute", "action_mode": "auto"},
    ):
        keys.add(stats._digest(config.DomainSpec.from_dict(dict(SPEC, **change)), []))
    assert len(keys) == 5  # every change gets its own cache file


def test_proprio_mask_is_the_proprio_width():
    spec = config.DomainSpec.from_dict(SPEC)
    assert normalize.proprio_mask(spec).nonzero()[0].tolist() == [0, 1, 2, 3, 4, 5]  # not the action's 0..3
    plain = config.DomainSpec.from_dict(dict(SPEC, proprio_dims=()))
    assert normalize.proprio_mask(plain).nonzero()[0].tolist() == [0, 1, 2, 3]
    ee6d = config.DomainSpec.from_dict(dict(SPEC, action_mode="ee6d", real_action_dim=20, action_kind="absolute"))
    np.testing.assert_array_equal(normalize.proprio_mask(ee6d), normalize.default_mask("ee6d"))


def test_training_serving_and_policy_see_the_same_proprio(tmp_path):
    spec = config.DomainSpec.from_dict(SPEC)
    st = _stats()
    # training: the reader's standardize_proprio, then the pipeline's normalization of one frame
    ep = rlds.Episode("fetch", 0, np.arange(3.0), np.zeros((3, 20)), None, {"image": [b""] * 3}, "", np.arange(2), 0)
    ep.proprio = np.repeat(rlds.standardize_proprio(spec, STATE)[None], 3, axis=0)
    norm = {"actions": st["actions"], "proprio": st["proprio"], "mask": normalize.default_mask("auto", 4)}
    norm["proprio_mask"] = normalize.proprio_mask(spec)
    train = samples.frame_sample(ep, 0, spec, chunk_len=2, text_ids=np.zeros(4, np.int32), norm=norm)["proprio"]
    np.testing.assert_allclose(train[:6], [0.0, -0.5, 0.0, 1.0, -1.0, 0.5], atol=1e-5)  # dims 4, 5 normalized too
    assert np.all(train[6:] == 0)
    # the Policy's transforms: the raw state of a domain with its own proprio is selected + standardized like the
    # reader, normalized with the proprio's own mask
    meta_domain = {"domain_id": 0, "action_mode": "auto", "real_action_dim": 4, "normalize": "mean_std", "stats": st}
    dom = _policy.Domain.from_meta("fetch", dict(meta_domain, standardize="auto"), spec.to_dict())
    np.testing.assert_allclose(transforms.proprio(STATE, dom, 20), train, atol=1e-5)
    aligned = transforms.proprio(rlds.standardize_proprio(spec, STATE), dom, 20)
    np.testing.assert_allclose(aligned, train, atol=1e-5)  # an already aligned 20-d proprio is accepted too
    # ... and a whole observation through the input transform (the serving path) gets the same vector
    tok = tokenizer.load(tokenizer.train_word_level(["reach the goal"], str(tmp_path / "tok")), 8)
    mcfg = model_config.variant("tiny", image_size=8, num_views=1, text_len=8, action_mode="auto", real_action_dim=4)
    inputs = transforms.InputTransform(mcfg, Registry({"fetch": dom}, mcfg), tok)
    ob = {"images": [np.zeros((8, 8, 3), np.uint8)], "instruction": "reach the goal", "proprio": STATE, "domain": 0}
    obs, _ = inputs([ob])
    np.testing.assert_allclose(obs.proprio[0], train, atol=1e-5)
