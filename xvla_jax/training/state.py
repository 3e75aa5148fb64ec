"""TrainState and its sharded creation (shapes from `eval_shape`, never materialize-then-reshard).

`params` is the trainable pytree (the model's pure param dict for full training; adapters + fully-trained
modules for LoRA) and `frozen` the rest (empty for full training). `assemble(params, frozen)` rebuilds the
model's pure param dict; `nnx.merge(graphdef, that)` gives the model inside the jitted step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct
from jax.sharding import Mesh

from xvla_jax import pytree as _pytree
from xvla_jax import sharding as _sharding
from xvla_jax import xla_compile
from xvla_jax.models import config as _config
from xvla_jax.models import xvla as _xvla
from xvla_jax.training import ema as _ema
from xvla_jax.training import optimizer as _optimizer
from xvla_jax.training import schedule as _schedule

Assemble = Callable[[Any, Any], Any]


def full_assemble(params, frozen):
    """Full training: the trainable tree is the model's param dict."""
    del frozen
    return params


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer updates applied
    params: Any  # trainable pure dict
    opt_state: Any
    rng: jax.Array  # uint32[2] raw key; step s uses fold_in(rng, s) (resume-exact randomness)
    frozen: Any = struct.field(default_factory=dict)  # frozen params (LoRA base); {} for full training
    ema: Any = struct.field(default_factory=dict)  # EMA of `params` (training/ema.py); {} when off


@dataclasses.dataclass
class Setup:
    """Everything the loop needs that is derived from config + mesh, computed once."""

    model_cfg: _config.XVLAConfig
    mesh: Mesh
    rules: tuple  # logical → mesh axes for params and the batch
    activation_rules: tuple  # logical → mesh axes for `layers.constrain` activation hints
    graphdef: Any
    tx: optax.GradientTransformation
    schedule: _schedule.ScheduleConfig
    assemble: Assemble
    abstract: TrainState  # ShapeDtypeStructs with shardings
    shardings: TrainState  # NamedSharding tree
    model_param_shapes: Any  # model's pure dict of ShapeDtypeStruct
    model_param_shardings: Any  # and their shardings (what `params` checkpoints / eval use)
    ema_decay: float = 0.0  # > 0: the step keeps an EMA of the params (training/ema.py)


def model_abstract(cfg: _config.XVLAConfig) -> tuple[Any, Any, Any]:
    """(graphdef, pure dict of ShapeDtypeStruct, pure dict of logical specs) without allocating."""
    model = _xvla.abstract(cfg)
    graphdef, params = nnx.split(model, nnx.Param)
    return graphdef, params.to_pure_dict(), _sharding.logical_specs(params)


def _with_sharding(shapes, shardings):
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), shapes, shardings)


def setup(
    cfg: _config.XVLAConfig,
    opt: _optimizer.OptimizerConfig,
    mesh: Mesh,
    rules,
    *,
    activation_rules=_sharding.DEFAULT_ACTIVATION_RULES,
    min_bytes: int = _sharding.DEFAULT_MIN_BYTES,
    replicate=_sharding.DEFAULT_REPLICATE,
    split=None,
    ema_decay: float = 0.0,
) -> Setup:
    """Abstract state + shardings. `split(model_shapes, model_specs) -> (trainable_shapes, trainable_specs,
    frozen_shapes, frozen_specs, assemble)` customizes the trainable set (LoRA); default: train everything."""
    rules = tuple(tuple(r) for r in rules)
    activation_rules = tuple(tuple(r) for r in activation_rules)
    graphdef, shapes, specs = model_abstract(cfg)
    model_sh = _sharding.param_shardings(specs, shapes, mesh, rules, min_bytes=min_bytes, replicate=replicate)
    if split is None:
        train_shapes, train_sh, frozen_shapes, frozen_sh, assemble = shapes, model_sh, {}, {}, full_assemble
    else:
        train_shapes, train_sh, frozen_shapes, frozen_sh, assemble = split(shapes, model_sh)
    tx = _optimizer.make(opt, train_shapes)
    opt_shapes = jax.eval_shape(tx.init, train_shapes)
    opt_sh = _sharding.derived_shardings(opt_shapes, train_sh, mesh)
    rep = _sharding.replicated(mesh)
    ema_decay = _ema.check_decay(ema_decay)
    if ema_decay and split is not None:
        raise ValueError("config.ema.decay > 0 is for full training; LoRA (config.lora.enabled) has no EMA")
    ema_sh = train_sh if ema_decay else {}
    shardings = TrainState(step=rep, params=train_sh, opt_state=opt_sh, rng=rep, frozen=frozen_sh, ema=ema_sh)
    abstract = TrainState(
        step=jax.ShapeDtypeStruct((), jnp.int32, sharding=rep),
        params=_with_sharding(train_shapes, train_sh),
        opt_state=_with_sharding(opt_shapes, opt_sh),
        rng=jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=rep),
        frozen=_with_sharding(frozen_shapes, frozen_sh),
        ema=_with_sharding(train_shapes, train_sh) if ema_decay else {},
    )
    return Setup(
        model_cfg=cfg,
        mesh=mesh,
        rules=rules,
        activation_rules=activation_rules,
        graphdef=graphdef,
        tx=tx,
        schedule=opt.schedule,
        assemble=assemble,
        abstract=abstract,
        shardings=shardings,
        model_param_shapes=shapes,
        model_param_shardings=model_sh,
        ema_decay=ema_decay,
    )


