"""The state side of a training run: mesh, setup (with the LoRA split), initial params and checkpoint items.

mesh = run_state.make_mesh(exp.mesh)
setup, to_trainable = run_state.make_setup(exp, mesh)
params, how = run_state.init_params(exp.init, setup, exp.seed)        # fresh, or from exp.init.workdir
mgr.save(step, params=run_state.params_item(exp.lora, setup, state),
         train_state=run_state.train_state_item(state, exp.lora is not None), ...)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from jax.sharding import Mesh

from xvla_jax import loading as _loading
from xvla_jax import lora as _lora
from xvla_jax import sharding as _sharding
from xvla_jax.models import config as _model_config
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import finetune as _finetune
from xvla_jax.training import state as _state

ToTrainable = Callable[[Any], tuple[Any, Any]]


def make_mesh(mc: _experiment.MeshConfig) -> Mesh:
    if mc.devices and jax.process_count() > 1:
        raise ValueError("config.mesh_devices is for single-process runs; leave it 0 with several processes")
    return _sharding.make_mesh(list(mc.axes), devices=jax.devices()[: mc.devices] if mc.devices else None)


def lora_hooks(lr: _experiment.LoraRun | None, mcfg: _model_config.XVLAConfig, seed: int):
    """(split, to_trainable) hooks of `state.setup` / `state.create` for LoRA; (None, None) for full training."""
    if lr is None:
        return None, None
    specs = _state.model_abstract(mcfg)[2]
    return _lora.make_split(lr.config, specs), lambda p: _lora.to_trainable(p, lr.config, specs, seed=seed)


def make_setup(exp: _experiment.Experiment, mesh: Mesh) -> tuple[_state.Setup, ToTrainable | None]:
    """The training `Setup` of the experiment on `mesh`, and the LoRA `to_trainable` hook (None: full training)."""
    split, to_trainable = lora_hooks(exp.lora, exp.model, exp.seed)
    setup = _state.setup(
        exp.model,
        exp.optimizer,
        mesh,
        list(exp.mesh.rules),
        activation_rules=list(exp.mesh.activation_rules),
        min_bytes=exp.mesh.min_bytes,
        replicate=list(exp.mesh.replicate),
        split=split,
        ema_decay=exp.ema.decay,
    )
    return setup, to_trainable


def init_params(ini: _experiment.InitConfig, setup: _state.Setup, seed: int) -> tuple[Any, str]:
    """Model params: fresh, or from `ini.workdir` (domain rows adapted); returns (params, description)."""
    if not ini.workdir:
        return _state.init_model_params(setup, seed), "fresh init"
    # from a checkpoint, only the per-domain tables need fresh values (rows it lacks, fresh_domains)
    fresh = _state.init_model_params(setup, seed, only=_finetune.needs_fresh_values)
    pre = _loading.load(ini.workdir, ini.step)
    where = f"init checkpoint {ini.workdir} step {pre.step}"
    host = _finetune.adapt(
        jax.device_get(fresh),
        jax.device_get(pre.params),
        fresh_domains=list(ini.fresh_domains),
        copy_domains=dict(ini.copy_domains),
        where=where,
    )
    return jax.device_put(host, setup.model_param_shardings), f"init from {ini.workdir} step {pre.step}"


def train_state_item(state: _state.TrainState, lora: bool) -> dict:
    """The `train_state` checkpoint item (LoRA: the trainable tree lives here, the params item is the model's)."""
    item = {"step": state.step, "rng": state.rng, "opt_state": state.opt_state}
    if lora:
        item["trainable"] = state.params
    if state.ema:  # the `params` item holds the EMA (what eval/serving use); the optimizer's weights live here
        item["online_params"] = state.params
    return item


def params_item(lr: _experiment.LoraRun | None, setup: _state.Setup, state: _state.TrainState):
    """The `params` checkpoint item: the model's params (LoRA merged; with an EMA: the average), or the adapters
    of an adapters-only run."""
    if setup.ema_decay:
        return state.ema
    if lr is None:
        return state.params
    if lr.adapters_only:
        return _lora.adapter_params(state.params)
    return _state.model_params(setup, state)


def abstract_params_item(lr: _experiment.LoraRun | None, setup: _state.Setup):
    """The restore target of `params_item` (shapes + shardings)."""
    if lr is None:
        return setup.abstract.params
    if lr.adapters_only:
        return _lora.adapter_params(setup.abstract.params)
    return jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
        setup.model_param_shapes,
        setup.model_param_shardings,
    )


def resumed_state(
    lr: _experiment.LoraRun | None,
    ini: _experiment.InitConfig,
    setup: _state.Setup,
    to_trainable: ToTrainable | None,
    params: Any,
    ts: dict,
    seed: int,
) -> _state.TrainState:
    """The TrainState of a restored step (LoRA: the frozen base is rebuilt from the init, as at the start; with an
    EMA: `params` is the average and the online weights come from the train state)."""
    if lr is None:
        ema, params = (params, ts["online_params"]) if setup.ema_decay else ({}, params)
        return _state.TrainState(step=ts["step"], params=params, opt_state=ts["opt_state"], rng=ts["rng"], ema=ema)
    frozen_params, _ = init_params(ini, setup, seed)
    _, frozen = to_trainable(frozen_params)
    return _state.TrainState(
        step=ts["step"],
        params=ts["trainable"],
        opt_state=ts["opt_state"],
        rng=ts["rng"],
        frozen=jax.device_put(frozen, setup.shardings.frozen),
    )
