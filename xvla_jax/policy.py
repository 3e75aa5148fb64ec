"""Inference policy: a checkpoint → `predict(observation) -> actions [30, action_dim]`.

    policy = Policy.from_checkpoint("runs/demo")                     # latest step; or step=N, dtype="bfloat16"
    actions = policy.predict({"images": [main_rgb, wrist_rgb],       # uint8 HWC (any size) or PNG/JPEG bytes;
                                                                     # also {0: img, 2: img} / {"image0": img}
                              "instruction": "put the bowl on the plate",
                              "proprio": state20,                    # aligned 20-d (or the domain's raw layout)
                              "domain": "libero"}, num_steps=10)     # name or id from the checkpoint registry

Preprocessing is the training pipeline's: bicubic resize to the model's image size (`data.images`), zero images
with mask False for missing views, tokenization padded/truncated to `text_len` (`data.tokenizer`), proprio
standardized with the domain's standardization when it arrives in the raw layout, and per-domain z-scoring when
the domain was trained normalized; outputs are un-normalized and cut to the domain's real dims (`auto` mode).
ImageNet normalization runs on device inside the model.

The model is split once; one plain `jax.jit` of a pure sampling function is AOT-compiled per (steps, batch
size) and cached, so repeated calls never retrace. Not thread-safe: callers (the server) serialize calls.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import checkpoint as _checkpoint
from xvla_jax import sharding as _sharding
from xvla_jax.data import config as _data_config
from xvla_jax.data import images as _images
from xvla_jax.data import normalize as _normalize
from xvla_jax.data import rlds as _rlds
from xvla_jax.data import standardize as _standardize
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.models import config as _config
from xvla_jax.models import xvla as _xvla

log = logging.getLogger(__name__)

MAX_COMPILED = 16  # cached (num_steps, batch_size) executables; older ones are dropped and recompiled on demand


class PolicyInputError(ValueError):
    """An observation the policy cannot use (bad shape, dtype, missing field, unknown domain...)."""


class UnknownDomainError(PolicyInputError):
    """The requested domain is not in the checkpoint's registry."""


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

    def action_dim(self, model_dim: int) -> int:
        return self.real_action_dim if self.action_mode == "auto" else model_dim


def _sample(graphdef, params, rng, obs: _batch.Observation, *, num_steps: int) -> jax.Array:
    model = nnx.merge(graphdef, params)
    return model.sample_actions(rng, obs, num_steps=num_steps)


def _sample_keyed(graphdef, params, keys, obs: _batch.Observation, *, num_steps: int) -> jax.Array:
    """Per-sample noise: sample i draws exactly what a batch-1 `_sample` with rng `keys[i]` draws."""
    model = nnx.merge(graphdef, params)
    tc = model.cfg.transformer
    noise = jax.vmap(lambda k: jax.random.normal(k, (1, tc.num_actions, tc.dim_action), jnp.float32)[0])(keys)
    return model.sample_actions(keys[0], obs, num_steps=num_steps, noise=noise)


def resolve_workdir(path: str, step: int | None = None) -> tuple[str, int | None]:
    """Accept a workdir, its `checkpoints/` dir, or a step dir `checkpoints/<step>` → (workdir, step)."""
    path = os.path.abspath(os.fspath(path))
    if os.path.isdir(os.path.join(path, "checkpoints")):
        return path, step
    base, parent = os.path.basename(path), os.path.dirname(path)
    if base == "checkpoints" and os.path.isdir(path):
        return parent, step
    if base.isdigit() and os.path.basename(parent) == "checkpoints":
        if step is not None and int(base) != step:
            raise ValueError(f"checkpoint path {path} is step {base} but step={step} was requested")
        return os.path.dirname(parent), int(base)
    raise FileNotFoundError(
        f"no checkpoints under {path!r}: expected <workdir>/checkpoints/<step>/{{params,meta}} "
        f"(written by `python -m xvla_jax.train` or the converter)"
    )


