"""`model.flow_time_shift`: training flow times mapped toward the noise end (1 = the reference's times)."""

import jax
import jax.numpy as jnp
import model_fixtures
import numpy as np
import pytest
from flax import nnx

from xvla_jax.models import action_space, flow, xvla
from xvla_jax.training import fake_data


def _cfg(shift: float):
    return model_fixtures.tiny_conv_config(action_mode="auto", real_action_dim=4, flow_time_shift=shift)


def test_shift_maps_the_unit_interval_onto_itself_monotonically_toward_noise():
    t = jnp.linspace(0.0, 1.0, 101)
    np.testing.assert_array_equal(np.asarray(flow.shift_time(t, 1.0)), np.asarray(t))
    s3 = np.asarray(flow.shift_time(t, 3.0))
    assert s3[0] == 0.0 and s3[-1] == pytest.approx(1.0)
    assert np.all(np.diff(s3) > 0) and np.all(s3[1:-1] > np.asarray(t)[1:-1])
    np.testing.assert_allclose(s3[50], 0.75, rtol=1e-6)  # 3·0.5 / (1 + 2·0.5)
    # the stratified draws keep covering [0, 1) once each, now mostly on the noise side
    shifted = np.asarray(flow.shift_time(flow.stratified_time(jax.random.key(0), 64), 3.0))
    assert shifted.min() >= 0.0 and shifted.max() < 1.0 and (shifted > 0.5).mean() == pytest.approx(0.75, abs=0.03)


def test_the_loss_is_the_flow_loss_at_the_shifted_times():
    b, shift = 3, 3.0
    model = xvla.create(_cfg(shift))
    batch = fake_data.make_batch(_cfg(shift), b, vocab=8)
    rng = jax.random.key(1)

    @nnx.jit
    def both(model, batch):
        got, _ = model.compute_loss(rng, batch, train=False)
        # the same draws by hand (compute_loss's rng split), with the times shifted
        r_t, r_noise, _, _ = jax.random.split(rng, 4)
        obs, actions = batch.observation, batch.actions.astype(jnp.float32)
        vl, aux, state = model.encode_observation(obs, train=False, with_state=True)
        t = flow.shift_time(flow.stratified_time(r_t, b), shift)
        x_t = flow.interpolate(actions, jax.random.normal(r_noise, actions.shape, jnp.float32), t)
        pred = model.denoise(obs, vl, aux, x_t, t, state=state, train=False)
        want, _ = action_space.loss("auto", pred, actions, batch.action_mask, real_dim=4)
        model.cfg = _cfg(1.0)
        unshifted, _ = model.compute_loss(rng, batch, train=False)
        return got, want, unshifted

    got, want, unshifted = both(model, batch)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-7)
    assert not np.allclose(np.asarray(got), np.asarray(unshifted))


@pytest.mark.parametrize("shift", [0.0, -1.0])
def test_a_non_positive_shift_is_refused(shift):
    with pytest.raises(ValueError, match="flow_time_shift"):
        _cfg(shift)
