import json

import numpy as np
import pytest

from xvla_jax.data import sharded


class Counter:
    """A toy shard iterator: shard s yields batches [[s, i], [s, i]] for i = 0, 1, ...; bytes state."""

    def __init__(self, shard):
        self.shard, self.i = shard, 0

    def __next__(self):
        self.i += 1
        return {"x": np.array([[self.shard, self.i - 1]] * 2)}

    def get_state(self):
        return json.dumps({"i": self.i}).encode()

    def set_state(self, s):
        self.i = json.loads(s)["i"]


def _make(s, n):
    return Counter(s)


def test_global_batch_rows_do_not_depend_on_the_process_count():
    one = sharded.ShardedIterator(_make, num_shards=4)
    two = [sharded.ShardedIterator(_make, num_shards=4, process_index=p, process_count=2) for p in range(2)]
    for _ in range(3):
        g1 = next(one)["x"]
        g2 = np.concatenate([next(it)["x"] for it in two])
        np.testing.assert_array_equal(g1, g2)
    assert two[1].shards == [2, 3]


def test_state_saved_by_two_processes_resumes_in_one_and_back():
    two = [sharded.ShardedIterator(_make, num_shards=2, process_index=p, process_count=2) for p in range(2)]
    for it in two:
        next(it)
        next(it)
    merged = {"num_shards": 2, "shards": {**two[0].get_state()["shards"], **two[1].get_state()["shards"]}}
    one = sharded.ShardedIterator(_make, num_shards=2)
    one.set_state(json.loads(json.dumps(merged)))  # through JSON, as in the checkpoint
    np.testing.assert_array_equal(next(one)["x"][:, 1], [2, 2, 2, 2])
    back = sharded.ShardedIterator(_make, num_shards=2, process_index=1, process_count=2)
    back.set_state(one.get_state())
    np.testing.assert_array_equal(next(back)["x"], [[1, 3], [1, 3]])


def test_mismatched_shard_counts_are_explained():
    with pytest.raises(ValueError, match="multiple of the process count"):
        sharded.ShardedIterator(_make, num_shards=3, process_index=0, process_count=2)
    it = sharded.ShardedIterator(_make, num_shards=2)
    with pytest.raises(ValueError, match="num_shards=4"):
        it.set_state({"num_shards": 4, "shards": {}})


def test_checkpoint_payload_round_trips_for_sharded_and_plain_iterators():
    it = sharded.ShardedIterator(_make, num_shards=2)
    next(it)
    payload = json.loads(json.dumps(sharded.checkpoint_state(it)))
    assert payload["kind"] == "sharded" and sorted(payload["shards"]) == ["0", "1"]
    fresh = sharded.ShardedIterator(_make, num_shards=2)
    sharded.restore_state(fresh, payload)
    np.testing.assert_array_equal(next(fresh)["x"], next(it)["x"])

    plain = Counter(0)
    next(plain)
    payload = json.loads(json.dumps(sharded.checkpoint_state(plain)))
    assert payload == {"kind": "per_process", "states": [{"__bytes__": payload["states"][0]["__bytes__"]}]}
    other = Counter(0)
    sharded.restore_state(other, payload)
    assert other.i == 1
    with pytest.raises(ValueError, match="saved by 2 processes"):
        sharded.restore_state(Counter(0), {"kind": "per_process", "states": [{"__bytes__": "e30="}, {"x": 1}]})
    with pytest.raises(ValueError, match="not"):
        sharded.restore_state(Counter(0), {"kind": "sharded", "num_shards": 2, "shards": {}})
