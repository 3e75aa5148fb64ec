"""Pure train and eval steps: `(state, batch, total_steps) -> (state, metrics)`, jitted once by `compile_*`.

Both are module-level functions of explicit arguments (graphdef, optimizer, schedule, assemble) so tests and
the AOT memory planner (`xvla_jax.inspect`) compile exactly what the loop runs. The LR schedule's length is an
input of the train step (`total_steps_input`), not a constant of its program: the budget's refits
(training/budget.py) and a resume with another `num_steps` run the program already compiled (or cached).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import sharding as _sharding
from xvla_jax import xla_compile
from xvla_jax.training import ema as _ema
from xvla_jax.training import optimizer as _optimizer
from xvla_jax.training import schedule as _schedule
from xvla_jax.training import state as _state


def train_step(
    graphdef,
    tx: optax.GradientTransformation,
    sched: _schedule.ScheduleConfig,
    assemble,
    param_shardings: Any,
    state: _state.TrainState,
    batch: _batch.Batch,
    total_steps: jax.Array,
    *,
    ema_decay: float = 0.0,
) -> tuple[_state.TrainState, dict[str, jax.Array]]:
    """One optimizer update on the batch-mean flow-matching loss (+ the EMA update when `ema_decay` > 0), at the
    LR of `sched` over `total_steps` steps (int32 scalar); metrics are replicated scalars. `param_shardings`
    (those of `state.params`) lets the two global norms sum the small replicated leaves in one pass."""
    rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)

    def loss_fn(params):
        model = nnx.merge(graphdef, assemble(params, state.frozen))
        loss, parts = model.compute_loss(rng, batch, train=True)
        return jnp.mean(loss), {k: jnp.mean(v) for k, v in parts.items()}

    (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    grad_norm = _optimizer.global_norm(grads, param_shardings)  # a metric and the clip's: traced once
    updates, opt_state = tx.update(grads, state.opt_state, state.params, total_steps=total_steps, grad_norm=grad_norm)
    params = optax.apply_updates(state.params, updates)
    metrics = {
        "loss": loss,
        **parts,
        "grad_norm": grad_norm,
        "param_norm": _optimizer.global_norm(params, param_shardings),
    }
    for g, lr in _schedule.group_lrs(state.step, sched, total_steps).items():
        metrics[f"lr/{g}"] = lr
    new = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
    if ema_decay:
        new = new.replace(ema=_ema.update(state.ema, params, state.step, ema_decay))
    return new, metrics


def eval_step(
    graphdef, model_params: Any, batch: _batch.Batch, rng: jax.Array, *, num_steps: int = 10
) -> dict[str, jax.Array]:
    """Per-sample l1 of a `num_steps` sampled chunk vs the target (mean over real entries) and domain ids."""
    model = nnx.merge(graphdef, model_params)
    pred = model.sample_actions(jax.random.wrap_key_data(rng), batch.observation, num_steps=num_steps)
    mask = batch.action_mask.astype(jnp.float32)
    if model.cfg.action_mode == "auto":
        mask = mask * (jnp.arange(mask.shape[-1]) < model.cfg.real_action_dim)
    err = jnp.abs(pred - batch.actions.astype(jnp.float32)) * mask
    b = err.shape[0]
    l1 = jnp.sum(err.reshape(b, -1), -1) / jnp.maximum(jnp.sum(mask.reshape(b, -1), -1), 1.0)
    return {"l1": l1, "domain_id": batch.observation.domain_id}


def abstract_batch(s: _state.Setup, batch_size: int) -> _batch.Batch:
    spec = s.model_cfg.inputs_spec(batch_size)
    bs = _sharding.batch_sharding(s.mesh, s.rules)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=bs), spec)


def total_steps_input(s: _state.Setup, total_steps: int | None = None) -> jax.Array:
    """The train step's `total_steps` argument: `total_steps` (default the config's `s.schedule.total_steps`) as
    a replicated int32 scalar on `s.mesh` (built per process, so it works on any number of processes)."""
    n = int(s.schedule.total_steps if total_steps is None else total_steps)
    if not 0 < n < 2**31:
        raise ValueError(f"the LR schedule's total_steps={n} must be in [1, 2**31)")
    return jax.make_array_from_callback((), _sharding.replicated(s.mesh), lambda _: np.asarray(n, np.int32))


def jit_train_step(s: _state.Setup, batch_size: int):
    """`jax.jit` of the train step with pinned in/out shardings and the state donated (not yet traced)."""
    fn = functools.partial(
        train_step, s.graphdef, s.tx, s.schedule, s.assemble, s.shardings.params, ema_decay=s.ema_decay
    )
    rep = _sharding.replicated(s.mesh)
    bsh = jax.tree.map(lambda x: x.sharding, abstract_batch(s, batch_size))
    return jax.jit(fn, in_shardings=(s.shardings, bsh, rep), out_shardings=(s.shardings, rep), donate_argnums=0)


def lower_train_step(s: _state.Setup, batch_size: int):
    """The jitted train step lowered for `batch_size` (traced under the mesh and activation rules)."""
    total = jax.ShapeDtypeStruct((), jnp.int32, sharding=_sharding.replicated(s.mesh))
    with jax.set_mesh(s.mesh), nnx.logical_axis_rules(list(s.activation_rules)):
        return jit_train_step(s, batch_size).lower(s.abstract, abstract_batch(s, batch_size), total)


def compile_train_step(s: _state.Setup, batch_size: int):
    """AOT-compiled train step: calling it with other shapes/shardings fails instead of recompiling."""
    return xla_compile.compile(lower_train_step(s, batch_size))


def compile_eval_step(s: _state.Setup, batch_size: int, *, num_steps: int = 10):
    fn = functools.partial(eval_step, s.graphdef, num_steps=num_steps)
    rep = _sharding.replicated(s.mesh)
    bsh = _sharding.batch_sharding(s.mesh, s.rules)
    ab = abstract_batch(s, batch_size)
    params = jax.tree.map(
        lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), s.model_param_shapes, s.model_param_shardings
    )
    jitted = jax.jit(
        fn, in_shardings=(s.model_param_shardings, jax.tree.map(lambda _: bsh, ab), rep), out_shardings=rep
    )
    with jax.set_mesh(s.mesh), nnx.logical_axis_rules(list(s.activation_rules)):
        return xla_compile.compile(jitted.lower(params, ab, jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=rep)))


def put_batch(s: _state.Setup, host_batch: _batch.Batch) -> _batch.Batch:
    """Process-local numpy batch → global sharded arrays (multi-host ready)."""
    bsh = _sharding.batch_sharding(s.mesh, s.rules)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(bsh, x), host_batch)
