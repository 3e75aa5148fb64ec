"""Policy + server on a checkpoint written by the real training run (`train.main`, demo config, 2 steps)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs import demo
from xvla_jax import checkpoint, policy, train
from xvla_jax.data import config as data_config
from xvla_jax.data import images, normalize, rlds, tokenizer
from xvla_jax.models import config as model_config
from xvla_jax.models import xvla
from xvla_jax.serving import client, server

pytestmark = pytest.mark.slow  # ~40 s of train-step compile on 2 cores


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    c = demo.get_config("steps=2")
    c.unlock()
    c.synthetic.dir = str(d / "synthetic")
    c.synthetic.episodes = 4
    c.batch_size = 8
    c.checkpoint.every = 2
    c.eval.num_batches = 0
    c.lock()
    workdir = str(d / "workdir")
    train.main(c, workdir)
    return workdir


RAW_STATES = {  # raw robot state in each synthetic domain's native layout
    "ee_quat": np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.9]),
    "ee_euler": np.array([0.1, 0.2, 0.3, 0.1, -0.2, 0.3, 0.2]),
    "bimanual_rotmat": np.r_[0.1, 0.2, 0.3, np.eye(3).ravel(), 1.0, -0.1, 0.2, 0.3, np.eye(3).ravel(), 0.0],
}


def test_trained_policy_preprocesses_like_training_and_matches_sample_actions(trained):
    pol = policy.Policy.from_checkpoint(trained)
    assert pol.meta["source"] == "train" and pol.meta["step"] == 2
    dcfg = data_config.DataConfig.from_dict(pol.meta["data"])
    params, meta = checkpoint.restore_params(trained)
    model = xvla.abstract(model_config.XVLAConfig.from_dict(meta["model"]))
    graphdef, state = nnx.split(model, nnx.Param)
    nnx.replace_by_pure_dict(state, params)
    model = nnx.merge(graphdef, state)
    rng = np.random.default_rng(0)
    sample_fn = jax.jit(lambda key, o: model.sample_actions(key, o, num_steps=10))
    assert set(pol.domains) == {d.name for d in dcfg.domains}
    for spec in dcfg.domains:
        views = [rng.integers(0, 256, (40, 40, 3), dtype=np.uint8) for _ in spec.cameras]
        ob = {
            "images": views,
            "instruction": "pick up the cube",
            "proprio": RAW_STATES[spec.standardize],
            "domain": spec.name,
        }
        a = pol.predict(ob, seed=0)
        assert a.shape == (30, 20) and np.all(np.isfinite(a)), spec.name
        np.testing.assert_array_equal(a, pol.predict(ob, seed=0))
        # preprocessing = the training pipeline's steps: resize (data.images), the reader's proprio
        # standardization (rlds.standardize_proprio), the run's tokenizer
        obs, _ = pol.preprocess([ob])
        s = model.cfg.image_size
        for v, img in enumerate(views):
            np.testing.assert_array_equal(obs.images[0, v], images.preprocess(img, s), err_msg=f"{spec.name}: view {v}")
        assert obs.image_mask[0].tolist() == [v < len(views) for v in range(model.cfg.num_views)]
        tok = tokenizer.Tokenizer(os.path.join(trained, meta["tokenizer"]), model.cfg.text_len)
        np.testing.assert_array_equal(obs.text_ids[0], tok.encode(ob["instruction"]))
        want = rlds.standardize_proprio(spec, np.asarray(ob["proprio"], np.float64))
        if spec.normalize_mode:
            st = pol.domains[spec.name].stats["proprio"]
            want = normalize.normalize(want, st, normalize.default_mask(spec.action_mode, spec.real_action_dim))
        np.testing.assert_allclose(obs.proprio[0], want, atol=1e-6, err_msg=f"{spec.name}: proprio")
        assert obs.domain_id.tolist() == [spec.domain_id]
        ref = np.asarray(sample_fn(jax.random.key(0), jax.tree.map(jnp.asarray, obs)))[0]
        np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-5, err_msg=spec.name)


def test_server_on_a_trained_checkpoint_answers_act_and_metadata(trained):
    pol = policy.Policy.from_checkpoint(trained)
    name, dom = min(pol.domains.items(), key=lambda kv: kv[1].domain_id)
    with server.BackgroundServer(server.create_app(pol)) as s:
        c = client.Client(s.host, s.port)
        a = c.act([np.zeros((64, 64, 3), np.uint8)] * 2, "pick up the cube", np.zeros(20), dom.domain_id)
        assert a.shape == (30, 20) and np.all(np.isfinite(a))
        assert c.metadata()["domains"][name]["domain_id"] == dom.domain_id
