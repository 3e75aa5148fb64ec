"""Config files: they build, lock, parse variants, and their values make valid typed configs."""

import numpy as np
import pytest

from configs import common, demo, finetune, peft, pretrain
from xvla_jax.training import experiment
from xvla_jax.training import finetune as ft


@pytest.mark.parametrize(
    "mod,arg",
    [
        (demo, None),
        (demo, "fake,steps=5"),
        (pretrain, None),
        (finetune, None),
        (finetune, "demo,new_domain=3,copy_from=0"),
        (peft, None),
    ],
)
def test_configs_build_typed(mod, arg):
    c = mod.get_config(arg)
    assert c.is_locked
    exp = experiment.from_config(c)
    m, o = exp.model, exp.optimizer
    assert o.b1 == 0.9 and o.b2 == 0.95 and o.eps == 1e-8 and o.clip_norm == 1.0
    assert o.schedule.total_steps == c.num_steps
    assert m.transformer.num_domains >= 1
    with pytest.raises(AttributeError):
        c.not_a_key = 1


def test_pretrain_recipe_numbers():
    c = pretrain.get_config()
    assert c.batch_size == 1024 and c.num_steps == 200_000 and c.optimizer.lr == 1e-4
    assert c.optimizer.learning_coef == 0.1 and c.data.mixture == "xvla_pretrain"
    assert c.model.transformer.hidden_size == 1024 and c.model.transformer.depth == 24
    ids = {d["name"]: d["domain_id"] for d in c.data.domains}
    assert ids["agibot"] == 15 and ids["droid_left"] == 13 and ids["robomind_franka_dual"] == 17


def test_finetune_and_peft_recipe():
    c = finetune.get_config("init=/x")
    assert c.optimizer.freeze_steps == 1000 and c.optimizer.warmup_steps == 1000 and c.init.workdir == "/x"
    p = peft.get_config("init=/x")
    assert p.lora.enabled and p.lora.rank == 8 and p.lora.alpha == 16.0


def test_parse_arg():
    a = common.parse_arg("variant=small,fake,steps=7", variant="tiny", fake=False, steps=1)
    assert (a.variant, a.fake, a.steps) == ("small", True, 7)
    with pytest.raises(ValueError, match="unknown"):
        common.parse_arg("bogus=1", variant="tiny")


def test_finetune_adapt_domain_rows():
    fresh = {
        "transformer": {
            "soft_prompts": {"table": np.zeros((5, 2, 3), np.float32)},
            "pos_emb": np.zeros((4, 3), np.float32),
        }
    }
    pre = {
        "transformer": {
            "soft_prompts": {"table": np.arange(4 * 6, dtype=np.float32).reshape(4, 2, 3)},
            "pos_emb": np.ones((4, 3), np.float32),
        }
    }
    out = ft.adapt(fresh, pre, fresh_domains=[1], copy_domains={4: 2})
    t = out["transformer"]["soft_prompts"]["table"]
    np.testing.assert_array_equal(t[0], pre["transformer"]["soft_prompts"]["table"][0])
    np.testing.assert_array_equal(t[1], 0.0)  # fresh init
    np.testing.assert_array_equal(t[4], pre["transformer"]["soft_prompts"]["table"][2])  # new row from domain 2
    np.testing.assert_array_equal(out["transformer"]["pos_emb"], 1.0)
    bad = {
        "transformer": {
            "soft_prompts": {"table": np.zeros((4, 2, 3), np.float32)},
            "pos_emb": np.zeros((5, 3), np.float32),
        }
    }
    with pytest.raises(Exception, match="pos_emb: checkpoint"):
        ft.adapt(fresh, bad)
