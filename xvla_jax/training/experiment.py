"""The experiment: one typed config built from the `ml_collections` dict at start-up, validated once.

    exp = experiment.from_config(config)      # every out-of-range value, unknown key and bad model setting fails here
    exp.model       XVLAConfig          the model (and the owner of num_views / image_size / text_len / chunk length)
    exp.optimizer   OptimizerConfig     with the schedule; total_steps defaults to num_steps
    exp.mesh        MeshConfig          axes, device count, sharding rules
    exp.data        DataSource          what to read (resolved against the model by `training.data_setup`)
    exp.checkpoint  CheckpointConfig    exp.eval  EvalConfig    exp.init  InitConfig    exp.lora  LoraRun | None
    exp.ema         EmaConfig           an average of the weights for the checkpoint's params

The helpers of a run take the part they need, so a setting travels downhill from here instead of each helper
re-reading the dict. The data side never states the model's input sizes: `DataSource.resolve_fields` derives
them from `exp.model` (one owner per fact); a config that sets them under `data` is refused.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

import ml_collections

from xvla_jax import config_keys
from xvla_jax import lora as _lora
from xvla_jax.data import config as _data_config
from xvla_jax.models import config as _model_config
from xvla_jax.training import config_values as _config_values
from xvla_jax.training import ema as _ema
from xvla_jax.training import optimizer as _optimizer

# DataConfig fields the model owns: `DataSource.resolve_fields` sets them from the model config.
MODEL_OWNED_DATA_FIELDS = ("image_size", "text_len", "num_views", "num_domains", "chunk_len", "seed")
# Keys of `config.data` that steer the run rather than the DataConfig.
RUN_DATA_KEYS = ("domains_json", "prefetch", "num_shards")
LORA_KEYS = ("enabled", "rank", "alpha", "adapters_only")
# Every top-level key of a trainer config (config_defaults.base_config).
TOP_KEYS = (
    "model", "seed", "batch_size", "num_steps", "max_minutes", "optimizer", "mesh", "mesh_devices", "sharding_rules",
    "activation_rules", "sharding_min_bytes", "sharding_replicate", "data", "synthetic", "fake_data", "skips",
    "init", "lora", "ema", "compile_cache", "log_every", "progress_bar", "tensorboard", "checkpoint", "eval",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    axes: tuple[tuple[str, int], ...]  # (name, size); one -1 fills the device count
    devices: int  # use only the first N devices (single process; 0 = all)
    rules: tuple[tuple, ...]  # params + batch: logical → mesh axes
    activation_rules: tuple[tuple, ...]  # activation hints
    min_bytes: int  # smaller params are replicated
    replicate: tuple[str, ...]  # path regexes of params always replicated


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    dir: str = ""  # generated there when missing (relative: inside the workdir); "" = none
    episodes: int = 48
    image_size: int = 64


@dataclasses.dataclass(frozen=True)
class SkipsConfig:
    scan_episodes: int = 64  # start-up pass over the first N episodes of each dataset (-1 = all, 0 = off)
    max_share: float = 0.5  # warn loudly past this share of a dataset's episodes or frames


@dataclasses.dataclass(frozen=True)
class DataSource:
    """What the run reads: the DataConfig fields the user sets, plus how the run feeds them."""

    fake: bool  # random batches shaped by the model (no dataset)
    fields: Mapping[str, Any]  # DataConfig fields except the model-owned ones
    domains_json: str = ""  # the user's DomainSpec list from the command line (replaces `fields["domains"]`)
    prefetch: int = 2
    num_shards: int = 0  # 0 = the resumed checkpoint's value, else the process count
    synthetic: SyntheticConfig = SyntheticConfig()
    skips: SkipsConfig = SkipsConfig()

    def resolve_fields(self, model: _model_config.XVLAConfig, seed: int) -> dict[str, Any]:
        """`fields` plus what the model owns: the one place the data side learns the model's input sizes."""
        return dict(
            self.fields,
            image_size=model.image_size,
            text_len=model.text_len,
            num_views=model.num_views,
            num_domains=model.transformer.num_domains,
            chunk_len=model.transformer.num_actions,
            seed=seed,
        )


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    every: int = 500  # save every N steps (and at the end / on SIGTERM); 0 = only at the end
    keep: int = 3  # the last k (0 = all)
    keep_period: int = 0  # and every M-th step (0 = none)
    async_save: bool = True


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    every: int = 0  # validation every N steps (0 = only at the end)
    batch_size: int = 8
    num_batches: int = 4  # per evaluation (0 disables)
    num_steps: int = 10  # sampler steps
    frames_per_episode: int | None = 4  # held-out frames per episode (None: the data config's frames_per_episode)


@dataclasses.dataclass(frozen=True)
class InitConfig:
    workdir: str = ""  # "" = fresh init
    step: int | None = None  # None = the newest
    fresh_domains: tuple[int, ...] = ()
    copy_domains: Mapping[int, int] = dataclasses.field(default_factory=dict)  # new id -> source id


@dataclasses.dataclass(frozen=True)
class LoraRun:
    config: _lora.LoraConfig
    adapters_only: bool = False  # `params` checkpoints hold adapters + fully-trained modules


@dataclasses.dataclass(frozen=True)
class EmaConfig:
    decay: float = 0.0  # > 0: the checkpoint's `params` are an EMA of the weights (training/ema.py); 0 = off

    def __post_init__(self):
        _ema.check_decay(self.decay)


