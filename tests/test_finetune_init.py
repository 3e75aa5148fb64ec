"""A run initialised from a checkpoint (the fine-tuning start, here from a converter-style checkpoint as a
converted X-VLA release is): the checkpoint's params by path, the per-domain tables' rows freshened or copied per
config, and no other parameter initialised afresh."""

import jax
import numpy as np
from policy_fixtures import domains_meta, fake_stats
from training_fixtures import train_config

from xvla_jax import checkpoint, pytree
from xvla_jax.training import experiment, finetune, run_state, state


def _host(tree) -> dict:
    return {k: np.asarray(v) for k, v in pytree.tree_paths(jax.device_get(tree)).items()}


def test_init_from_a_checkpoint_takes_its_params_and_adapts_the_domain_rows(tmp_path, monkeypatch):
    pre_dir = str(tmp_path / "pre")
    config = train_config(**{"init.workdir": pre_dir, "init.fresh_domains": [1], "init.copy_domains": {"3": 0}})
    exp = experiment.from_config(config)
    setup, _ = run_state.make_setup(exp, run_state.make_mesh(exp.mesh))
    fresh = _host(state.init_model_params(setup, exp.seed))
    # "pretrained": other values everywhere (another seed, shifted off the constant inits' ones and zeros)
    pretrained = jax.tree.map(lambda x: x + 0.5, state.init_model_params(setup, exp.seed + 1))
    pre = _host(pretrained)
    meta = {"model": exp.model.to_dict(), "data": None, "domains": domains_meta(fake_stats()), "tokenizer": None}
    checkpoint.save_inference(pre_dir, 600, pretrained, {**meta, "step": 600})

    asked = []
    original = state.init_model_params
    monkeypatch.setattr(
        state, "init_model_params", lambda s, seed, only=None: asked.append(only) or original(s, seed, only=only)
    )
    params, how = run_state.init_params(exp.init, setup, exp.seed)
    got = _host(params)

    assert how == f"init from {pre_dir} step 600" and asked == [finetune.needs_fresh_values]  # tables only
    tables = [k for k in got if finetune.needs_fresh_values(k)]
    assert tables and set(got) == set(pre) == set(fresh)
    for k, v in got.items():
        assert not np.array_equal(pre[k], fresh[k]), k
        if k not in tables:
            np.testing.assert_array_equal(v, pre[k], err_msg=k)
            continue
        np.testing.assert_array_equal(v[1], fresh[k][1], err_msg=k)  # freshened: the fresh init's row
        np.testing.assert_array_equal(v[3], pre[k][0], err_msg=k)  # copied from domain 0
        np.testing.assert_array_equal(v[[0, 2]], pre[k][[0, 2]], err_msg=k)
