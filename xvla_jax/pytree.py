"""Dotted paths of pytree leaves: the one place a `jax.tree_util` key path becomes a string.

Parameter paths read like `transformer.blocks.attn.qkv.kernel`, the same string in sharding rules, optimizer
groups, LoRA targets, checkpoint reports and fine-tuning tables, whatever key type (dict key, attribute,
sequence index) the tree uses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax


def key_name(key: Any) -> str:
    """One key-path entry (`DictKey`, `GetAttrKey`, `SequenceKey`, ...) as a string."""
    return str(getattr(key, "key", getattr(key, "name", getattr(key, "idx", key))))


def path_keys(path: Sequence[Any]) -> tuple[str, ...]:
    return tuple(key_name(k) for k in path)


def path_str(path: Sequence[Any]) -> str:
    return ".".join(path_keys(path))


def tree_paths(tree: Any, *, is_leaf: Callable[[Any], bool] | None = None) -> dict[str, Any]:
    """`{"a.b.c": leaf}` for a pytree (reports, path matching, comparing two trees)."""
    return {path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_leaf)[0]}
