"""Data shards that make the input stream independent of the number of processes.

The global batch is the concatenation of `num_shards` shard batches (each `global_batch / num_shards` samples,
shard `s` reading episodes `[s::num_shards]` of every domain with its own seeds). A process owns a contiguous
range of shards, so 1 process × 8 devices, 2 processes × 4 devices and 4 processes × 2 devices see the same
global batches in the same row order, and a checkpoint written by one topology resumes on another (the state of
every shard is saved, see `gather_state`). `num_shards` must be a multiple of the process count.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np


def owned_shards(num_shards: int, process_index: int, process_count: int) -> list[int]:
    if num_shards < 1 or num_shards % process_count:
        raise ValueError(
            f"data.num_shards={num_shards} must be a positive multiple of the process count "
            f"({process_count}) so that every process owns the same number of shards"
        )
    per = num_shards // process_count
    return list(range(process_index * per, (process_index + 1) * per))


def _concat(batches: list[Any]) -> Any:
    import jax

    if len(batches) == 1:
        return batches[0]
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *batches)


def _encode(state: Any) -> Any:
    # Grain states are JSON-able dicts; some iterators (fake data) use bytes: keep both exactly.
    if isinstance(state, bytes):
        return {"__bytes__": base64.b64encode(state).decode()}
    return state


def _decode(state: Any) -> Any:
    if isinstance(state, dict) and set(state) == {"__bytes__"}:
        return base64.b64decode(state["__bytes__"])
    return state


class ShardedIterator(Iterator):
    """Yields the concatenation of this process's shard batches; state covers the owned shards."""

    def __init__(
        self, make_shard: Callable[[int, int], Any], *, num_shards: int, process_index: int = 0, process_count: int = 1
    ):
        """`make_shard(shard_index, num_shards)` builds one shard's iterator of local shard batches."""
        self.num_shards = num_shards
        self.shards = owned_shards(num_shards, process_index, process_count)
        self._its = {s: make_shard(s, num_shards) for s in self.shards}

    def __iter__(self):
        return self

    def __next__(self):
        return _concat([next(self._its[s]) for s in self.shards])

    def get_state(self) -> dict:
        return {
            "num_shards": self.num_shards,
            "shards": {str(s): _encode(self._its[s].get_state()) for s in self.shards},
        }

    def set_state(self, state: dict) -> None:
        if isinstance(state, (bytes, str)):
            state = json.loads(state)
        saved = int(state.get("num_shards", -1))
        if saved != self.num_shards:
            raise ValueError(
                f"the checkpoint's data stream has num_shards={saved} but this run uses data.num_shards="
                f"{self.num_shards}; set --config.data.num_shards={saved} to resume it exactly"
            )
        missing = [s for s in self.shards if str(s) not in state["shards"]]
        if missing:
            raise ValueError(f"the checkpoint's data state lacks shards {missing} (has {sorted(state['shards'])})")
        for s in self.shards:
            self._its[s].set_state(_decode(state["shards"][str(s)]))

    def close(self) -> None:
        for it in self._its.values():
            if hasattr(it, "close"):
                it.close()


def _allgather_json(obj: Any) -> list[Any]:
    """`obj` of every process, in process order (a collective; JSON-able values of any size)."""
    import jax

    if jax.process_count() == 1:
        return [obj]
    from jax.experimental import multihost_utils

    blob = np.frombuffer(json.dumps(obj).encode(), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([blob.size], np.int64))).reshape(-1)
    padded = np.zeros((int(sizes.max()),), np.uint8)
    padded[: blob.size] = blob
    rows = np.asarray(multihost_utils.process_allgather(padded)).reshape(len(sizes), -1)
    return [json.loads(bytes(r[: int(n)]).decode()) for r, n in zip(rows, sizes)]


def gather_state(it: ShardedIterator) -> dict:
    """The state of all shards of all processes (a collective: every process must call it)."""
    parts = _allgather_json(it.get_state())
    merged = {"num_shards": it.num_shards, "shards": {}}
    for part in parts:
        merged["shards"].update(part["shards"])
    return merged


def checkpoint_state(it) -> dict:
    """The JSON payload of the checkpoint's `data` item for any iterator (collective across processes).

    A `ShardedIterator` saves every shard's state, so the checkpoint resumes on any process count that divides
    `num_shards`. Other iterators (e.g. fake data) save one state per process.
    """
    if isinstance(it, ShardedIterator):
        return {"kind": "sharded", **gather_state(it)}
    return {"kind": "per_process", "states": _allgather_json(_encode(it.get_state()))}


def restore_state(it, payload: dict, *, where: str = "checkpoint") -> None:
    """Put `payload` (from `checkpoint_state`) into `it`, this process's part of it."""
    import jax

    kind = payload.get("kind")
    if kind == "sharded":
        if not isinstance(it, ShardedIterator):
            raise ValueError(
                f"{where}: the data state is sharded (num_shards={payload.get('num_shards')}) but this "
                "run's iterator is not; use the same data source as the saved run"
            )
        it.set_state(payload)
        return
    if kind != "per_process":
        raise ValueError(f"{where}: unknown data state kind {kind!r}")
    states = payload["states"]
    n, p = len(states), jax.process_count()
    if n == p:
        it.set_state(_decode(states[jax.process_index()]))
    elif all(s == states[0] for s in states):  # identical per-process states (layout-independent iterators)
        it.set_state(_decode(states[0]))
    else:
        raise ValueError(
            f"{where}: the data state was saved by {n} processes with different states and this run "
            f"has {p}; resume with {n} processes (or train with data.num_shards set)"
        )
