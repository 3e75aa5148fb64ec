"""Orbax checkpoint layout, restore onto other meshes/device counts, shape errors, atomicity, retention."""

import json
import os

import jax
import numpy as np
import pytest
from training_fixtures import make_setup, micro_config

from xvla_jax import checkpoint
from xvla_jax.training import fake_data, state
from xvla_jax.training.run_state import train_state_item


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A checkpoint written from an fsdp=8 mesh: params, train_state, data iterator, meta."""
    wd = str(tmp_path_factory.mktemp("ck"))
    cfg = micro_config()
    s8 = make_setup(cfg, (1, 8, 1))
    st = state.create(s8, state.init_model_params(s8, 0), 0)
    it = fake_data.FakeIterator(cfg, 2)
    for _ in range(3):
        next(it)
    with checkpoint.Manager(wd) as m:
        m.save(
            7,
            params=st.params,
            train_state=train_state_item(st, False),
            data_iter=it,
            meta={"model": cfg.to_dict(), "source": "train"},
        )
    return wd, cfg, jax.device_get(st.params), jax.device_get(st.opt_state), s8


def test_a_step_holds_the_four_items_and_one_json_of_iterator_states(saved):
    wd, *_ = saved
    d = os.path.join(wd, "checkpoints", "7")
    assert {"params", "train_state", "data", "meta"} <= set(os.listdir(d))
    with open(os.path.join(d, "data", "metadata")) as f:  # every process's iterator state, one JSON
        data = json.load(f)
    assert data["kind"] == "per_process" and len(data["states"]) == 1
    assert checkpoint.latest_step(wd) == 7
    with open(os.path.join(d, "meta", "metadata")) as f:
        assert json.load(f)["step"] == 7


def test_latest_step_retries_when_a_writer_deletes_a_step_while_it_lists(saved, monkeypatch):
    """A reader beside a training run: Orbax lists the step directories, the run deletes an old one (`keep`),
    Orbax's stat of it raises FileNotFoundError; the listing is retried, and a lasting failure still raises."""
    wd, *_ = saved
    real, failures = checkpoint.Manager, {"left": 2}

    def flaky(*args, **kwargs):
        if failures["left"]:
            failures["left"] -= 1
            raise FileNotFoundError(2, "No such file or directory", os.path.join(wd, "checkpoints", "4"))
        return real(*args, **kwargs)

    monkeypatch.setattr(checkpoint, "Manager", flaky)
    assert checkpoint.latest_step(wd) == 7 and failures["left"] == 0
    failures["left"] = 5
    with pytest.raises(FileNotFoundError):
        checkpoint.latest_step(wd, attempts=3)


@pytest.mark.parametrize("shape", [(1, 4, 1), (1, 1, 1), (2, 2, 2)])
def test_restore_onto_other_device_counts_gives_the_saved_values_in_the_target_shardings(saved, shape):
    wd, cfg, params, opt, s8 = saved
    s = make_setup(cfg, shape)
    it = fake_data.FakeIterator(cfg, 2)
    with checkpoint.Manager(wd) as m:
        p, ts, meta = m.restore(
            7, abstract_params=s.abstract.params, abstract_train_state=train_state_item(s.abstract, False), data_iter=it
        )
    assert it.next_index == 3 and meta["source"] == "train"
    k = p["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
    assert k.sharding == s.model_param_shardings["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
    assert len(k.sharding.device_set) == shape[0] * shape[1] * shape[2]
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(jax.device_get(p))):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(opt), jax.tree.leaves(jax.device_get(ts["opt_state"]))):
        np.testing.assert_array_equal(a, b)


def test_restore_params_reads_params_and_meta_and_lists_the_steps_for_a_missing_one(saved):
    wd, cfg, params, *_ = saved
    p, meta = checkpoint.restore_params(wd)
    assert meta["step"] == 7 and meta["model"] == cfg.to_dict()
    np.testing.assert_array_equal(p["transformer"]["pos_emb"], params["transformer"]["pos_emb"])
    with pytest.raises(FileNotFoundError, match="available"):
        checkpoint.restore_params(wd, 99)


def test_shape_mismatch_lists_params(saved):
    wd, *_ = saved
    other = micro_config(transformer=dict(hidden_size=48, num_heads=2))
    s = make_setup(other)
    with checkpoint.Manager(wd) as m, pytest.raises(checkpoint.ShapeMismatchError) as e:
        m.restore(7, abstract_params=s.abstract.params)
    msg = str(e.value)
    assert "transformer.pos_emb: checkpoint (64, 32) vs config (64, 48)" in msg
    assert "different shapes" in msg


def test_retention_keeps_the_last_two_and_every_fourth_and_a_temporary_dir_is_no_step(tmp_path):
    wd = str(tmp_path)
    x = {"w": np.arange(4.0, dtype=np.float32)}
    with checkpoint.Manager(wd, keep=2, keep_period=4) as m:
        for s in range(1, 7):
            m.save(s, params=jax.tree.map(lambda a, s=s: a + s, x), meta={})
    steps = sorted(int(d) for d in os.listdir(os.path.join(wd, "checkpoints")) if d.isdigit())
    assert steps == [4, 5, 6]  # last 2 + every 4th
    # a crash mid-save leaves only a temporary directory, which is never taken for a checkpoint
    os.makedirs(os.path.join(wd, "checkpoints", "9.orbax-checkpoint-tmp-123", "params"))
    assert checkpoint.latest_step(wd) == 6
    p, meta = checkpoint.restore_params(wd)
    np.testing.assert_array_equal(p["w"], x["w"] + 6)


def test_save_inference_round_trips_params_and_meta(tmp_path):
    x = {"transformer": {"w": np.ones((2, 3), np.float32)}}
    checkpoint.save_inference(str(tmp_path), 0, x, {"source": "convert"})
    p, meta = checkpoint.restore_params(str(tmp_path), 0)
    assert meta == {"source": "convert", "step": 0}
    np.testing.assert_array_equal(p["transformer"]["w"], x["transformer"]["w"])
