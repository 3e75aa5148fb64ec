"""Config files: they build, lock, parse variants, and their values make valid typed configs."""

import os
import sys

import numpy as np
import pytest
from ml_collections.config_flags import config_flags

from configs import demo, finetune, peft, pretrain
from xvla_jax import config_defaults, domains
from xvla_jax.data import config as data_config
from xvla_jax.models import config as model_config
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
def test_configs_are_locked_and_build_a_typed_experiment(mod, arg):
    c = mod.get_config(arg)
    assert c.is_locked
    exp = experiment.from_config(c)
    m, o = exp.model, exp.optimizer
    assert o.b1 == 0.9 and o.b2 == 0.95 and o.eps == 1e-8 and o.clip_norm == 1.0
    assert o.schedule.total_steps == c.num_steps
    assert m.transformer.num_domains >= 1
    with pytest.raises(AttributeError):
        c.not_a_key = 1


def test_pretrain_config_has_the_papers_recipe():
    c = pretrain.get_config()
    assert c.batch_size == 1024 and c.num_steps == 200_000 and c.optimizer.lr == 1e-4
    assert c.optimizer.learning_coef == 0.1 and c.data.mixture == "xvla_pretrain"
    assert c.model.transformer.hidden_size == 1024 and c.model.transformer.depth == 24
    ids = {d["name"]: d["domain_id"] for d in c.data.domains}
    assert ids["agibot"] == 15 and ids["droid_left"] == 13 and ids["robomind_franka_dual"] == 17


def test_finetune_and_peft_configs_set_the_two_step_schedule_and_lora():
    c = finetune.get_config("init=/x")
    assert c.optimizer.freeze_steps == 1000 and c.optimizer.warmup_steps == 1000 and c.init.workdir == "/x"
    p = peft.get_config("init=/x")
    assert p.lora.enabled and p.lora.rank == 8 and p.lora.alpha == 16.0


def test_parse_arg_types_values_and_flags_and_refuses_unknown_names():
    a = config_defaults.parse_arg("variant=small,fake,steps=7", variant="tiny", fake=False, steps=1)
    assert (a.variant, a.fake, a.steps) == ("small", True, 7)
    with pytest.raises(ValueError, match="unknown"):
        config_defaults.parse_arg("bogus=1", variant="tiny")


def test_adapt_copies_and_freshens_domain_rows_and_refuses_other_shapes():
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


def _without_the_checkout(monkeypatch, tmp_path):
    """sys.path without the repository root and no `configs` package imported: what a user's machine has."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if not os.path.isdir(os.path.join(p or ".", "configs"))])
    for name in [m for m in sys.modules if m == "configs" or m.startswith("configs.")]:
        monkeypatch.delitem(sys.modules, name)


CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


@pytest.mark.parametrize("name,arg", [("demo", "fake"), ("pretrain", None), ("finetune", "demo"), ("peft", None)])
def test_repo_configs_load_without_the_checkout_on_the_path(monkeypatch, tmp_path, name, arg):
    """The loader train.py uses (ml_collections' config-file flag) runs each config file with only xvla_jax."""
    _without_the_checkout(monkeypatch, tmp_path)
    path = os.path.join(CONFIG_DIR, f"{name}.py") + (f":{arg}" if arg else "")
    c = config_flags.ConfigFileFlagParser(name="config").parse(path)
    assert c.is_locked and experiment.from_config(c).model.transformer.num_domains >= 1
    assert "configs" not in sys.modules


def test_user_config_file_in_another_directory_loads(monkeypatch, tmp_path):
    _without_the_checkout(monkeypatch, tmp_path)
    user = tmp_path / "elsewhere" / "my_robot.py"
    user.parent.mkdir()
    user.write_text(
        "from xvla_jax import config_defaults\n\n\n"
        "def get_config(arg=None):\n"
        "    a = config_defaults.parse_arg(arg, steps=3)\n"
        "    c = config_defaults.base_config()\n"
        "    c.model = config_defaults.demo_model()\n"
        "    c.num_steps = a.steps\n"
        "    c.lock()\n"
        "    return c\n"
    )
    c = config_flags.ConfigFileFlagParser(name="config").parse(f"{user}:steps=7")
    assert c.num_steps == 7 and experiment.from_config(c).model.image_size == 32


def test_pretrain_domains_come_from_the_released_table():
    c = pretrain.get_config()
    for d in c.data.domains:
        released = domains.by_name(d["name"])
        assert (d["domain_id"], d["control_hz"], d["qdur"]) == (released.domain_id, released.control_hz, released.qdur)
    assert data_config.MIXTURES["xvla_pretrain"] == {
        d["name"]: domains.by_name(d["name"]).pretrain_weight for d in c.data.domains
    }
    assert sum(domains.PRETRAIN_MIXTURE.values()) == pytest.approx(1.0)


def test_model_config_is_hashable_and_compares_by_value():
    a, b = model_config.variant("tiny"), model_config.variant("tiny")
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a.encoder == {"kind": "patch_text", "size": "tiny"}
    c = a.replace(encoder={"kind": "patch_text", "size": "small"})
    assert c != a and hash(c) != hash(a)
    assert model_config.XVLAConfig.from_dict(a.to_dict()) == a
    assert type(a.to_dict()["encoder"]) is dict  # JSON-ready in checkpoint metadata
    with pytest.raises(TypeError):
        a.encoder["size"] = "base"  # read-only: a hash cannot change under a cache
    assert hash(model_config.variant("0.9b")) == hash(model_config.variant("0.9b"))
