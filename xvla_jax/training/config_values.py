"""Start-up range checks of the trainer's config values: impossible numbers fail before anything runs.

`num_steps=-1` or `checkpoint.every=-5` used to be accepted and do nothing; `check` lists every key out of
range in one error (key, value, what is allowed), so a user fixes them all in one go.
"""

from __future__ import annotations

from typing import Any

# key -> (minimum, what the allowed values mean); integers unless listed in _FLOATS.
_MINIMA: dict[str, tuple[float, str]] = {
    "num_steps": (1, ">= 1"),
    "max_minutes": (0.0, ">= 0 (0 = no budget)"),
    "batch_size": (1, ">= 1"),
    "log_every": (1, ">= 1"),
    "mesh_devices": (0, ">= 0 (0 = all devices)"),
    "sharding_min_bytes": (0, ">= 0"),
    "checkpoint.every": (0, ">= 0 (0 = only at the end)"),
    "checkpoint.keep": (0, ">= 0 (0 = keep all)"),
    "checkpoint.keep_period": (0, ">= 0 (0 = none)"),
    "eval.every": (0, ">= 0 (0 = only at the end)"),
    "eval.num_batches": (0, ">= 0 (0 = no evaluation)"),
    "eval.batch_size": (1, ">= 1"),
    "eval.num_steps": (1, ">= 1"),
    "eval.frames_per_episode": (1, ">= 1"),
    "data.frames_per_episode": (1, ">= 1"),
    "data.shuffle_window": (0, ">= 0"),
    "data.num_workers": (0, ">= 0"),
    "data.num_shards": (0, ">= 0 (0 = the checkpoint's, else the process count)"),
    "data.read_threads": (0, ">= 0"),
    "data.prefetch": (0, ">= 0"),
    "skips.scan_episodes": (-1, ">= -1 (-1 = every episode, 0 = no scan)"),
    "synthetic.episodes": (1, ">= 1"),
    "synthetic.image_size": (1, ">= 1"),
    "optimizer.lr": (0.0, ">= 0"),
    "optimizer.learning_coef": (0.0, ">= 0"),
    "optimizer.weight_decay": (0.0, ">= 0"),
    "optimizer.clip_norm": (0.0, ">= 0 (0 disables)"),
    "optimizer.eps": (0.0, ">= 0"),
    "optimizer.freeze_steps": (0, ">= 0"),
    "optimizer.warmup_steps": (0, ">= 0"),
    "optimizer.total_steps": (0, ">= 0 (0 = num_steps)"),
}
_FRACTIONS = ("optimizer.b1", "optimizer.b2", "optimizer.min_lr_ratio", "skips.max_share")


def _get(config: Any, key: str):
    node = config
    for part in key.split("."):
        try:
            node = node[part]
        except (KeyError, TypeError, AttributeError):
            return None  # a key this config does not have (older configs): nothing to check
    return node


def problems(config: Any) -> list[str]:
    """`"key=value: expected ..."` for every out-of-range value of `config` (a ConfigDict or nested dict)."""
    out = []
    for key, (lo, want) in _MINIMA.items():
        v = _get(config, key)
        if v is None:
            continue
        if (
            isinstance(v, bool)
            or not isinstance(v, (int, float))
            or (isinstance(lo, int) and isinstance(v, float) and not float(v).is_integer())
        ):
            out.append(f"config.{key}={v!r}: expected a number {want}")
        elif not v >= lo:  # also catches NaN
            out.append(f"config.{key}={v!r}: expected {want}")
    for key in _FRACTIONS:
        v = _get(config, key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0):
            out.append(f"config.{key}={v!r}: expected a number in [0, 1]")
    if _get(config, "lora.enabled") and not (_get(config, "lora.rank") or 0) >= 1:
        out.append(f"config.lora.rank={_get(config, 'lora.rank')!r}: expected >= 1 with lora.enabled")
    return out


def check(config: Any) -> None:
    """Raises ValueError listing every impossible value (see `problems`)."""
    bad = problems(config)
    if bad:
        raise ValueError(f"{len(bad)} impossible config value(s): " + "; ".join(bad))
