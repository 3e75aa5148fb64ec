"""model.residual_proprio: the chunk is predicted relative to the current pose (pose dims only)."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from training_fixtures import micro_config

from xvla_jax.models import action_space, xvla
from xvla_jax.training import fake_data


@pytest.mark.slow  # one model compile: ~8 s quiet, ~35 s on the loaded machine
def test_untrained_residual_model_holds_the_current_pose():
    cfg = micro_config(residual_proprio=True)
    b = fake_data.make_batch(cfg, 2)
    m = xvla.create(cfg, seed=0)
    t = jnp.full((2,), 0.5)
    out = nnx.jit(lambda m: m.denoise(b.observation, *m.encode_observation(b.observation), jnp.asarray(b.actions), t))(
        m
    )
    # zero-initialized offset head: Â = proprio on the pose dims, 0 (logit 0) on the grippers
    want = np.asarray(b.observation.proprio)[:, None, :] * xvla.pose_mask("ee6d", 20, 20)
    np.testing.assert_allclose(np.asarray(out), np.broadcast_to(want, out.shape), atol=1e-6)
    assert np.all(np.asarray(out)[..., action_space.GRIPPER_IDX] == 0)
    assert xvla.pose_mask("auto", 4, 20).nonzero()[0].tolist() == [0, 1, 2, 3]
