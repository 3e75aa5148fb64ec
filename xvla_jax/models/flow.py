"""Flow matching as the X-VLA code does it (`models/modeling_xvla.py` of github.com/2toINF/X-VLA; docs/xvla.md), which differs from the paper's equations.

- Interpolation `x_t = t·ε + (1−t)·A`: t = 1 is noise, t = 0 data (paper: `(1−t)A⁰ + tA`, t = 1 data).
- The network predicts the clean chunk Â (x0-prediction) and is trained against A (paper: velocity A − A⁰).
- t is stratified: one u ~ U(0, 1) per batch, `t_i = (u + i/b) mod (1 − 1e-5)` (paper: t ~ U(0, 1)).
  (Our option `model.flow_time_shift` maps those through `shift_time`, and the sampler's times too; off by default.)
- Sampler: one x1 ~ N(0, I), Â = 0; for i = steps..1: t = i/steps, x_t = t·x1 + (1−t)·Â, Â = f(x_t, t).
  The same x1 is reused at every step (a re-interpolation, not an Euler step on a re-estimated noise).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

T_MAX = 1.0 - 1e-5


def stratified_time(rng: jax.Array, batch_size: int) -> jax.Array:
    """`[b]` flow times covering [0, 1) evenly with one shared random offset."""
    u = jax.random.uniform(rng, ())
    return jnp.mod(u + jnp.arange(batch_size, dtype=jnp.float32) / batch_size, T_MAX)


def shift_time(t: jax.Array, shift: float) -> jax.Array:
    """Monotone map of [0, 1] onto itself, t' = s·t / (1 + (s − 1)·t); s > 1 moves times toward 1 (noise)."""
    if shift == 1.0:
        return t
    return shift * t / (1.0 + (shift - 1.0) * t)


def interpolate(actions: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """x_t = t·noise + (1−t)·actions, t `[b]` broadcast over `[b t a]`."""
    t = t[:, None, None]
    return t * noise + (1.0 - t) * actions


def sample(
    denoise: Callable[[jax.Array, jax.Array], jax.Array], noise: jax.Array, num_steps: int, time_shift: float = 1.0
) -> jax.Array:
    """Run the fixed-noise sampler; `denoise(x_t [b t a], t [b]) -> Â [b t a]`. Static `num_steps`.

    The times are `i / num_steps` (the reference), mapped through `shift_time` when the model was trained on
    shifted times (`time_shift`, as the sampler of Esser et al. uses the training shift): the steps then sit where
    the training times were.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    b = noise.shape[0]

    def body(k, a_hat):
        t = shift_time((num_steps - k).astype(jnp.float32) / num_steps, time_shift)  # k = 0 → t = 1
        x_t = t * noise + (1.0 - t) * a_hat
        return denoise(x_t, jnp.full((b,), t, jnp.float32)).astype(noise.dtype)

    return jax.lax.fori_loop(0, num_steps, body, jnp.zeros_like(noise))
