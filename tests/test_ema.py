"""EMA of the weights: the in-step update, exact resume, and that eval / serving restore the EMA."""

import jax
import numpy as np
import pytest
from training_fixtures import mesh, micro_config, train_config

from xvla_jax import checkpoint, sharding, train
from xvla_jax.training import ema, fake_data, optimizer, state, step


def test_ema_update_inside_the_train_step():
    cfg = micro_config()
    opt = optimizer.from_dict(dict(lr=1e-3, total_steps=100))
    s = state.setup(cfg, opt, mesh((1, 1, 1)), sharding.DEFAULT_RULES, min_bytes=0, ema_decay=0.9)
    st = state.create(s, state.init_model_params(s, 0), 0)
    before = jax.device_get(st.params)
    with jax.set_mesh(s.mesh):
        new, _ = step.jit_train_step(s, 2)(
            st, step.put_batch(s, fake_data.make_batch(cfg, 2)), step.total_steps_input(s)
        )
    d = float(ema.decay_at(0, 0.9))
    assert d == pytest.approx(0.1)  # warm-up: (1 + 0) / (10 + 0)
    want = jax.tree.map(lambda e, p: d * e + (1 - d) * p, before, jax.device_get(new.params))
    for x, y in zip(jax.tree.leaves(want), jax.tree.leaves(jax.device_get(new.ema))):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    assert state.model_params(s, new) is new.ema  # what the in-training eval scores
    with pytest.raises(ValueError, match="ema.decay"):
        ema.check_decay(1.0)


@pytest.mark.slow  # ~20 s: three short training runs
def test_resume_is_exact_and_checkpoint_params_are_the_ema(tmp_path):
    over = {"ema.decay": 0.5, "num_steps": 4}
    full = train.main(train_config(**over), str(tmp_path / "full"))
    part = str(tmp_path / "part")
    train.main(train_config(**dict(over, num_steps=2)), part)
    resumed = train.main(train_config(**over), part)
    assert full["train"]["loss"] == resumed["train"]["loss"]
    a, _ = checkpoint.restore_params(str(tmp_path / "full"))  # what eval, Policy and fine-tuning read
    b, _ = checkpoint.restore_params(part)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)  # bit for bit on CPU
    with checkpoint.Manager(str(tmp_path / "full"), read_only=True) as m:
        online = m.restore_as_stored(4, "train_state")[0]["online_params"]
    gap = max(
        float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(online))
    )
    assert gap > 0  # `params` is the average, not the optimizer's weights