@dataclasses.dataclass(frozen=True)
class Experiment:
    model: _model_config.XVLAConfig
    optimizer: _optimizer.OptimizerConfig
    mesh: MeshConfig
    data: DataSource
    checkpoint: CheckpointConfig
    eval: EvalConfig
    init: InitConfig
    lora: LoraRun | None
    ema: EmaConfig
    seed: int
    batch_size: int
    num_steps: int
    max_minutes: float  # wall-clock budget of the run (training/budget.py); 0 = none
    log_every: int
    progress_bar: bool
    tensorboard: bool
    compile_cache: str
    config: Mapping[str, Any]  # the whole config as plain JSON values (checkpoint meta, resume notices)


def plain(x: Any) -> Any:
    """ConfigDicts, dicts, lists and tuples → plain dicts and lists/tuples, recursively."""
    if isinstance(x, ml_collections.ConfigDict):
        x = x.to_dict()
    if isinstance(x, Mapping):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(plain(v) for v in x)
    return x


def _typed(cls, d: Mapping[str, Any], where: str):
    config_keys.check_keys(cls, d, where)
    return cls(**d)


def _json(config: Any) -> dict[str, Any]:
    if isinstance(config, ml_collections.ConfigDict):
        return json.loads(config.to_json_best_effort())
    return json.loads(json.dumps(plain(config), default=str))


def from_config(config: ml_collections.ConfigDict | Mapping[str, Any]) -> Experiment:
    """The typed experiment of a trainer config (`config_defaults.base_config` lists every key).

    Raises ValueError naming the key: out-of-range values (`training.config_values`, all of them at once),
    unknown keys in any section, model-owned sizes set under `data`, and invalid model/optimizer/LoRA settings.
    """
    _config_values.check(config)
    c = plain(config)
    unknown, missing = sorted(set(c) - set(TOP_KEYS)), sorted(set(TOP_KEYS) - set(c))
    if unknown or missing:
        raise ValueError(
            f"config: unknown keys {unknown}, missing keys {missing}; start from xvla_jax.config_defaults.base_config()"
        )
    model = _model_config.XVLAConfig.from_dict(c["model"])
    opt = dict(c["optimizer"])
    if not opt.get("total_steps"):
        opt["total_steps"] = int(c["num_steps"])
    return Experiment(
        model=model,
        optimizer=_optimizer.from_dict(opt),
        mesh=MeshConfig(
            axes=tuple((str(n), int(s)) for n, s in c["mesh"]),
            devices=int(c["mesh_devices"]),
            rules=tuple(tuple(r) for r in c["sharding_rules"]),
            activation_rules=tuple(tuple(r) for r in c["activation_rules"]),
            min_bytes=int(c["sharding_min_bytes"]),
            replicate=tuple(c["sharding_replicate"]),
        ),
        data=_data_source(c, model),
        checkpoint=_typed(CheckpointConfig, c["checkpoint"], "config.checkpoint"),
        eval=_typed(EvalConfig, c["eval"], "config.eval"),
        init=_init(c["init"]),
        lora=_lora_run(c["lora"]),
        ema=_typed(EmaConfig, c["ema"], "config.ema"),
        seed=int(c["seed"]),
        batch_size=int(c["batch_size"]),
        num_steps=int(c["num_steps"]),
        max_minutes=float(c["max_minutes"]),
        log_every=max(int(c["log_every"]), 1),
        progress_bar=bool(c["progress_bar"]),
        tensorboard=bool(c["tensorboard"]),
        compile_cache=str(c["compile_cache"]),
        config=_json(config),
    )


def _data_source(c: Mapping[str, Any], model: _model_config.XVLAConfig) -> DataSource:
    d = dict(c["data"])
    run = {k: d.pop(k) for k in RUN_DATA_KEYS if k in d}
    chunk_len = d.pop("chunk_len", None)
    n_act = model.transformer.num_actions
    if chunk_len not in (None, n_act):  # the model predicts num_actions steps: one number, two names
        raise ValueError(
            f"config.data.chunk_len={chunk_len} != model.transformer.num_actions={n_act}; set "
            f"only model.transformer.num_actions (data.chunk_len follows it)"
        )
    owned = sorted(k for k in MODEL_OWNED_DATA_FIELDS if k in d)
    if owned:
        raise ValueError(
            f"config.data sets {owned}, which the model owns: set model.{owned[0]} (the data pipeline follows it)"
        )
    config_keys.check_keys(_data_config.DataConfig, d, "config.data", extra=RUN_DATA_KEYS)
    d["mixture"] = d.get("mixture") or None
    return DataSource(
        fake=bool(c["fake_data"]),
        fields=d,
        domains_json=str(run.get("domains_json", "") or ""),
        prefetch=int(run.get("prefetch", 2)),
        num_shards=int(run.get("num_shards", 0)),
        synthetic=_typed(SyntheticConfig, c["synthetic"], "config.synthetic"),
        skips=_typed(SkipsConfig, c["skips"], "config.skips"),
    )


def _init(d: Mapping[str, Any]) -> InitConfig:
    config_keys.check_keys(InitConfig, d, "config.init")
    step = d.get("step", -1)
    return InitConfig(
        workdir=str(d.get("workdir", "") or ""),
        step=None if step is None or int(step) < 0 else int(step),
        fresh_domains=tuple(int(i) for i in d.get("fresh_domains", ())),
        copy_domains={int(k): int(v) for k, v in dict(d.get("copy_domains", {})).items()},
    )


def _lora_run(d: Mapping[str, Any]) -> LoraRun | None:
    unknown = sorted(set(d) - set(LORA_KEYS))
    if unknown:
        raise ValueError(f"config.lora: unknown keys {unknown}; known keys are {sorted(LORA_KEYS)}")
    if not d.get("enabled"):
        return None
    cfg = _lora.LoraConfig(rank=int(d["rank"]), alpha=float(d["alpha"]))
    return LoraRun(config=cfg, adapters_only=bool(d.get("adapters_only", False)))
