"""The Grain input pipeline: per-domain episode branches -> named weighted mix -> window shuffle -> Batch.

Per domain (docs/data.md):
  episode indices [process_index::process_count]  (host shard: disjoint episodes per process)
  -> seeded global shuffle, reshuffled every epoch, repeated forever
  -> read each episode once, emit K = frames_per_episode random moving frames (cross-trajectory sampling)
then `grain.IterDataset.mix({name: branch}, {name: weight})` at the sample level (named: a run resumes after
weights or domains change), a window shuffle across trajectories (`data.shuffle`), decode/resize/jitter of the
chosen frames only, and batching into `xvla_jax.batch.Batch` (host numpy). The returned iterator supports
`get_state`/`set_state` and `grain.checkpoint.CheckpointSave/CheckpointRestore` inside an Orbax Composite.

Deliberate deviation from the reference (which emits all frames of one trajectory before the next): K frames
per episode read + a shuffle window, so a batch mixes many trajectories.
"""

from __future__ import annotations

import atexit
import logging
import sys
import weakref
import zlib
from typing import Any

import grain
import numpy as np

from xvla_jax.data import config as _config
from xvla_jax.data import normalize as _normalize
from xvla_jax.data import readers as _readers
from xvla_jax.data import rlds as _rlds
from xvla_jax.data import samples as _samples
from xvla_jax.data import shuffle as _shuffle
from xvla_jax.data import skips as _skips
from xvla_jax.data import stats as _stats
from xvla_jax.data import tokenizer as _tokenizer

log = logging.getLogger(__name__)
_MAX_CONSECUTIVE_BAD = 1000
_LIVE_ITERATORS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_live_iterators():  # prefetch threads otherwise print errors from __del__ at interpreter teardown
    for it in list(_LIVE_ITERATORS):
        try:
            it.close()
        except Exception:
            pass


def _track(it):
    try:
        _LIVE_ITERATORS.add(it)
    except TypeError:
        pass
    return it


def domain_registry(cfg: _config.DataConfig) -> dict[str, int]:
    """{domain name: domain_id}."""
    return {d.name: d.domain_id for d in cfg.domains}


def domain_stats(cfg: _config.DataConfig, *, recompute: bool = False) -> dict[str, dict]:
    """{domain name: stats dict} (cached JSON next to the data; for the checkpoint's meta and the policy)."""
    return _stats.all_stats(cfg, recompute=recompute)


def _domain_seed(seed: int, name: str, salt: int = 0) -> int:
    return int(np.random.SeedSequence([seed, zlib.crc32(name.encode()), salt]).generate_state(1)[0])


def _norm_for(spec: _config.DomainSpec, stats: dict | None) -> dict | None:
    if not spec.normalize:
        return None
    if stats is None:
        raise ValueError(f"domain {spec.name!r}: normalize=True but no stats")
    return {
        "actions": stats["actions"],
        "proprio": stats["proprio"],
        "mask": _normalize.default_mask(spec.action_mode, spec.real_action_dim),
        "proprio_mask": _normalize.proprio_mask(spec),
        "mode": spec.normalize_mode,
    }


BY_LENGTH_MAX = 4  # `frames_by_length`: an episode read emits at most this many times frames_per_episode