def init_model_params(s: Setup, seed: int, *, only: Callable[[str], bool] | None = None) -> Any:
    """Fresh model params created directly in their shardings (jit with out_shardings).

    `only(path)`: compute just those parameters (the others are returned as their `ShapeDtypeStruct`s), with the
    values the full init gives them: XLA drops the unused initializers from the program. A fine-tuning start
    needs only the per-domain tables' fresh rows; at 0.9B the full init is ~8 s of compile and ~10 s of
    random-number generation on 2 CPU cores.
    """
    cfg = s.model_cfg

    def init():
        with nnx.use_eager_sharding(False):
            model = _xvla.XVLA(cfg, rngs=nnx.Rngs(seed))
        params = nnx.state(model, nnx.Param).to_pure_dict()
        return params if only is None else {k: v for k, v in _pytree.tree_paths(params).items() if only(k)}

    with jax.set_mesh(s.mesh):
        if only is None:
            return xla_compile.jit(init, out_shardings=s.model_param_shardings)()
        shardings = {k: v for k, v in _pytree.tree_paths(s.model_param_shardings).items() if only(k)}
        computed = xla_compile.jit(init, out_shardings=shardings)()
    return jax.tree_util.tree_map_with_path(lambda p, x: computed.get(_pytree.path_str(p), x), s.model_param_shapes)


def create(s: Setup, model_params: Any, seed: int, *, to_trainable=None) -> TrainState:
    """TrainState at step 0 from the model's params (fresh or pretrained), placed per `s.shardings`.

    `to_trainable(model_params) -> (trainable, frozen)` matches `setup(split=...)` (LoRA); default: all trainable.
    """
    if to_trainable is None:
        params, frozen = model_params, {}
    else:
        params, frozen = to_trainable(model_params)
    params = jax.device_put(params, s.shardings.params)
    frozen = jax.device_put(frozen, s.shardings.frozen)
    with jax.set_mesh(s.mesh):
        opt_state = xla_compile.jit(s.tx.init, out_shardings=s.shardings.opt_state)(params)
    rep = s.shardings.step
    ema = {}
    if s.ema_decay:
        with jax.set_mesh(s.mesh):
            ema = xla_compile.jit(_ema.init, out_shardings=s.shardings.ema)(params)
    return TrainState(
        step=jax.device_put(jnp.zeros((), jnp.int32), rep),
        params=params,
        opt_state=opt_state,
        rng=jax.device_put(jax.random.key_data(jax.random.key(seed)).astype(jnp.uint32), rep),
        frozen=frozen,
        ema=ema,
    )


def model_params(s: Setup, state: TrainState) -> Any:
    """The model's pure param dict (LoRA: merged; with an EMA: the EMA, what eval uses) on the training mesh."""
    if s.ema_decay:
        return state.ema
    if s.assemble is full_assemble:
        return state.params
    with jax.set_mesh(s.mesh):
        return xla_compile.jit(s.assemble, out_shardings=s.model_param_shardings)(state.params, state.frozen)
