"""Inference policy: params + a compiled sampler + the input/output transforms of its training run.

    policy = Policy.from_checkpoint("runs/demo")                     # newest step that restores; or step=N,
                                                                     # dtype="bfloat16", mesh=...
    actions = policy.predict({"images": [main_rgb, wrist_rgb],       # uint8 HWC (any size) or PNG/JPEG bytes;
                                                                     # also {0: img, 2: img} / {"image0": img}
                              "instruction": "put the bowl on the plate",
                              "proprio": state20,                    # aligned 20-d (or the domain's raw layout)
                              "domain": "libero"}, num_steps=10)     # name or id from the checkpoint registry

Loading is `loading.load` (one open of the checkpoint, one shape check); the preprocessing is the training
pipeline's (`transforms`: views resized as in training, instruction tokenized, proprio standardized and
normalized per domain; outputs un-normalized and cut to the domain's real dims); the domain registry is
`registry.Registry`; the sampler is `sampler.Sampler` (AOT-compiled per steps and batch size, cached, so
repeated calls never retrace). Not thread-safe: callers (the server) serialize calls.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import loading as _loading
from xvla_jax import transforms as _transforms
from xvla_jax.checkpoint import resolve_workdir
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.input_errors import PolicyInputError, UnknownDomainError
from xvla_jax.models import config as _config
from xvla_jax.models import xvla as _xvla
from xvla_jax.registry import Domain, Registry
from xvla_jax.sampler import Sampler

__all__ = ["Domain", "Policy", "PolicyInputError", "UnknownDomainError", "resolve_workdir"]

log = logging.getLogger(__name__)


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
        noise_scale: float = 1.0,
    ):
        self.cfg, self.meta, self.tokenizer, self.mesh = cfg, dict(meta), tokenizer, mesh
        self.sampler = Sampler(graphdef, params, cfg, mesh=mesh, noise_scale=noise_scale)
        self._rng = jax.random.key(seed)
        self.domains = Registry.from_meta(self.meta, cfg)
        self.vocab_size = _transforms.vocab_rows(params)
        if self.vocab_size is not None and tokenizer.vocab_size > self.vocab_size:
            log.warning(
                "tokenizer has %d tokens but the model's embedding has %d rows; instructions with ids beyond it "
                "are refused",
                tokenizer.vocab_size,
                self.vocab_size,
            )
        self.inputs = _transforms.InputTransform(cfg, self.domains, tokenizer, vocab_size=self.vocab_size)
        self.outputs = _transforms.OutputTransform()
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
        noise_scale: float = 1.0,
    ) -> Policy:
        """Restore `<workdir>/checkpoints/<step>` (default: the newest step that restores; see `loading.load`).

        Args:
          mesh: place the params by the default logical rules on this mesh (default: the first device).
          dtype: "float32" / "bfloat16" compute dtype (bfloat16 also stores the params in bf16); None: as trained.
          tokenizer: tokenizer path overriding meta["tokenizer"] (needed when the checkpoint has none).
          noise_scale: the sampler's noise multiplier (1 = the reference; 0 = deterministic; `Sampler`).
        """
        loaded = _loading.load(path, step, mesh=mesh, dtype=dtype)
        where = "mesh " + str(dict(mesh.shape)) if mesh is not None else jax.devices()[0]
        log.info("policy: restored %s step %s (%s, %s)", loaded.workdir, loaded.step, loaded.cfg.dtype, where)
        return cls(
            loaded.cfg,
            loaded.graphdef,
            loaded.state,
            loaded.meta,
            loaded.tokenizer(tokenizer),
            mesh=mesh,
            seed=seed,
            noise_scale=noise_scale,
        )

    @classmethod
    def from_model(
        cls,
        model: _xvla.XVLA,
        meta: Mapping[str, Any],
        tokenizer: _tokenizer.Tokenizer,
        *,
        seed: int = 0,
        noise_scale: float = 1.0,
    ) -> Policy:
        """Wrap an in-memory model (tests, notebooks); `meta` as in a checkpoint (only "domains" is read)."""
        graphdef, params = nnx.split(model, nnx.Param)
        return cls(model.cfg, graphdef, params, meta, tokenizer, seed=seed, noise_scale=noise_scale)

    def domain(self, domain: str | int) -> Domain:
        """Registry entry by name or id; `UnknownDomainError` lists the known ones."""
        return self.domains.lookup(domain)

    # -- transforms --
    def preprocess(self, observations: Sequence[Mapping[str, Any]]) -> tuple[_batch.Observation, list[Domain]]:
        """Observation dicts → a host (numpy) `Observation` batch and each sample's domain."""
        return self.inputs(observations)

    def postprocess(self, actions: np.ndarray, doms: Sequence[Domain]) -> list[np.ndarray]:
        """Model outputs `[b t 20]` → per-sample actions in each domain's layout (un-normalized, real dims)."""
        return self.outputs(actions, doms)

    # -- sampling --
    def compiled(self, num_steps: int, batch_size: int = 1, *, keyed: bool = False):
        """The AOT-compiled sampler for (num_steps, batch_size) (`Sampler.compiled`)."""
        return self.sampler.compiled(num_steps, batch_size, keyed=keyed)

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

    def next_rng(self) -> jax.Array:
        """The next key of the noise stream (what a `sample` call without `rng` uses)."""
        self._rng, rng = jax.random.split(self._rng)
        return rng

    def sample(self, obs: _batch.Observation, *, num_steps: int = 10, rng: jax.Array | None = None) -> np.ndarray:
        """Raw model outputs `[b t 20]` for a preprocessed batch; without `rng`, the next key of the stream."""
        return self.sampler.sample(obs, self.next_rng() if rng is None else rng, num_steps=num_steps)

    def sample_keyed(self, obs: _batch.Observation, keys: jax.Array, *, num_steps: int = 10) -> np.ndarray:
        """Like `sample`, with sample i's noise drawn from `keys[i]` exactly as a batch-1 `sample(rng=keys[i])`
        draws it, so a request's actions do not depend on the other requests of a batch (the batching server)."""
        return self.sampler.sample_keyed(obs, keys, num_steps=num_steps)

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

    def metadata(self) -> dict[str, Any]:
        """Domains, action layout, chunk length, model size (the server's GET /metadata)."""
        tc = self.cfg.transformer
        return {
            "domains": self.domains.describe(),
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
            "num_params": int(sum(np.prod(x.shape) for x in jax.tree.leaves(self.sampler.params))),
            "step": self.meta.get("step"),
            "source": self.meta.get("source"),
        }