class _EpisodeSamples:
    """episode index (+ rng) -> list of frame samples; bad episodes -> [] (counted)."""

    def __init__(
        self,
        reader,  # data.readers.open_reader(...): rlds or lerobot
        cfg: _config.DataConfig,
        norm: dict | None,
        k: int,
        counter: _skips.SkipCounter | None = _skips.COUNTS,  # None: not counted (eval re-reads held-out data)
        mean_frames: float | None = None,  # > 0: `random` emits about k * n / mean_frames of an episode's n frames
    ):
        self.counter = counter
        self.reader, self.spec = reader, reader.spec
        self.chunk_len, self.text_len, self.tok_path = cfg.chunk_len, cfg.text_len, cfg.tokenizer_path
        self.norm, self.k, self.mean_frames = norm, k, mean_frames
        self._bad_in_a_row = 0

    def _episode(self, index: int):
        try:
            ep = self.reader.read(int(index))
        except _rlds.BadEpisode as e:
            _rlds.COUNTERS[(self.spec.name, e.reason)] += 1
            if self.counter is not None:
                self.counter.skipped(self.spec.name, e.reason)
            self._bad_in_a_row += 1
            if self._bad_in_a_row == 1 or self._bad_in_a_row % 100 == 0:
                log.warning("skipping: %s", e)
            if self._bad_in_a_row > _MAX_CONSECUTIVE_BAD:
                raise ValueError(
                    f"{self.reader.where}: {self._bad_in_a_row} consecutive episodes were skipped "
                    f"(last: {e}); check the dataset and its standardization"
                ) from e
            return None
        self._bad_in_a_row = 0
        _rlds.COUNTERS[(self.spec.name, "static")] += ep.num_static
        if self.counter is not None:
            self.counter.episode(self.spec.name, candidates=len(ep.frames) + ep.num_static, static=ep.num_static)
        return ep

    def _samples(self, ep, frames):
        ids = _tokenizer.load(self.tok_path, self.text_len).encode(ep.text)
        return [
            _samples.frame_sample(ep, int(f), self.spec, chunk_len=self.chunk_len, text_ids=ids, norm=self.norm)
            for f in frames
        ]

    def random(self, index: int, rng: np.random.Generator) -> list[dict]:
        ep = self._episode(index)
        if ep is None or len(ep.frames) == 0:
            return []
        k = self.k
        if self.mean_frames:  # frame-uniform: the expected count is proportional to the episode's length
            want = k * len(ep.frames) / self.mean_frames
            k = min(int(want) + int(rng.random() < want - int(want)), BY_LENGTH_MAX * self.k)
        frames = rng.choice(ep.frames, size=min(k, len(ep.frames)), replace=False)
        return self._samples(ep, frames)

    def fixed(self, index: int) -> list[dict]:
        ep = self._episode(index)
        if ep is None or len(ep.frames) == 0:
            return []
        n = min(self.k, len(ep.frames))
        frames = ep.frames[np.linspace(0, len(ep.frames) - 1, n).round().astype(int)]
        return self._samples(ep, frames)


class EpochShuffledIndices:
    """Random-access source over episode ids: epoch e (positions e*n .. e*n+n-1) is a seeded permutation.

    Same role as `MapDataset.shuffle().repeat()` (reshuffled every epoch, position-addressable so the iterator
    state is one index), but grain 0.2.18's `index_shuffle` costs ~7 ms per element for small datasets.
    """

    def __init__(self, ids, seed: int):
        self._ids = np.asarray(list(ids), np.int64)
        self._seed = seed
        self._cache = (-1, None)  # (epoch, permutation): one attribute, so reader threads never see a mix

    def __len__(self) -> int:
        return sys.maxsize

    def __getitem__(self, i: int) -> int:
        epoch, pos = divmod(int(i), len(self._ids))
        cached_epoch, perm = self._cache
        if epoch != cached_epoch:
            perm = np.random.default_rng([self._seed, epoch]).permutation(len(self._ids))
            self._cache = (epoch, perm)
        return int(self._ids[perm[pos]])


class _Flatten(grain.experimental.FlatMapTransform):
    def __init__(self, max_fan_out: int):
        self.max_fan_out = max_fan_out

    def flat_map(self, element):
        return element


def _shard(indices, process_index: int, process_count: int, where: str) -> list[int]:
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index={process_index} is not in 0..process_count-1={process_count - 1}")
    shard = list(indices)[process_index::process_count]
    if not shard:
        raise ValueError(
            f"{where}: {len(indices)} episodes cannot be sharded over {process_count} processes "
            f"(process {process_index} gets none)"
        )
    return shard


def _mixture_weights(cfg: _config.DataConfig, stats: dict[str, dict] | None) -> dict[str, float]:
    trans = {n: s["num_transitions"] for n, s in stats.items()} if cfg.balance_by_transitions else None
    return _config.normalized_weights(cfg.weights(), trans)


def mixture_weights(cfg: _config.DataConfig) -> dict[str, float]:
    """Normalized per-domain sampling probabilities (after the named mixture and transition balancing)."""
    return _mixture_weights(cfg, domain_stats(cfg) if cfg.balance_by_transitions else None)


def _read_options(cfg):
    # 0 threads = read inline: on 2 busy cores, per-domain reader threads mostly add GIL hand-offs
    return grain.ReadOptions(num_threads=cfg.read_threads, prefetch_buffer_size=cfg.read_threads * 2)


