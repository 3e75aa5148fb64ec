import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from xvla_jax.models import action_space, flow


def test_stratified_time_is_one_offset_plus_even_strata():
    key = jax.random.key(0)
    t = np.asarray(flow.stratified_time(key, 8))
    u = float(jax.random.uniform(key, ()))
    np.testing.assert_allclose(t, np.mod(u + np.arange(8) / 8, 1 - 1e-5), rtol=1e-6)
    assert np.all((t >= 0) & (t < 1 - 1e-5))
    # One sample per stratum [i/8, (i+1)/8).
    assert sorted(np.floor(t * 8).astype(int)) == list(range(8))


def test_interpolation_is_noise_at_t1_and_data_at_t0():
    a = jnp.ones((2, 3, 4))
    e = -jnp.ones((2, 3, 4))
    x = flow.interpolate(a, e, jnp.array([1.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(x[0]), -1.0)
    np.testing.assert_array_equal(np.asarray(x[1]), 1.0)


@pytest.mark.parametrize("shift", [1.0, 4.0])
def test_sampler_equals_a_plain_python_loop_of_the_recursion(shift):
    noise = jax.random.normal(jax.random.key(0), (2, 3, 4))
    w = jax.random.normal(jax.random.key(1), (4, 4))

    def f(x_t, t):
        return jnp.tanh(x_t @ w) * (1 + t[:, None, None])

    steps = 7
    got = np.asarray(jax.jit(lambda n: flow.sample(f, n, steps, shift))(noise))
    a_hat = jnp.zeros_like(noise)
    for i in range(steps, 0, -1):
        t = shift * (i / steps) / (1 + (shift - 1) * (i / steps))  # shift 1: i / steps, the reference's times
        a_hat = f(t * noise + (1 - t) * a_hat, jnp.full((2,), t))
    np.testing.assert_allclose(got, np.asarray(a_hat), rtol=1e-5, atol=1e-6)


def test_sampler_rejects_zero_steps():
    with pytest.raises(ValueError, match="num_steps"):
        flow.sample(lambda x, t: x, jnp.zeros((1, 2, 3)), 0)


def _target(b=2, t=3):
    return np.random.default_rng(0).uniform(-1, 1, (b, t, 20)).astype(np.float32)


def _gripper_logits_for(target):
    """Logits whose BCE against the target is known: zero logits give ln 2 per entry."""
    p = target.copy()
    p[..., action_space.GRIPPER_IDX] = 0.0
    return p


def test_ee6d_loss_position_part_is_500_times_per_arm_mse():
    y = _target()
    y[..., action_space.GRIPPER_IDX] = 1.0
    pred = _gripper_logits_for(y)
    pred[..., 0:3] += 0.1  # error on the left arm's xyz only
    loss, parts = action_space.ee6d_loss(jnp.asarray(pred), jnp.asarray(y))
    # torch: (MSE(left xyz) + MSE(right xyz)) * 500 = (0.01 + 0) * 500
    np.testing.assert_allclose(np.asarray(parts["position_loss"]), 5.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(parts["rotate6d_loss"]), 0.0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(parts["gripper_loss"]), math.log(2), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(loss), 5.0 + math.log(2), rtol=1e-5)


def test_ee6d_loss_rotation_part_is_10_times_per_arm_mse():
    y = _target()
    pred = _gripper_logits_for(y)
    pred[..., action_space.ROT_IDX] -= 0.2
    _, parts = action_space.ee6d_loss(jnp.asarray(pred), jnp.asarray(y))
    np.testing.assert_allclose(np.asarray(parts["rotate6d_loss"]), (0.04 + 0.04) * 10, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(parts["position_loss"]), 0.0, atol=1e-10)


def test_ee6d_gripper_part_is_mean_bce_with_logits():
    y = _target()
    y[..., 9] = 1.0
    y[..., 19] = 0.0
    pred = y.copy()
    pred[..., 9] = 2.0
    pred[..., 19] = -1.0
    _, parts = action_space.ee6d_loss(jnp.asarray(pred), jnp.asarray(y))
    bce = lambda z, t: max(z, 0) - z * t + math.log1p(math.exp(-abs(z)))
    np.testing.assert_allclose(np.asarray(parts["gripper_loss"]), (bce(2.0, 1.0) + bce(-1.0, 0.0)) / 2, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(parts["position_loss"]), 0.0, atol=1e-10)


def test_batch_mean_of_per_sample_loss_equals_the_reference_batch_loss():
    r = np.random.default_rng(1)
    y, p = r.normal(size=(4, 5, 20)), r.normal(size=(4, 5, 20))
    y[..., action_space.GRIPPER_IDX] = r.uniform(size=(4, 5, 2))
    loss, _ = action_space.ee6d_loss(jnp.asarray(p), jnp.asarray(y))
    mse = lambda s: np.mean((p[..., s] - y[..., s]) ** 2)
    z, t = p[..., [9, 19]], y[..., [9, 19]]
    bce = np.mean(np.maximum(z, 0) - z * t + np.log1p(np.exp(-np.abs(z))))
    ref = 500 * (mse(slice(0, 3)) + mse(slice(10, 13))) + 10 * (mse(slice(3, 9)) + mse(slice(13, 19))) + bce
    np.testing.assert_allclose(float(jnp.mean(loss)), ref, rtol=1e-5)


def test_auto_loss_uses_only_real_dims_and_the_mask():
    y = np.zeros((2, 3, 20), np.float32)
    p = np.zeros((2, 3, 20), np.float32)
    p[..., 7:] = 5.0  # beyond real_dim=7: ignored
    p[0, :, 0] = 1.0
    mask = np.ones((2, 3, 20), bool)
    loss, parts = action_space.auto_loss(jnp.asarray(p), jnp.asarray(y), jnp.asarray(mask), real_dim=7)
    np.testing.assert_allclose(np.asarray(loss), [100.0 * 3 / 21, 0.0], rtol=1e-6)
    mask[0, :, 0] = False
    loss, _ = action_space.auto_loss(jnp.asarray(p), jnp.asarray(y), jnp.asarray(mask), real_dim=7)
    np.testing.assert_allclose(np.asarray(loss), [0.0, 0.0], atol=1e-7)


def test_pre_and_post_processing_touch_only_the_gripper_channels():
    x = jnp.ones((1, 2, 20))
    a, p = action_space.preprocess("ee6d", x, jnp.ones((1, 20)))
    assert float(a[..., 9].sum() + a[..., 19].sum() + p[..., 9].sum() + p[..., 19].sum()) == 0
    assert float(a.sum()) == 2 * 18 and float(p.sum()) == 18
    out = np.asarray(action_space.postprocess("ee6d", jnp.zeros((1, 2, 20))))
    assert np.all(out[..., [9, 19]] == 0.5) and np.all(np.delete(out, [9, 19], -1) == 0)
    np.testing.assert_array_equal(np.asarray(action_space.postprocess("auto", x)), np.asarray(x))
