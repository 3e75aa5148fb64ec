"""The sharded train step equals the 1-device step, keeps its layouts and compiles once."""

import jax
import numpy as np
import pytest
from flax import nnx
from jax.sharding import PartitionSpec as P
from training_fixtures import make_setup, micro_config

from xvla_jax.training import fake_data, state, step

STEPS = 2
BATCH = 8


def _run(shape):
    cfg = micro_config()
    # eps 1e-6 keeps Adam from amplifying ~1e-9 gradient round-off into lr-sized sign flips
    s = make_setup(cfg, shape, eps=1e-6)
    params = jax.device_put(jax.device_get(state.init_model_params(make_setup(cfg), 0)), s.model_param_shardings)
    st = state.create(s, params, 0)
    fn = step.jit_train_step(s, BATCH)
    it = fake_data.FakeIterator(cfg, BATCH, seed=3)
    losses = []
    with jax.set_mesh(s.mesh), nnx.logical_axis_rules(list(s.activation_rules)):
        for _ in range(STEPS):
            st, m = fn(st, step.put_batch(s, next(it)), step.total_steps_input(s))
            losses.append(float(m["loss"]))
    return {"losses": losses, "state": st, "cache": fn._cache_size(), "setup": s}


@pytest.fixture(scope="module")
def reference():
    return _run((1, 1, 1))


def _compare(ref, got):
    np.testing.assert_allclose(got["losses"], ref["losses"], rtol=1e-5, atol=1e-5)
    a, b = jax.device_get(ref["state"].params), jax.device_get(got["state"].params)
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        np.testing.assert_allclose(y, x, rtol=1e-4, atol=2e-6, err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize(
    "shape",
    [
        (2, 2, 2),
        pytest.param((8, 1, 1), marks=pytest.mark.slow),
        pytest.param((2, 4, 1), marks=pytest.mark.slow),
        pytest.param((1, 1, 8), marks=pytest.mark.slow),
    ],
)
def test_sharded_step_matches_one_device(reference, shape):
    got = _run(shape)
    _compare(reference, got)
    # one compilation for all steps: output layouts == input layouts
    assert got["cache"] == 1
    st, s = got["state"], got["setup"]
    fc1 = st.params["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
    mu = st.opt_state[1].mu["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
    nu = st.opt_state[1].nu["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
    want = s.model_param_shardings["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"].spec
    assert fc1.sharding.spec == mu.sharding.spec == nu.sharding.spec == want
    if shape == (2, 2, 2):
        assert want == P(None, "fsdp", "tensor")
        assert fc1.addressable_shards[0].data.shape == (1, 16, 64)
    assert st.step.sharding.spec == P()
