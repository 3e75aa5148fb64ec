"""A run initialised from a checkpoint (the fine-tuning start): the checkpoint's params by path, the per-domain
tables' rows freshened or copied per config, the other parameters never initialised afresh."""

import numpy as np
from training_fixtures import train_config

from xvla_jax import checkpoint, pytree, train
from xvla_jax.training import experiment, finetune, run_state, state


def test_init_from_a_checkpoint_takes_its_params_and_adapts_the_domain_rows(tmp_path, monkeypatch):
    pre_dir = str(tmp_path / "pre")
    train.main(train_config(num_steps=2), pre_dir)
    pre, _ = checkpoint.restore_params(pre_dir)
    pre = {k: np.asarray(v) for k, v in pytree.tree_paths(pre).items()}

    config = train_config(**{"init.workdir": pre_dir, "init.fresh_domains": [1], "init.copy_domains": {"3": 0}})
    exp = experiment.from_config(config)
    setup, _ = run_state.make_setup(exp, run_state.make_mesh(exp.mesh))
    fresh = {k: np.asarray(v) for k, v in pytree.tree_paths(state.init_model_params(setup, exp.seed)).items()}

    asked = []
    original = state.init_model_params
    monkeypatch.setattr(
        state, "init_model_params", lambda s, seed, only=None: asked.append(only) or original(s, seed, only=only)
    )
    params, how = run_state.init_params(exp.init, setup, exp.seed)
    got = {k: np.asarray(v) for k, v in pytree.tree_paths(params).items()}

    assert how == f"init from {pre_dir} step 2" and asked == [finetune.needs_fresh_values]  # tables only
    tables = [k for k in got if finetune.needs_fresh_values(k)]
    assert tables and set(got) == set(pre)
    for k, v in got.items():
        if k not in tables:
            np.testing.assert_array_equal(v, pre[k], err_msg=k)
            continue
        np.testing.assert_array_equal(v[1], fresh[k][1], err_msg=k)  # freshened: the fresh init's row
        np.testing.assert_array_equal(v[3], pre[k][0], err_msg=k)  # copied from domain 0
        np.testing.assert_array_equal(v[[0, 2]], pre[k][[0, 2]], err_msg=k)
        assert not np.array_equal(pre[k][1], fresh[k][1]), k  # two steps of training moved the row
