"""The domain registry of a checkpoint: which embodiments a model serves and how each one's values are laid out.

`meta["domains"]` (written by training from the data config, or by the converter) maps a name to its row of the
model's per-domain tables (`domain_id`), action space, standardization and normalization statistics;
`Registry.from_meta` reads it and `Registry.lookup` finds a domain by name or id. A checkpoint without a registry
serves any id of the model's table in the model's own action mode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from xvla_jax.data import config as _data_config
from xvla_jax.data import standardize as _standardize
from xvla_jax.input_errors import UnknownDomainError
from xvla_jax.models import config as _config


@dataclasses.dataclass(frozen=True)
class Domain:
    """One entry of the checkpoint's domain registry (meta["domains"])."""

    name: str
    domain_id: int
    action_mode: str = "ee6d"
    real_action_dim: int = 20
    normalize: str | None = None  # normalization mode ("mean_std", "bounds") or None (raw values, the reference)
    stats: Mapping[str, Any] | None = None  # {"actions": {...}, "proprio": {...}}
    standardize: str | None = None  # data.standardize name used in training (raw robot state → aligned)
    standardize_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    # The training DomainSpec when its proprio is its own (proprio_dims / proprio_standardize): a raw state is
    # selected + standardized by `rlds.standardize_proprio`, as the reader did, not with the action's rule.
    proprio_spec: _data_config.DomainSpec | None = None

    @classmethod
    def from_meta(cls, name: str, d: Mapping[str, Any], spec: Mapping[str, Any] | None = None) -> Domain:
        """From `meta["domains"][name]`; `spec` (that domain's entry of `meta["data"]["domains"]`) fills in
        fields the registry entry lacks (standardize_kwargs)."""
        spec = spec or {}
        norm = d.get("normalize")
        norm = ("mean_std" if norm is True else None) if isinstance(norm, bool) or norm is None else str(norm)
        if norm is not None and not d.get("stats"):
            raise ValueError(f"checkpoint meta: domain {name!r} is normalized ({norm}) but has no stats")
        st = d.get("standardize", spec.get("standardize"))
        st_kw = d.get("standardize_kwargs", spec.get("standardize_kwargs")) or {}
        if isinstance(st, Mapping):  # {"name": ..., "kwargs": {...}}
            st, st_kw = st.get("name"), st.get("kwargs") or {}
        if st is not None and st not in _standardize.REGISTRY:
            raise ValueError(
                f"checkpoint meta: domain {name!r} uses standardize={st!r}, which this version does not "
                f"have; registered: {sorted(_standardize.REGISTRY)}"
            )
        return cls(
            name=name,
            domain_id=int(d["domain_id"]),
            action_mode=d.get("action_mode", "ee6d"),
            real_action_dim=int(d.get("real_action_dim", 20)),
            normalize=norm,
            stats=d.get("stats"),
            standardize=st,
            standardize_kwargs=dict(st_kw),
            proprio_spec=_data_config.DomainSpec.from_dict(spec)
            if spec.get("proprio_dims") or spec.get("proprio_standardize")
            else None,
        )

    @classmethod
    def from_spec(cls, spec: _data_config.DomainSpec, stats: Mapping[str, Any] | None = None) -> Domain:
        """The entry training records for a data `DomainSpec` (`stats`: its statistics, needed when normalized)."""
        return cls.from_meta(
            spec.name,
            {
                "domain_id": spec.domain_id,
                "action_mode": spec.action_mode,
                "real_action_dim": spec.real_action_dim,
                "normalize": spec.normalize_mode,
                "stats": stats,
                "standardize": spec.standardize,
                "standardize_kwargs": dict(spec.standardize_kwargs),
            },
            spec.to_dict(),
        )

    def action_dim(self, model_dim: int) -> int:
        return self.real_action_dim if self.action_mode == "auto" else model_dim


def _as_id(domain: Any) -> int | None:
    """An integer id (an int, a numpy integer, or a string of digits), else None; bools are not ids."""
    if isinstance(domain, str) and domain.strip().lstrip("-").isdigit():
        return int(domain)
    if isinstance(domain, (int, np.integer)) and not isinstance(domain, bool):
        return int(domain)
    return None


class Registry(Mapping[str, Domain]):
    """Name → `Domain` of a checkpoint, with lookup by name or id (`get`)."""

    def __init__(self, domains: Mapping[str, Domain], cfg: _config.XVLAConfig):
        self._by_name = dict(domains)
        self._by_id = {d.domain_id: d for d in self._by_name.values()}
        self._cfg = cfg

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], cfg: _config.XVLAConfig) -> Registry:
        data_domains = (meta.get("data") or {}).get("domains") or ()
        specs = {x.get("name"): x for x in data_domains if isinstance(x, Mapping)}
        doms = {n: Domain.from_meta(n, d, specs.get(n)) for n, d in (meta.get("domains") or {}).items()}
        return cls(doms, cfg)

    def __getitem__(self, name: str) -> Domain:
        return self._by_name[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._by_name)

    def __len__(self) -> int:
        return len(self._by_name)

    def lookup(self, domain: str | int) -> Domain:
        """Registry entry by name or id; `UnknownDomainError` lists the known ones."""
        if not self._by_name:  # a registry-less checkpoint: any id of the model's table, model's action mode
            k = self._cfg.transformer.num_domains
            i = _as_id(domain) if not isinstance(domain, str) else None
            if i is not None and 0 <= i < k:
                return Domain(
                    name=str(i),
                    domain_id=i,
                    action_mode=self._cfg.action_mode,
                    real_action_dim=self._cfg.real_action_dim,
                )
            raise UnknownDomainError(
                f"unknown domain {domain!r}: this checkpoint has no domain registry, so domain "
                f"must be an integer id in 0..{k - 1}"
            )
        if isinstance(domain, str) and domain in self._by_name:
            return self._by_name[domain]
        i = _as_id(domain)
        if i is not None and i in self._by_id:
            return self._by_id[i]
        known = {d.name: d.domain_id for d in self.by_id()}
        raise UnknownDomainError(f"unknown domain {domain!r}; this checkpoint knows (name: id) {known}")

    def by_id(self) -> list[Domain]:
        """The domains in id order."""
        return sorted(self._by_name.values(), key=lambda d: d.domain_id)

    def describe(self) -> dict[str, dict[str, Any]]:
        """Per domain: id, action mode and width, whether normalized (the server's GET /metadata)."""
        dim = self._cfg.transformer.dim_action
        return {
            d.name: {
                "domain_id": d.domain_id,
                "action_mode": d.action_mode,
                "action_dim": d.action_dim(dim),
                "normalized": d.normalize is not None,
            }
            for d in self.by_id()
        }