def train_samples(
    cfg: _config.DataConfig, *, process_index: int = 0, process_count: int = 1, seed: int | None = None
) -> grain.IterDataset:
    """The infinite, mixed, window-shuffled stream of *undecoded* frame samples (dicts) of this process."""
    seed = cfg.seed if seed is None else seed
    need_stats = cfg.balance_by_transitions or cfg.frames_by_length or any(d.normalize for d in cfg.domains)
    stats = domain_stats(cfg) if need_stats else None
    weights = _mixture_weights(cfg, stats)
    branches = {}
    for spec in cfg.domains:
        if weights[spec.name] == 0:
            continue
        reader = _readers.open_reader(spec, spec.split)
        train_idx, _ = _rlds.split_indices(spec, len(reader))
        idx = _shard(train_idx, process_index, process_count, reader.where)
        mean_frames = None
        if cfg.frames_by_length:
            st = stats[spec.name]
            mean_frames = st["num_samples"] / max(st["num_episodes"], 1)
        k = cfg.frames_per_episode
        fn = _EpisodeSamples(reader, cfg, _norm_for(spec, stats and stats[spec.name]), k, mean_frames=mean_frames)
        ds = (
            grain.MapDataset.source(EpochShuffledIndices(idx, _domain_seed(seed, spec.name)))
            .seed(_domain_seed(seed, spec.name, 1))
            .random_map(lambda i, rng, fn=fn: fn.random(i, rng))
        )
        it = ds.to_iter_dataset(_read_options(cfg))
        fan_out = k * (BY_LENGTH_MAX if mean_frames else 1)
        branches[spec.name] = grain.experimental.FlatMapIterDataset(it, _Flatten(fan_out))
    mixed = grain.IterDataset.mix(branches, {n: weights[n] for n in branches})
    return _shuffle.WindowShuffleIterDataset(
        mixed, window_size=cfg.shuffle_window, seed=_domain_seed(seed, "window", process_index)
    )


def _finalize_fn(cfg, train: bool):
    kw = dict(image_size=cfg.image_size, num_views=cfg.num_views)
    if train and (cfg.color_jitter or cfg.random_shift):
        kw.update(jitter=cfg.color_jitter, shift=cfg.random_shift)
        return "random", lambda s, rng: _samples.finalize(s, rng=rng, **kw)
    return "plain", lambda s: _samples.finalize(s, **kw)


def _batched(
    ds: grain.IterDataset,
    cfg,
    batch_size: int,
    *,
    train: bool,
    seed: int,
    as_dict: bool,
    drop_remainder: bool = True,
    prefetch: int = 2,
):
    kind, fn = _finalize_fn(cfg, train)
    ds = ds.random_map(fn, seed=seed) if kind == "random" else ds.map(fn)
    ds = ds.batch(
        batch_size, drop_remainder=drop_remainder, batch_fn=_samples.collate_dict if as_dict else _samples.collate
    )
    if cfg.num_workers > 0:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.num_workers, per_worker_buffer_size=2))
    elif prefetch > 0:
        ds = grain.experimental.ThreadPrefetchIterDataset(ds, prefetch_buffer_size=prefetch)
    return ds


def make_train_dataset(
    cfg: _config.DataConfig,
    *,
    batch_size: int,
    process_index: int = 0,
    process_count: int = 1,
    seed: int | None = None,
    as_dict: bool = False,
    prefetch: int = 2,
) -> grain.IterDataset:
    """The training `IterDataset` of batches (see `make_train_iterator`)."""
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    seed = cfg.seed if seed is None else seed
    ds = train_samples(cfg, process_index=process_index, process_count=process_count, seed=seed)
    return _batched(
        ds,
        cfg,
        batch_size,
        train=True,
        seed=_domain_seed(seed, "jitter", process_index),
        as_dict=as_dict,
        prefetch=prefetch,
    )


def make_train_iterator(cfg: _config.DataConfig, **kwargs) -> grain.DatasetIterator:
    """Infinite iterator of `xvla_jax.batch.Batch` (host numpy) for this process.

    Takes the keyword arguments of `make_train_dataset`:
      batch_size: per-process (local) batch size.
      process_index/process_count: host sharding (`jax.process_index()`, `jax.process_count()`): each process
        reads a disjoint slice of every domain's episodes.
      seed: defaults to `cfg.seed`.
      as_dict: yield dicts (`Batch.from_dict` accepts them) that also carry per-sample `episode` and `frame`.
      prefetch: batches prepared ahead in a background thread when `cfg.num_workers == 0` (0 = off).

    The iterator's `get_state()`/`set_state()` resume exactly (the trainer checkpoints it through
    `data.sharded.checkpoint_state`; `grain.checkpoint.CheckpointSave/Restore` work too). Keep
    `cfg.num_workers` the same across a resume (the mp_prefetch state depends on it).
    """
    return _track(iter(make_train_dataset(cfg, **kwargs)))


