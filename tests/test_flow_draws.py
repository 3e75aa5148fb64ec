"""`model.flow_draws`: k flow-matching (noise, t) draws per encoded observation; the loss is their mean."""

import jax
import model_fixtures
import numpy as np
import pytest
from flax import nnx

from xvla_jax.models import xvla
from xvla_jax.training import fake_data


def _cfg(draws: int):
    return model_fixtures.tiny_conv_config(
        {"keypoints_to_action": True}, action_mode="auto", real_action_dim=4, flow_draws=draws
    )


def test_k_draws_equal_one_draw_on_the_batch_repeated_k_times_averaged_per_sample():
    k, b = 3, 2
    model = xvla.create(_cfg(1))
    batch = fake_data.make_batch(_cfg(1), b, vocab=8)
    repeated = jax.tree.map(lambda x: np.repeat(np.asarray(x), k, axis=0), batch)  # sample-major, as the draws
    rng = jax.random.key(0)

    @nnx.jit
    def losses(model, batch, repeated):
        one, _ = model.compute_loss(rng, repeated, train=False)
        model.cfg = _cfg(k)  # same weights, k draws per sample
        many, parts = model.compute_loss(rng, batch, train=False)
        return one, many, parts

    one, many, parts = losses(model, batch, repeated)
    assert many.shape == (b,) and all(v.shape == (b,) for v in parts.values())
    np.testing.assert_allclose(np.asarray(many), np.asarray(one).reshape(b, k).mean(1), rtol=1e-5, atol=1e-6)


def test_flow_draws_below_one_is_refused():
    with pytest.raises(ValueError, match="flow_draws"):
        _cfg(0)
