"""conv_text `keypoints_to_action`: every view's keypoint (x, y) reach the action tokens beside the proprio."""

import jax
import jax.numpy as jnp
import model_fixtures
import numpy as np
import pytest
from flax import nnx

from xvla_jax.models import conv_encoder, xvla
from xvla_jax.training import fake_data

ENC = dict(model_fixtures.CONV_ENCODER, channels=(8, 16), strides=(2, 2))


def _cfg(on: bool):
    return model_fixtures.tiny_conv_config(dict(ENC, keypoints_to_action=on))


def _param_shapes(model) -> dict[str, tuple[int, ...]]:
    flat = jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.Param).to_pure_dict())
    return {jax.tree_util.keystr(k): tuple(v.shape) for k, v in flat}


@nnx.jit(static_argnums=2)
def _probe(model, obs, use_state: bool):
    """Keypoint state from the encoder, and the denoised chunk with that state and with the state + 0.5."""
    vl, aux, state = model.encode_observation(obs, with_state=True)
    x = jnp.zeros((obs.batch_size, model.cfg.transformer.num_actions, model.cfg.transformer.dim_action))
    t = jnp.full((obs.batch_size,), 0.5)
    if not use_state:  # switch off: no state, and one handed in anyway must not matter
        assert state is None
        moved = model.denoise(obs, vl, aux, x, t, state=jnp.full((obs.batch_size, 8), 0.5))
        return jnp.zeros(()), model.denoise(obs, vl, aux, x, t), moved
    _, xy = model.encoder.image_tokens_and_keypoints(xvla.normalize_images(obs.images[:, 0]))
    gap = jnp.max(jnp.abs(state - xy.reshape(xy.shape[0], -1)))
    return gap, model.denoise(obs, vl, aux, x, t, state=state), model.denoise(obs, vl, aux, x, t, state=state + 0.5)


def test_keypoints_reach_the_action_tokens_only_when_switched_on():
    on, off = xvla.create(_cfg(True)), xvla.create(_cfg(False))
    shapes_on, shapes_off = _param_shapes(on), _param_shapes(off)
    assert shapes_on.keys() == shapes_off.keys()  # same parameter paths: only the action encoder widens
    widened = {k for k in shapes_on if shapes_on[k] != shapes_off[k]}
    assert widened == {"['transformer']['action_encoder']['kernel']"}, widened
    assert shapes_on[next(iter(widened))][1] == shapes_off[next(iter(widened))][1] + 2 * ENC["keypoints"]
    obs = fake_data.make_batch(_cfg(True), 2, vocab=8).observation

    gap, out, moved = _probe(on, obs, True)
    assert float(gap) < 1e-6  # the state is the main view's spatial-softmax (x, y), flattened
    assert float(jnp.max(jnp.abs(moved - out))) > 1e-3  # ... and it reaches the action tokens

    _, out, moved = _probe(off, obs, False)
    np.testing.assert_array_equal(np.asarray(moved), np.asarray(out))
    with pytest.raises(ValueError, match="keypoints_to_action=True needs keypoints > 0"):
        fields = {k: v for k, v in ENC.items() if k != "kind"}
        conv_encoder.config_from_dict(dict(fields, keypoints=0, keypoints_to_action=True))


@nnx.jit
def _two_view_state(model, obs):
    _, _, state = model.encode_observation(obs, with_state=True)
    per_view = [model.encoder.image_tokens_and_keypoints(xvla.normalize_images(obs.images[:, v]))[1] for v in (0, 1)]
    return state, jnp.concatenate([xy.reshape(xy.shape[0], -1) for xy in per_view], axis=-1)


def test_two_views_hand_both_views_keypoints_to_the_action_tokens():
    cfg = model_fixtures.tiny_conv_config(dict(ENC, keypoints_to_action=True), num_views=2)
    model = xvla.create(cfg)
    kernel = model.transformer.action_encoder.kernel
    one_view = xvla.create(_cfg(True)).transformer.action_encoder.kernel
    assert kernel.shape[1] == one_view.shape[1] + 2 * ENC["keypoints"]  # a second view's (x, y) more
    obs = fake_data.make_batch(cfg, 3, vocab=8).observation
    state, expected = _two_view_state(model, obs)
    assert state.shape == (3, 2 * 2 * ENC["keypoints"])
    np.testing.assert_allclose(np.asarray(state), np.asarray(expected), atol=1e-6)  # main view's, then the aux's

    mask = np.array(obs.image_mask)
    mask[:, 1] = False  # a missing aux view: zeros, not its keypoints
    state, _ = _two_view_state(model, obs.replace(image_mask=mask))
    assert float(jnp.max(jnp.abs(state[:, 2 * ENC["keypoints"] :]))) == 0.0
    assert float(jnp.max(jnp.abs(state[:, : 2 * ENC["keypoints"]]))) > 0.0
    loss = nnx.jit(lambda m, b: m.compute_loss(jax.random.key(0), b)[0])(model, fake_data.make_batch(cfg, 3, vocab=8))
    assert np.all(np.isfinite(np.asarray(loss)))
