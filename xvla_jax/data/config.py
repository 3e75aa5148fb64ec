"""Data configuration: one `DomainSpec` per RLDS dataset, a `DataConfig` for the mixture.

Both are frozen dataclasses; `from_dict` rejects unknown keys so a typo in a config file fails at start-up.
Observation keys are paths inside an RLDS step's `observation` dict ("image", "wrist/left"); `action_key` and
`language_key` are paths inside the step (the language key falls back to `episode_metadata`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from xvla_jax import config_keys, domains
from xvla_jax.actions import modes as _modes

ACTION_KINDS = ("absolute", "delta")  # absolute targets (poses) | commands at step t (deltas, velocities)
FORMATS = ("rlds", "lerobot")
ON_BAD_VALUES = ("skip", "error")

# Named mixtures: {mixture name: {domain name: weight}}; `DataConfig.mixture` picks one and overrides the
# per-domain weights (domains absent from the mixture get weight 0). Register new mixes here or at runtime.
MIXTURES: dict[str, dict[str, float]] = {
    # The paper's pretraining mixture (App. I), for when those datasets are converted to RLDS.
    "xvla_pretrain": dict(domains.PRETRAIN_MIXTURE),
}


_check_keys = config_keys.check_keys


@dataclasses.dataclass(frozen=True)
class DomainSpec:
    """One dataset/embodiment: where it lives, how its raw fields map to the aligned action space."""

    name: str  # mixture key; also the stats/normalization key
    tfds_name: str  # TFDS builder name (directory under data_dir); lerobot: dataset dir under data_dir ("" = data_dir)
    data_dir: str
    domain_id: int  # row of the model's per-domain tables (0..num_domains-1)
    version: str | None = None  # None: the newest version directory
    split: str = "train"
    eval_split: str | None = None  # held-out split; None: the last `eval_fraction` of `split`'s episodes
    eval_fraction: float = 0.05
    weight: float = 1.0  # sampling weight (normalized over domains)
    control_hz: float = 30.0  # step rate: t = step_index / control_hz
    qdur: float = 1.0  # action horizon in seconds (per-robot values: xvla_jax.domains, docs/data.md)
    action_mode: str = "ee6d"  # "ee6d" (20-d aligned) or "auto" (raw dims zero-padded to 20)
    real_action_dim: int = 20  # auto mode: raw action width (<= 20); ee6d: 20
    main_camera: str = "image"
    aux_cameras: tuple[str, ...] = ()
    proprio_key: str | None = None  # None: proprio = point 0 of the resampled trajectory (the reference)
    proprio_dims: tuple[int, ...] = ()  # indices of the `proprio_key` field to keep (() = all), e.g. (0, 1, 2, 3)
    proprio_standardize: str | None = None  # standardization of the selected proprio (None: `standardize`)
    proprio_standardize_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    # "absolute": actions are targets; chunk = the time-resampled future after step t, static frames dropped,
    # windows compressed at the end (the reference). "delta": commands issued at step t; chunk = a_t .. a_{t+n-1}
    # at the control rate (qdur unused), every frame kept, steps past the end zero-padded and masked in the loss.
    action_kind: str = "absolute"
    action_key: str = "action"  # step field standardized into the aligned trajectory
    language_key: str = "language_instruction"
    standardize: str = "ee6d"  # name in data.standardize.REGISTRY
    standardize_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    normalize: bool | str = False  # False (raw values, the reference) | True (= "mean_std") | "mean_std" | "bounds"
    on_bad_values: str = "skip"  # NaN/Inf in actions/proprio: "skip" the episode (counted) or "error"
    min_future_steps: int = 1  # a frame is a candidate only with this many later steps
    format: str = "rlds"  # "rlds" (TFDS array_record) or "lerobot" (LeRobot v2.1/v3.0: Parquet + MP4, data.lerobot)

    def __post_init__(self):
        where = f"domain {self.name!r}"
        object.__setattr__(self, "aux_cameras", tuple(self.aux_cameras))
        object.__setattr__(self, "standardize_kwargs", dict(self.standardize_kwargs))
        object.__setattr__(self, "proprio_standardize_kwargs", dict(self.proprio_standardize_kwargs))
        object.__setattr__(self, "proprio_dims", tuple(int(i) for i in self.proprio_dims))
        if self.action_kind not in ACTION_KINDS:
            raise ValueError(f"{where}: action_kind={self.action_kind!r}; expected one of {ACTION_KINDS}")
        if self.action_kind == "delta" and (self.proprio_key is None or self.action_mode != "auto"):
            raise ValueError(
                f"{where}: action_kind='delta' needs action_mode='auto' (commands are not ee6d poses) and "
                f"a proprio_key (the state cannot be read off commands); got action_mode="
                f"{self.action_mode!r}, proprio_key={self.proprio_key!r}"
            )
        if (self.proprio_dims or self.proprio_standardize) and self.proprio_key is None:
            raise ValueError(f"{where}: proprio_dims / proprio_standardize select from proprio_key, which is None")
        if any(i < 0 for i in self.proprio_dims) or len(set(self.proprio_dims)) != len(self.proprio_dims):
            raise ValueError(f"{where}: proprio_dims={list(self.proprio_dims)} must be distinct indices >= 0")
        if self.action_mode not in _modes.ACTION_MODES:
            raise ValueError(f"{where}: action_mode={self.action_mode!r}; expected one of {_modes.ACTION_MODES}")
        if self.normalize not in (False, True, "mean_std", "bounds"):
            raise ValueError(f"{where}: normalize={self.normalize!r}; expected False, True, 'mean_std' or 'bounds'")
        if self.format not in FORMATS:
            raise ValueError(f"{where}: format={self.format!r}; expected one of {FORMATS}")
        if self.on_bad_values not in ON_BAD_VALUES:
            raise ValueError(f"{where}: on_bad_values={self.on_bad_values!r}; expected one of {ON_BAD_VALUES}")
        if not 1 <= self.real_action_dim <= _modes.MAX_ACTION_DIM:
            raise ValueError(f"{where}: real_action_dim={self.real_action_dim}; expected 1..{_modes.MAX_ACTION_DIM}")
        if self.action_mode == "ee6d" and self.real_action_dim != _modes.MAX_ACTION_DIM:
            raise ValueError(f"{where}: ee6d domains have real_action_dim 20, got {self.real_action_dim}")
        if not (self.weight >= 0 and self.weight < float("inf")):
            raise ValueError(f"{where}: weight={self.weight}; expected a finite non-negative number")
        if self.control_hz <= 0 or self.qdur <= 0:
            raise ValueError(f"{where}: control_hz={self.control_hz} and qdur={self.qdur} must be > 0")
        if not 0.0 <= self.eval_fraction < 1.0:
            raise ValueError(f"{where}: eval_fraction={self.eval_fraction}; expected [0, 1)")
        if self.domain_id < 0:
            raise ValueError(f"{where}: domain_id={self.domain_id} must be >= 0")
        if self.min_future_steps < 1:
            raise ValueError(f"{where}: min_future_steps={self.min_future_steps} must be >= 1")

    @property
    def normalize_mode(self) -> str | None:
        """None (raw values) or the `data.normalize` mode name."""
        if self.normalize is False:
            return None
        return "mean_std" if self.normalize is True else self.normalize

    @property
    def cameras(self) -> tuple[str, ...]:
        return (self.main_camera,) + self.aux_cameras

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DomainSpec:
        _check_keys(cls, d, f"domain {d.get('name', '?')!r}" if isinstance(d, Mapping) else "domain")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["aux_cameras"] = list(self.aux_cameras)
        d["proprio_dims"] = list(self.proprio_dims)
        return d


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The training input: domains, their mixture, and the per-sample processing."""

    domains: tuple[DomainSpec, ...]
    tokenizer_path: str  # dir with tokenizer.json, or vocab.json + merges.txt (BART)
    image_size: int = 224
    text_len: int = 50
    num_views: int = 3  # view 0 = main camera; missing aux views are zero images with mask False
    chunk_len: int = 30  # resampled action points after the current one (31 - 1)
    frames_per_episode: int = 8  # K: frames emitted per episode read (cross-trajectory sampling)
    # K scales with the episode's length (K * n / the domain's mean n, stochastically rounded, at most 4 K): every
    # frame is then about equally likely, instead of every episode (short episodes no longer fill the batches)
    frames_by_length: bool = False
    shuffle_window: int = 512  # window shuffle across the mixed sample stream
    balance_by_transitions: bool = False  # multiply weights by each domain's number of transitions
    mixture: str | None = None  # name in MIXTURES overriding the domain weights
    num_workers: int = 0  # grain mp_prefetch workers; 0 = in-process (right for 2 cores)
    read_threads: int = 0  # grain ReadOptions threads per domain for episode reads (0 = read inline)
    color_jitter: bool = True  # ColorJitter(0.2, 0.2, 0.2, 0) per view, training only
    random_shift: int = 0  # pixels: edge-pad each view and crop back at a random offset (DrQ), training only
    seed: int = 0
    num_domains: int | None = None  # model's domain-table size; when set, domain ids must be < it

    def __post_init__(self):
        doms = tuple(DomainSpec.from_dict(d) if isinstance(d, Mapping) else d for d in self.domains)
        object.__setattr__(self, "domains", doms)
        if not doms:
            raise ValueError("data.domains is empty; list at least one DomainSpec")
        names = [d.name for d in doms]
        if len(set(names)) != len(names):
            raise ValueError(
                f"data.domains: duplicate domain names {sorted(n for n in set(names) if names.count(n) > 1)}"
            )
        ids = [d.domain_id for d in doms]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(
                f"data.domains: domain ids {dup} are used by more than one domain; ids must be unique "
                f"({dict(zip(names, ids))})"
            )
        if self.num_domains is not None:
            bad = {d.name: d.domain_id for d in doms if d.domain_id >= self.num_domains}
            if bad:
                raise ValueError(
                    f"data.domains: unknown domain ids {bad}: the model has num_domains="
                    f"{self.num_domains} (valid ids 0..{self.num_domains - 1})"
                )
        if self.mixture is not None and self.mixture not in MIXTURES:
            raise ValueError(f"data.mixture={self.mixture!r} is not a registered mixture; known: {sorted(MIXTURES)}")
        weights = self.weights()
        if all(w == 0 for w in weights.values()):
            raise ValueError(f"data: all domain weights are zero ({weights}); give at least one domain weight > 0")
        for k in ("image_size", "text_len", "num_views", "chunk_len", "frames_per_episode", "shuffle_window"):
            if getattr(self, k) < 1:
                raise ValueError(f"data.{k}={getattr(self, k)} must be >= 1")
        if not 0 <= self.random_shift < self.image_size:
            raise ValueError(f"data.random_shift={self.random_shift} must be in 0..image_size-1={self.image_size - 1}")
        if self.num_workers < 0 or self.read_threads < 0:
            raise ValueError(f"data.num_workers={self.num_workers} and read_threads={self.read_threads} must be >= 0")
        too_many = {d.name: len(d.cameras) for d in doms if len(d.cameras) > self.num_views}
        if too_many:
            raise ValueError(f"data: domains {too_many} have more cameras than num_views={self.num_views}")

    def weights(self) -> dict[str, float]:
        """Raw (unnormalized, unbalanced) weight per domain after applying the named mixture."""
        if self.mixture is None:
            return {d.name: float(d.weight) for d in self.domains}
        mix = MIXTURES[self.mixture]
        bad = {k: v for k, v in mix.items() if not v >= 0}
        if bad:
            raise ValueError(f"mixture {self.mixture!r}: negative weights {bad}")
        return {d.name: float(mix.get(d.name, 0.0)) for d in self.domains}

    def domain(self, name: str) -> DomainSpec:
        for d in self.domains:
            if d.name == name:
                return d
        raise KeyError(f"no domain named {name!r}; domains are {[d.name for d in self.domains]}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DataConfig:
        _check_keys(cls, d, "data config")
        d = dict(d)
        d["domains"] = tuple(DomainSpec.from_dict(x) if isinstance(x, Mapping) else x for x in d.get("domains", ()))
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["domains"] = [x.to_dict() for x in self.domains]
        return d

    def replace(self, **kw) -> DataConfig:
        return dataclasses.replace(self, **kw)


def normalized_weights(weights: Mapping[str, float], transitions: Mapping[str, int] | None = None) -> dict[str, float]:
    """Weights (optionally x transitions) normalized to sum 1; raises on negative or all-zero weights."""
    neg = {k: w for k, w in weights.items() if not w >= 0}
    if neg:
        raise ValueError(f"mixture weights must be non-negative, got {neg}")
    w = dict(weights)
    if transitions is not None:
        w = {k: v * float(transitions[k]) for k, v in w.items()}
    total = sum(w.values())
    if total <= 0:
        raise ValueError(f"mixture weights are all zero ({w}); at least one domain needs weight > 0")
    return {k: v / total for k, v in w.items()}