def eval_samples(
    cfg: _config.DataConfig, *, process_index: int = 0, process_count: int = 1, frames_per_episode: int | None = None
) -> grain.IterDataset:
    """Deterministic finite stream of held-out frame samples: domains interleaved round-robin by episode."""
    k = frames_per_episode or cfg.frames_per_episode
    need_stats = any(d.normalize for d in cfg.domains)
    stats = domain_stats(cfg) if need_stats else None
    per_domain = []
    for spec in cfg.domains:
        if spec.eval_split is not None:
            reader = _readers.open_reader(spec, spec.eval_split)
            idx = range(len(reader))
        else:
            reader = _readers.open_reader(spec, spec.split)
            _, idx = _rlds.split_indices(spec, len(reader))
        if not idx:
            continue
        fn = _EpisodeSamples(reader, cfg, _norm_for(spec, stats and stats[spec.name]), k, counter=None)
        per_domain.append([(fn, i) for i in list(idx)[process_index::process_count]])
    if not per_domain:
        raise ValueError("no held-out episodes: give domains an eval_split or eval_fraction > 0")
    order = [x for rnd in range(max(map(len, per_domain))) for lst in per_domain if rnd < len(lst) for x in [lst[rnd]]]
    ds = grain.MapDataset.source(order).map(lambda p: p[0].fixed(p[1]))
    return grain.experimental.FlatMapIterDataset(ds.to_iter_dataset(_read_options(cfg)), _Flatten(k))


def make_eval_iterator(
    cfg: _config.DataConfig,
    *,
    batch_size: int,
    max_batches: int | None = None,
    process_index: int = 0,
    process_count: int = 1,
    frames_per_episode: int | None = None,
    as_dict: bool = False,
    drop_remainder: bool = True,
) -> grain.DatasetIterator:
    """Finite, deterministic iterator of `Batch` over held-out episodes (no augmentation, no shuffling).

    Each held-out episode contributes `frames_per_episode` (default `cfg.frames_per_episode`) evenly spaced
    moving frames; domains are interleaved so `max_batches` still covers every domain. Batches have a fixed
    size (`drop_remainder=True`: the incomplete last batch is dropped) so an eval step compiles once; group
    per-sample metrics by `observation.domain_id` for per-domain numbers. Build a new one for each evaluation.
    """
    ds = eval_samples(
        cfg, process_index=process_index, process_count=process_count, frames_per_episode=frames_per_episode
    )
    ds = _batched(
        ds,
        cfg.replace(num_workers=0),
        batch_size,
        train=False,
        seed=0,
        as_dict=as_dict,
        drop_remainder=drop_remainder,
        prefetch=0,
    )
    if max_batches is not None:
        ds = grain.experimental.LimitIterDataset(ds, max_batches)
    return _track(iter(ds))


def skip_counts() -> dict[str, dict[str, int]]:
    """Samples/episodes skipped so far in this process: {domain: {reason: count}} (workers count separately)."""
    out: dict[str, dict[str, int]] = {}
    for (dom, reason), n in _rlds.COUNTERS.items():
        out.setdefault(dom, {})[reason] = n
    return out


def describe(cfg: _config.DataConfig) -> dict[str, Any]:
    """Per-domain facts serving needs (registry, weights, action spaces, standardization, normalization)."""
    w = mixture_weights(cfg)
    return {
        d.name: {
            "domain_id": d.domain_id,
            "weight": w[d.name],
            "action_mode": d.action_mode,
            "real_action_dim": d.real_action_dim,
            "control_hz": d.control_hz,
            "qdur": d.qdur,
            "normalize": d.normalize_mode,
            "standardize": d.standardize,
            "standardize_kwargs": dict(d.standardize_kwargs),
            "cameras": list(d.cameras),
        }
        for d in cfg.domains
    }


def checkpoint_meta(cfg: _config.DataConfig) -> dict[str, Any]:
    """JSON-able data facts for the checkpoint's `meta` item: config, registry, weights, per-domain stats."""
    return {
        "data_config": cfg.to_dict(),
        "domain_registry": domain_registry(cfg),
        "domains": describe(cfg),
        "stats": domain_stats(cfg),
    }
