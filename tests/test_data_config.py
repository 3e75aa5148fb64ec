"""DomainSpec / DataConfig: unknown keys, validation, weights."""

import pytest

from xvla_jax.data import config


def _dom(**kw):
    d = dict(name="a", tfds_name="a", data_dir="/data", domain_id=0)
    d.update(kw)
    return d


def _cfg(domains, **kw):
    return config.DataConfig.from_dict(dict(domains=domains, tokenizer_path="/tok", **kw))


def test_data_config_defaults_and_dict_round_trip():
    c = _cfg([_dom(aux_cameras=["wrist"], standardize="ee_quat"), _dom(name="b", domain_id=3, weight=2.0)])
    assert c.image_size == 224 and c.text_len == 50 and c.num_views == 3 and c.num_workers == 0
    assert c.domains[0].cameras == ("image", "wrist")
    assert config.DataConfig.from_dict(c.to_dict()) == c
    assert c.weights() == {"a": 1.0, "b": 2.0}
    assert c.domain("b").domain_id == 3
    assert c.domains[0].normalize_mode is None
    assert config.DomainSpec.from_dict(_dom(normalize=True)).normalize_mode == "mean_std"
    assert config.DomainSpec.from_dict(_dom(normalize="bounds")).normalize_mode == "bounds"


def test_unknown_keys_rejected():
    with pytest.raises(ValueError, match=r"domain 'a': unknown keys \['camera'\]"):
        _cfg([_dom(camera="x")])
    with pytest.raises(ValueError, match=r"data config: unknown keys \['batch'\]"):
        _cfg([_dom()], batch=3)


@pytest.mark.parametrize(
    "bad, msg",
    [
        (dict(weight=-1.0), "weight=-1.0"),
        (dict(action_mode="joint"), "action_mode='joint'"),
        (dict(on_bad_values="ignore"), "on_bad_values='ignore'"),
        (dict(action_mode="auto", real_action_dim=21), "real_action_dim=21"),
        (dict(real_action_dim=7), "ee6d domains have real_action_dim 20"),
        (dict(qdur=0.0), "must be > 0"),
        (dict(eval_fraction=1.0), "eval_fraction"),
        (dict(domain_id=-1), "domain_id=-1"),
        (dict(normalize="zscore"), "normalize='zscore'"),
    ],
)
def test_bad_domain_fields_are_refused_with_the_reason(bad, msg):
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        _cfg([_dom(**bad)])


def test_contradictory_data_configs_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="all domain weights are zero"):
        _cfg([_dom(weight=0.0), _dom(name="b", domain_id=1, weight=0.0)])
    with pytest.raises(ValueError, match=r"domain ids \[0\] are used by more than one domain"):
        _cfg([_dom(), _dom(name="b")])
    with pytest.raises(ValueError, match="duplicate domain names"):
        _cfg([_dom(), _dom(domain_id=1)])
    with pytest.raises(ValueError, match=r"unknown domain ids \{'b': 30\}.*num_domains=30"):
        _cfg([_dom(), _dom(name="b", domain_id=30)], num_domains=30)
    with pytest.raises(ValueError, match="not a registered mixture"):
        _cfg([_dom()], mixture="nope")
    with pytest.raises(ValueError, match="more cameras than num_views=1"):
        _cfg([_dom(aux_cameras=["w"])], num_views=1)
    with pytest.raises(ValueError, match="domains is empty"):
        _cfg([])
    with pytest.raises(ValueError, match="frames_per_episode=0"):
        _cfg([_dom()], frames_per_episode=0)


def test_weights_sum_to_one_and_a_named_mixture_overrides_them():
    assert config.normalized_weights({"a": 2, "b": 6}) == {"a": 0.25, "b": 0.75}
    assert config.normalized_weights({"a": 1, "b": 1}, {"a": 300, "b": 100}) == {"a": 0.75, "b": 0.25}
    with pytest.raises(ValueError, match="non-negative"):
        config.normalized_weights({"a": -1, "b": 1})
    with pytest.raises(ValueError, match="all zero"):
        config.normalized_weights({"a": 0.0})
    c = _cfg(
        [_dom(name="agibot"), _dom(name="droid_left", domain_id=1), _dom(name="other", domain_id=2)],
        mixture="xvla_pretrain",
    )
    assert c.weights() == {"agibot": 0.40, "droid_left": 0.15, "other": 0.0}
