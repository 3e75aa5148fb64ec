"""`xvla_jax.eval.baseline_l1`: hold-pose and mean-chunk l1 beside the model's, per action kind, normalized or not."""

from __future__ import annotations

import numpy as np

from xvla_jax import batch as _batch
from xvla_jax import eval as _eval
from xvla_jax.data import config as _config
from xvla_jax.models import config as _model_config


def _batch_of(proprio, actions, mask, domain_ids):
    b = len(domain_ids)
    obs = _batch.Observation(
        images=np.zeros((b, 1, 4, 4, 3), np.uint8),
        image_mask=np.ones((b, 1), bool),
        text_ids=np.zeros((b, 2), np.int32),
        proprio=np.asarray(proprio, np.float32),
        domain_id=np.asarray(domain_ids, np.int32),
    )
    return _batch.Batch(observation=obs, actions=np.asarray(actions, np.float32), action_mask=np.asarray(mask, bool))


def test_hold_pose_and_mean_chunk_per_action_kind():
    common = {"data_dir": "/unused", "action_mode": "auto", "real_action_dim": 2, "standardize": "auto"}
    doms = (
        {"name": "poses", "tfds_name": "p", "domain_id": 0, **common},
        {
            "name": "cmds",
            "tfds_name": "c",
            "domain_id": 1,
            "action_kind": "delta",
            "proprio_key": "state",
            "normalize": True,
            **common,
        },
    )
    dcfg = _config.DataConfig(domains=doms, tokenizer_path="unused")
    zeros = {"mean": [0.0] * 20, "std": [1.0] * 20}
    stats = {
        "poses": {"actions": {"mean": [1.0] * 20, "std": [1.0] * 20}, "proprio": zeros},
        "cmds": {"actions": {"mean": [0.5] * 20, "std": [0.5] * 20}, "proprio": zeros},
    }
    t = 3
    acts = np.zeros((2, t, 20), np.float32)
    acts[0, :, :2] = [[2.0, 2.0], [3.0, 3.0], [4.0, 4.0]]  # absolute poses moving away from proprio = 2
    acts[1, :, :2] = 1.0  # normalized commands: raw 1.0
    mask = np.ones((2, t, 20), bool)
    mask[1, 2] = False  # a padded step past the episode end does not count
    proprio = np.zeros((2, 20), np.float32)
    proprio[0, :2] = 2.0
    b = _batch_of(proprio, acts, mask, [0, 1])
    mcfg = _model_config.variant("tiny", action_mode="auto", real_action_dim=2)
    out = _eval.baseline_l1([b], dcfg, stats, mcfg)
    np.testing.assert_allclose(out["hold_pose"]["poses"], (0 + 1 + 2) / 3)  # |2-2|, |2-3|, |2-4|
    np.testing.assert_allclose(out["mean_chunk"]["poses"], (1 + 2 + 3) / 3)  # mean action 1.0
    np.testing.assert_allclose(out["hold_pose"]["cmds"], 2.0)  # zero command = (0 - 0.5) / 0.5 = -1 vs 1
    np.testing.assert_allclose(out["mean_chunk"]["cmds"], 1.0)  # normalized mean = 0 vs 1
    np.testing.assert_allclose(out["hold_pose"]["mean"], (1.0 + 2.0) / 2)