class Policy:
    """A restored model plus the preprocessing of its training run; see the module docstring."""

    def __init__(
        self,
        cfg: _config.XVLAConfig,
        graphdef,
        params,
        meta: Mapping[str, Any],
        tokenizer: _tokenizer.Tokenizer,
        *,
        mesh: jax.sharding.Mesh | None = None,
        seed: int = 0,
    ):
        self.cfg = cfg
        self.meta = dict(meta)
        self.tokenizer = tokenizer
        self.mesh = mesh
        self._graphdef = graphdef
        self._params = params
        self._rng = jax.random.key(seed)
        # (num_steps, batch_size) or (num_steps, batch_size, "keyed") → compiled sampler, least recently used
        # first; bounded (each holds an executable)
        self._compiled: collections.OrderedDict[tuple, Any] = collections.OrderedDict()
        self._jitted = jax.jit(functools.partial(_sample, graphdef), static_argnames=("num_steps",))
        self._jitted_keyed = jax.jit(functools.partial(_sample_keyed, graphdef), static_argnames=("num_steps",))
        # Inputs (one request's batch) replicated; params keep the layout they were restored with.
        self._in_sharding = (
            _sharding.replicated(mesh) if mesh is not None else jax.sharding.SingleDeviceSharding(jax.devices()[0])
        )
        specs = {x.get("name"): x for x in ((meta.get("data") or {}).get("domains") or ()) if isinstance(x, Mapping)}
        self.domains: dict[str, Domain] = {
            n: Domain.from_meta(n, d, specs.get(n)) for n, d in (meta.get("domains") or {}).items()
        }
        self._by_id = {d.domain_id: d for d in self.domains.values()}
        self.vocab_size = _vocab_rows(params)
        if self.vocab_size is not None and tokenizer.vocab_size > self.vocab_size:
            log.warning(
                "tokenizer has %d tokens but the model's embedding has %d rows; instructions with ids "
                "beyond it are refused",
                tokenizer.vocab_size,
                self.vocab_size,
            )
        self.last_timings: dict[str, float] = {}

    # -- construction --
    @classmethod
    def from_checkpoint(
        cls,
        path: str,
        step: int | None = None,
        *,
        mesh: jax.sharding.Mesh | None = None,
        dtype: str | None = None,
        tokenizer: str | None = None,
        seed: int = 0,
    ) -> Policy:
        """Restore params + meta from `<workdir>/checkpoints/<step>` (latest when `step` is None).

        Args:
          mesh: place the params by the default logical rules on this mesh (default: the first device).
          dtype: "float32" / "bfloat16" compute dtype (bfloat16 also stores the params in bf16); None: as trained.
          tokenizer: tokenizer path overriding meta["tokenizer"] (needed when the checkpoint has none).
        """
        workdir, step = resolve_workdir(path, step)
        step, meta = _restore_meta(workdir, step)
        cfg = _config.XVLAConfig.from_dict(meta["model"])
        if dtype is not None:
            cfg = cfg.replace(dtype=dtype)
        abstract = _xvla.abstract(cfg)
        graphdef, abs_params = nnx.split(abstract, nnx.Param)
        shapes = nnx.to_pure_dict(abs_params)
        if mesh is not None:
            shardings = _sharding.param_shardings(
                _sharding.logical_specs(abs_params), shapes, mesh, _sharding.DEFAULT_RULES
            )
        else:
            dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
            shardings = jax.tree.map(lambda _: dev, shapes)
        pure = _restore_params(workdir, step, meta, shapes, shardings)
        if cfg.dtype == "bfloat16":
            pure = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, pure)
        nnx.replace_by_pure_dict(abs_params, pure)
        tok_path = tokenizer or meta.get("tokenizer")
        if not tok_path:
            raise ValueError(
                f"checkpoint {workdir} (step {meta.get('step')}) has no tokenizer in its meta; pass "
                f"tokenizer=PATH (a tokenizer.json or BART vocab.json + merges.txt directory)"
            )
        if not os.path.isabs(tok_path):
            tok_path = os.path.join(workdir, tok_path)
        tok = _tokenizer.Tokenizer(tok_path, cfg.text_len)
        log.info(
            "policy: restored %s step %s (%s, %s)",
            workdir,
            meta.get("step"),
            cfg.dtype,
            "mesh " + str(dict(mesh.shape)) if mesh is not None else jax.devices()[0],
        )
        return cls(cfg, graphdef, abs_params, meta, tok, mesh=mesh, seed=seed)

    @classmethod
    def from_model(
        cls, model: _xvla.XVLA, meta: Mapping[str, Any], tokenizer: _tokenizer.Tokenizer, *, seed: int = 0
    ) -> Policy:
        """Wrap an in-memory model (tests, notebooks); `meta` as in a checkpoint (only "domains" is read)."""
        graphdef, params = nnx.split(model, nnx.Param)
        return cls(model.cfg, graphdef, params, meta, tokenizer, seed=seed)

    # -- domains --
    def domain(self, domain: str | int) -> Domain:
        """Registry entry by name or id; `UnknownDomainError` lists the known ones."""
        if not self.domains:  # a registry-less checkpoint: any id of the model's table, model's action mode
            k = self.cfg.transformer.num_domains
            if isinstance(domain, (int, np.integer)) and not isinstance(domain, bool) and 0 <= int(domain) < k:
                return Domain(
                    name=str(int(domain)),
                    domain_id=int(domain),
                    action_mode=self.cfg.action_mode,
                    real_action_dim=self.cfg.real_action_dim,
                )
            raise UnknownDomainError(
                f"unknown domain {domain!r}: this checkpoint has no domain registry, so domain "
                f"must be an integer id in 0..{k - 1}"
            )
        if isinstance(domain, str):
            if domain in self.domains:
                return self.domains[domain]
            if domain.strip().lstrip("-").isdigit():
                domain = int(domain)
        if isinstance(domain, (int, np.integer)) and not isinstance(domain, bool) and int(domain) in self._by_id:
            return self._by_id[int(domain)]
        known = {d.name: d.domain_id for d in sorted(self.domains.values(), key=lambda d: d.domain_id)}
        raise UnknownDomainError(f"unknown domain {domain!r}; this checkpoint knows (name: id) {known}")

    # -- preprocessing --
    def _images(self, images: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
        v, s = self.cfg.num_views, self.cfg.image_size
        if isinstance(images, np.ndarray) and images.ndim == 3 or isinstance(images, (bytes, bytearray)):
            images = [images]
        elif isinstance(images, np.ndarray) and images.ndim == 4:
            images = list(images)
        elif isinstance(images, Mapping):  # {view index or "image<i>" (the wire names): image}
            idx = {
                (int(k[5:]) if isinstance(k, str) and k[:5] == "image" and k[5:].isdigit() else k): img
                for k, img in images.items()
            }
            bad = [k for k in idx if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < v]
            if bad:
                raise PolicyInputError(
                    f"{where}images: mapping keys must be view indices 0..{v - 1} or "
                    f"'image0'..'image{v - 1}', got {bad}"
                )
            images = [idx.get(i) for i in range(max(idx, default=-1) + 1)]
        if not isinstance(images, (list, tuple)):
            raise PolicyInputError(
                f"{where}images: expected a list of uint8 HWC arrays (or encoded bytes), got {type(images).__name__}"
            )
        if len(images) > v:
            raise PolicyInputError(
                f"{where}images: {len(images)} views given, the model takes at most {v} (model.num_views)"
            )
        if not images or images[0] is None:
            raise PolicyInputError(f"{where}images: view 0 (the main camera) is required")
        out = np.zeros((v, s, s, 3), np.uint8)
        mask = np.zeros((v,), bool)
        for i, img in enumerate(images):
            if img is None:
                continue
            if not isinstance(img, (bytes, bytearray)):
                a = np.asarray(img)
                if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3 or 0 in a.shape:
                    raise PolicyInputError(
                        f"{where}images[{i}]: expected uint8 [h, w, 3] RGB, got {a.dtype} {list(a.shape)}"
                    )
            try:
                out[i] = _images.preprocess(img, s, where=f"{where}images[{i}]")
            except ValueError as e:
                raise PolicyInputError(str(e)) from None
            mask[i] = True
        return out, mask

    def _proprio(self, proprio: Any, dom: Domain, where: str) -> np.ndarray:
        p = self.cfg.transformer.dim_proprio
        try:
            x = np.asarray(proprio, dtype=np.float64)
        except (TypeError, ValueError):
            raise PolicyInputError(
                f"{where}proprio: expected a 1-D array of numbers, got {type(proprio).__name__}"
            ) from None
        if x.ndim != 1:
            raise PolicyInputError(f"{where}proprio: expected shape [{p}], got {list(x.shape)}")
        if not np.all(np.isfinite(x)):
            raise PolicyInputError(f"{where}proprio: contains NaN or Inf: {x.tolist()}")
        # Standardize as the training data was whenever the width is the standardization's raw width (this
        # includes the 20-d ee6d passthrough, which may reorder the Rotate6D layout); a 20-d state for a domain
        # with another raw width is taken as already aligned.
        st = dom.standardize or ("auto" if dom.action_mode == "auto" else None)
        raw = _standardize.get(st).raw_dim if st is not None else None
        if dom.proprio_spec is not None and x.shape[0] != p:  # the raw state of a domain with its own proprio
            try:
                x = _rlds.standardize_proprio(dom.proprio_spec, x, where=f"{where}proprio: ")
            except ValueError as e:
                raise PolicyInputError(str(e)) from None
        elif st is not None and (raw == x.shape[0] or (raw is None and x.shape[0] <= p)):
            try:
                x = _standardize.apply(st, x, dom.standardize_kwargs, where=f"{where}proprio: ")
            except ValueError as e:
                raise PolicyInputError(str(e)) from None
        elif x.shape[0] != p:
            want = f"[{p}] (aligned)" + (f" or [{raw}] (raw {st})" if raw else "")
            raise PolicyInputError(
                f"{where}proprio: expected shape {want} for domain {dom.name!r}, got {list(x.shape)}"
            )
        x = x.astype(np.float32)
        if dom.normalize:
            mask = _normalize.proprio_mask(dom.proprio_spec or dom)
            x = _normalize.normalize(x, dom.stats["proprio"], mask, dom.normalize)
        return x

    def _text(self, text: Any, where: str) -> np.ndarray:
        if not isinstance(text, (str, bytes)):
            raise PolicyInputError(f"{where}instruction: expected a string, got {type(text).__name__}")
        try:
            ids = self.tokenizer.encode(text)
        except UnicodeDecodeError as e:
            raise PolicyInputError(f"{where}instruction: not UTF-8 ({e})") from None
        if self.vocab_size is not None and ids.size and int(ids.max()) >= self.vocab_size:
            raise PolicyInputError(
                f"{where}instruction: token id {int(ids.max())} is outside the model's vocabulary "
                f"({self.vocab_size}); the tokenizer does not match the checkpoint"
            )
        return ids

    def preprocess(self, observations: Sequence[Mapping[str, Any]]) -> tuple[_batch.Observation, list[Domain]]:
        """Observation dicts → a host (numpy) `Observation` batch and each sample's domain."""
        cols: dict[str, list] = {k: [] for k in ("images", "image_mask", "text_ids", "proprio", "domain_id")}
        doms = []
        for i, ob in enumerate(observations):
            where = f"observation[{i}]." if len(observations) > 1 else "observation."
            if not isinstance(ob, Mapping):
                raise PolicyInputError(f"{where[:-1]}: expected a dict, got {type(ob).__name__}")
            missing = [k for k in ("images", "instruction", "proprio", "domain") if k not in ob]
            if missing:
                raise PolicyInputError(
                    f"{where[:-1]}: missing keys {missing}; expected images, instruction, "
                    f"proprio, domain (got {sorted(ob)})"
                )
            dom = self.domain(ob["domain"])
            imgs, mask = self._images(ob["images"], where)
            cols["images"].append(imgs)
            cols["image_mask"].append(mask)
            cols["text_ids"].append(self._text(ob["instruction"], where))
            cols["proprio"].append(self._proprio(ob["proprio"], dom, where))
            cols["domain_id"].append(dom.domain_id)
            doms.append(dom)
        obs = _batch.Observation(**{k: np.stack(v) for k, v in cols.items()})
        return obs.replace(domain_id=obs.domain_id.astype(np.int32)), doms

    def postprocess(self, actions: np.ndarray, doms: Sequence[Domain]) -> list[np.ndarray]:
        """Model outputs `[b t 20]` → per-sample actions in each domain's layout (un-normalized, real dims)."""
        out = []
        for a, dom in zip(np.asarray(actions, np.float32), doms):
            if dom.normalize:
                a = _normalize.unnormalize(
                    a,
                    dom.stats["actions"],
                    _normalize.default_mask(dom.action_mode, dom.real_action_dim),
                    dom.normalize,
                )
            out.append(a[:, : dom.action_dim(a.shape[-1])])
        return out

    # -- sampling --
    def compiled(self, num_steps: int, batch_size: int = 1, *, keyed: bool = False):
        """The AOT-compiled sampler for (num_steps, batch_size), compiled on first use and cached; `keyed`: the
        variant taking one PRNG key per sample (`sample_keyed`)."""
        key = (int(num_steps), int(batch_size)) + (("keyed",) if keyed else ())
        if key not in self._compiled:
            if num_steps < 1:
                raise PolicyInputError(f"num_steps must be >= 1, got {num_steps}")
            t = time.perf_counter()
            spec = self.cfg.inputs_spec(batch_size).observation
            obs = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=self._in_sharding), spec)
            shape = (batch_size,) if keyed else self._rng.shape
            rng = jax.ShapeDtypeStruct(shape, self._rng.dtype, sharding=self._in_sharding)
            fn = self._jitted_keyed if keyed else self._jitted
            self._compiled[key] = fn.lower(self._params, rng, obs, num_steps=key[0]).compile()
            log.info(
                "policy: compiled sampler for steps=%d batch=%d%s in %.1fs",
                key[0],
                key[1],
                " (per-sample keys)" if keyed else "",
                time.perf_counter() - t,
            )
            while len(self._compiled) > MAX_COMPILED:
                self._compiled.popitem(last=False)
        self._compiled.move_to_end(key)
        return self._compiled[key]

    def warmup(self, num_steps: int = 10, batch_size: int = 1, *, keyed: bool = False) -> None:
        """Compile and run the sampler once on zero inputs (the first execution is slower than the rest)."""
        spec = self.cfg.inputs_spec(batch_size).observation
        obs = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), spec)
        if keyed:
            self.sample_keyed(obs, jax.random.split(jax.random.key(0), batch_size), num_steps=num_steps)
            return
        jax.block_until_ready(jax.random.split(self._rng))  # compiles the stream's split; the stream is not advanced
        self.sample(obs, num_steps=num_steps, rng=jax.random.key(0))

    def reseed(self, seed: int) -> None:
        """Restart the noise stream used by calls without `seed`/`rng` (the server's requests)."""
        self._rng = jax.random.key(seed)

    def sample(self, obs: _batch.Observation, *, num_steps: int = 10, rng: jax.Array | None = None) -> np.ndarray:
        """Raw model outputs `[b t 20]` for a preprocessed batch (what `XVLA.sample_actions` returns)."""
        if rng is None:
            rng = self.next_rng()
        fn = self.compiled(num_steps, obs.batch_size)
        obs = jax.device_put(obs, self._in_sharding)
        rng = jax.device_put(rng, self._in_sharding)
        return np.asarray(fn(self._params, rng, obs))

    def next_rng(self) -> jax.Array:
        """The next key of the noise stream (what a `sample` call without `rng` uses)."""
        self._rng, rng = jax.random.split(self._rng)
        return rng

    def sample_keyed(self, obs: _batch.Observation, keys: jax.Array, *, num_steps: int = 10) -> np.ndarray:
        """Like `sample`, with sample i's noise drawn from `keys[i]` exactly as a batch-1 `sample(rng=keys[i])`
        draws it, so a request's actions do not depend on the other requests of a batch (the batching server)."""
        if keys.shape != (obs.batch_size,) or not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
            raise PolicyInputError(
                f"sample_keyed: expected {obs.batch_size} PRNG keys (jax.random.key), got "
                f"{keys.dtype} {list(keys.shape)}"
            )
        fn = self.compiled(num_steps, obs.batch_size, keyed=True)
        obs = jax.device_put(obs, self._in_sharding)
        return np.asarray(fn(self._params, jax.device_put(keys, self._in_sharding), obs))

    def predict_batch(
        self,
        observations: Sequence[Mapping[str, Any]],
        *,
        num_steps: int = 10,
        seed: int | None = None,
        rng: jax.Array | None = None,
    ) -> list[np.ndarray]:
        """Actions `[t, a_domain]` per observation (a list: domains may differ in action width)."""
        if seed is not None:
            rng = jax.random.key(seed)
        t0 = time.perf_counter()
        obs, doms = self.preprocess(observations)
        t1 = time.perf_counter()
        raw = self.sample(obs, num_steps=num_steps, rng=rng)
        t2 = time.perf_counter()
        out = self.postprocess(raw, doms)
        t3 = time.perf_counter()
        self.last_timings = {
            "preprocess_ms": 1e3 * (t1 - t0),
            "sample_ms": 1e3 * (t2 - t1),
            "postprocess_ms": 1e3 * (t3 - t2),
        }
        return out

    def predict(
        self,
        observation: Mapping[str, Any],
        *,
        num_steps: int = 10,
        seed: int | None = None,
        rng: jax.Array | None = None,
    ) -> np.ndarray:
        """Actions `[chunk_len, action_dim]` for one observation (`seed`/`rng` fix the noise; else a stream)."""
        return self.predict_batch([observation], num_steps=num_steps, seed=seed, rng=rng)[0]

    # -- description --
    def metadata(self) -> dict[str, Any]:
        """Domains, action layout, chunk length, model size (the server's GET /metadata)."""
        tc = self.cfg.transformer
        n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(self._params)))
        return {
            "domains": {
                d.name: {
                    "domain_id": d.domain_id,
                    "action_mode": d.action_mode,
                    "action_dim": d.action_dim(tc.dim_action),
                    "normalized": d.normalize is not None,
                }
                for d in sorted(self.domains.values(), key=lambda d: d.domain_id)
            },
            "num_domains": tc.num_domains,
            "action_mode": self.cfg.action_mode,
            "action_layout": (
                "ee6d: per arm [xyz(3), rot6d(6), gripper prob(1)], left 0-9, right 10-19"
                if self.cfg.action_mode == "ee6d"
                else f"auto: the first real_action_dim of {tc.dim_action} dims"
            ),
            "chunk_len": tc.num_actions,
            "action_dim": tc.dim_action,
            "proprio_dim": tc.dim_proprio,
            "num_views": self.cfg.num_views,
            "image_size": self.cfg.image_size,
            "text_len": self.cfg.text_len,
            "dtype": self.cfg.dtype,
            "num_params": n_params,
            "step": self.meta.get("step"),
            "source": self.meta.get("source"),
        }


