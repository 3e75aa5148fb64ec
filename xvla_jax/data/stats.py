"""Per-domain statistics of the aligned actions and proprio, cached as JSON next to the data.

    python -m xvla_jax.data.stats --config DIR/data_config.json [--recompute]

Stats (over every step of the training episodes, after standardization): mean/std/min/max/q01/q99 per dim
for "actions" and "proprio", plus episode/step/sample counts and the skipped-episode and static-frame counts.
The cache file `xvla_stats-<hash>.json` sits in the dataset's version directory (fallback
`~/.cache/xvla_jax/stats` when that is read-only); the hash covers every spec field that changes the numbers
and the data files' sizes, so a changed standardization never reuses stale stats.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import sys

import numpy as np

from xvla_jax import allocator
from xvla_jax.data import config as _config
from xvla_jax.data import readers as _readers
from xvla_jax.data import rlds as _rlds

_HASH_FIELDS = (
    "tfds_name",
    "version",
    "split",
    "eval_split",
    "eval_fraction",
    "control_hz",
    "qdur",
    "action_mode",
    "real_action_dim",
    "proprio_key",
    "proprio_dims",
    "proprio_standardize",
    "proprio_standardize_kwargs",
    "action_kind",
    "action_key",
    "standardize",
    "standardize_kwargs",
    "min_future_steps",
)
STATS_VERSION = 1


def _digest(spec: _config.DomainSpec, files) -> str:
    d = {k: getattr(spec, k) for k in _HASH_FIELDS}
    d["files"] = sorted((os.path.basename(f), os.path.getsize(f)) for f in files)
    d["stats_version"] = STATS_VERSION
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _summ(x: np.ndarray) -> dict:
    x = x.astype(np.float64)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "q01": np.quantile(x, 0.01, axis=0).tolist(),
        "q99": np.quantile(x, 0.99, axis=0).tolist(),
    }


def compute_stats(spec: _config.DomainSpec) -> dict:
    """Reads every training episode of `spec` (images skipped) and summarizes it."""
    reader = _readers.open_reader(spec)
    train_idx, _ = _rlds.split_indices(spec, len(reader))
    acts, props = [], []
    skipped = collections.Counter()
    n_static = n_samples = 0
    for i in train_idx:
        try:
            ep = reader.read(i, with_images=False)
        except _rlds.BadEpisode as e:
            skipped[e.reason] += 1
            continue
        acts.append(ep.traj)
        props.append(ep.proprio if ep.proprio is not None else ep.traj)
        n_static += ep.num_static
        n_samples += len(ep.frames)
    if not acts:
        raise ValueError(f"dataset {spec.name!r}: no usable training episodes (skipped: {dict(skipped)})")
    a, p = np.concatenate(acts), np.concatenate(props)
    return {
        "domain": spec.name,
        "domain_id": spec.domain_id,
        "action_mode": spec.action_mode,
        "real_action_dim": spec.real_action_dim,
        "num_episodes": len(acts),
        "num_transitions": len(a),
        "num_samples": int(n_samples),
        "num_static_frames": int(n_static),
        "skipped_episodes": dict(skipped),
        "actions": _summ(a),
        "proprio": _summ(p),
        "stats_version": STATS_VERSION,
    }


def cache_path(spec: _config.DomainSpec) -> str:
    reader_dir, files = _readers.source(spec)
    name = f"xvla_stats-{spec.name}-{_digest(spec, files)}.json"
    if os.access(reader_dir, os.W_OK):
        return os.path.join(reader_dir, name)
    return os.path.join(os.path.expanduser("~/.cache/xvla_jax/stats"), name)


def get_stats(spec: _config.DomainSpec, *, recompute: bool = False) -> dict:
    """Cached stats for `spec` (computed and written on a miss)."""
    path = cache_path(spec)
    if not recompute and os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    stats = compute_stats(spec)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + f".tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(stats, f)
    os.replace(tmp, path)
    return stats


def all_stats(cfg: _config.DataConfig, *, recompute: bool = False) -> dict[str, dict]:
    """{domain name: stats} for every domain (what the checkpoint's meta stores)."""
    return {d.name: get_stats(d, recompute=recompute) for d in cfg.domains}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="JSON file with a DataConfig dict (e.g. DIR/data_config.json)")
    p.add_argument("--domain", action="append", help="only these domains (repeatable)")
    p.add_argument("--recompute", action="store_true")
    a = p.parse_args(argv)
    with open(a.config) as f:
        cfg = _config.DataConfig.from_dict(json.load(f))
    out = {}
    for d in cfg.domains:
        if a.domain and d.name not in a.domain:
            continue
        s = get_stats(d, recompute=a.recompute)
        out[d.name] = {
            k: s[k] for k in ("num_episodes", "num_transitions", "num_samples", "num_static_frames", "skipped_episodes")
        } | {"path": cache_path(d)}
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