def _vocab_rows(params) -> int | None:
    """Rows of the first parameter whose leading logical axis is "vocab" (the token embedding), if any."""
    try:
        specs = _sharding.tree_paths(_sharding.logical_specs(params))
        shapes = _sharding.tree_paths(nnx.to_pure_dict(params))
    except Exception:
        return None
    for path, spec in specs.items():
        if spec and next(iter(spec)) == "vocab" and path in shapes:
            return int(shapes[path].shape[0])
    return None


# -- checkpoint access (the layout is documented and owned by `xvla_jax.checkpoint`) --
def _restore_meta(workdir: str, step: int | None) -> tuple[int, dict]:
    """(step, meta) of the requested (or latest) step; reads the small `meta` item only."""
    with _checkpoint.Manager(workdir, read_only=True) as mngr:
        steps = mngr.all_steps()
        if not steps:
            raise FileNotFoundError(f"{mngr.directory} holds no complete checkpoint")
        if step is None:
            step = max(steps)
        elif step not in steps:
            raise FileNotFoundError(f"{mngr.directory} has no step {step}; steps are {sorted(steps)}")
        meta = mngr.meta(step)
    if "model" not in meta:
        raise ValueError(f"{workdir}/checkpoints/{step}/meta has no 'model' config; not an xvla_jax checkpoint")
    return step, meta


def _restore_params(workdir: str, step: int, meta: Mapping[str, Any], shapes, shardings) -> dict:
    """The pure params dict at `step`, placed by `shardings`; a clear error when shapes differ from `shapes`."""
    if not (meta.get("lora") or {}).get("adapters_only"):  # adapter-only steps are merged by restore_params
        with _checkpoint.Manager(workdir, read_only=True) as mngr:
            mngr.check_params(step, shapes)
    pure = _checkpoint.restore_params(workdir, step, shardings=shardings)[0]
    got, want = _sharding.tree_paths(pure), _sharding.tree_paths(shapes)
    bad = sorted(
        k for k in set(got) | set(want) if k not in got or k not in want or tuple(got[k].shape) != tuple(want[k].shape)
    )
    if bad:
        raise _checkpoint.ShapeMismatchError(
            f"{workdir} step {step}: params {bad[:10]} do not match the model built from meta['model']"
        )
    return pure
