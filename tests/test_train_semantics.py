"""Start-up semantics of a training run: auto tokenizer, chunk_len from the model, vocabulary range, LR notice."""

from __future__ import annotations

import os
import subprocess
import sys

import data_fixtures as F
import numpy as np
import pytest
from training_fixtures import micro_config, train_config

from configs import sim_fetch
from xvla_jax.data import tokenizer
from xvla_jax.training import data_setup, experiment, fake_data, optimizer, run_meta

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _synth_config(**over):
    d = F.synthetic_dict()
    domains = [s for s in d["domains"] if s["name"] == "synth_quat"]
    return train_config(**{"fake_data": False, "data.domains": domains, "data.tokenizer_path": "", **over})


def _resolve(config, workdir: str):
    exp = experiment.from_config(config)
    return data_setup.resolve(exp.data, exp.model, exp.seed, workdir)


def test_auto_tokenizer_from_instructions_and_chunk_len_from_the_model(tmp_path):
    mcfg = micro_config(transformer={"num_actions": 6})
    dcfg = _resolve(_synth_config(model=mcfg.to_dict()), str(tmp_path))
    assert dcfg.chunk_len == 6
    assert dcfg.tokenizer_path == str(tmp_path / "auto_tokenizer")

    tok = tokenizer.Tokenizer(dcfg.tokenizer_path, 8)
    ids = tok.encode("pick up the red block")
    assert 1 not in ids  # no word of an instruction is <unk> (id 1)


def test_chunk_len_mismatch_fails_at_start_up(tmp_path):
    c = _synth_config(model=micro_config(transformer={"num_actions": 4}).to_dict())
    with c.unlocked():
        c.data.chunk_len = 30
    with pytest.raises(ValueError, match="chunk_len=30 != model.transformer.num_actions=4"):
        _resolve(c, str(tmp_path))


def test_model_owned_sizes_under_data_are_refused(tmp_path):
    c = _synth_config()
    with c.unlocked():
        c.data.image_size = 32
    with pytest.raises(ValueError, match=r"config.data sets \['image_size'\], which the model owns"):
        experiment.from_config(c)


def test_text_ids_out_of_the_model_vocabulary_fail_loudly(tmp_path):
    small = micro_config(encoder={"kind": "patch_text", "size": "tiny", "vocab_size": 8})
    with pytest.raises(ValueError, match="has 1[0-9] tokens but the model's token embedding has 8 rows"):
        _resolve(_synth_config(model=small.to_dict()), str(tmp_path))
    assert fake_data.vocab_size(small) == 8
    batch = next(fake_data.FakeIterator(small, 4))
    assert int(np.max(batch.observation.text_ids)) < 8  # fake data draws below the model's vocabulary


def test_resume_notice_names_only_a_changed_lr_schedule():
    ocfg = optimizer.from_dict({"lr": 1e-3, "use_cosine_decay": True, "total_steps": 200})
    prev = {"num_steps": 100, "optimizer": {"lr": 1e-3, "use_cosine_decay": True, "total_steps": 0}}
    msg = run_meta.schedule_notice(prev, ocfg)
    assert "total_steps 100 -> 200" in msg and "LR schedule changed" in msg
    same = {"num_steps": 200, "optimizer": {"lr": 1e-3, "use_cosine_decay": True, "total_steps": 0}}
    assert run_meta.schedule_notice(same, ocfg) is None
    const = optimizer.from_dict({"lr": 1e-3, "total_steps": 200})  # a constant LR has no length to change
    assert run_meta.schedule_notice({"num_steps": 100, "optimizer": {"lr": 1e-3}}, const) is None
    assert "lr 0.01 -> 0.001" in run_meta.schedule_notice({"num_steps": 200, "optimizer": {"lr": 1e-2}}, const)


@pytest.mark.slow
def test_config_file_outside_the_repo_runs_from_its_own_directory(tmp_path):
    cfg = tmp_path / "my_config.py"
    cfg.write_text(
        "from xvla_jax import config_defaults\n\n\ndef get_config(arg=None):\n"
        "    print('CONFIG-OK', config_defaults.base_config().batch_size, flush=True)\n    raise SystemExit(0)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-m", "xvla_jax.train", "--config", str(cfg), "--workdir", str(tmp_path)],
        check=False,
        cwd=str(tmp_path),
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "CONFIG-OK 8" in out.stdout, out.stderr[-2000:]


def test_sim_fetch_config_builds_the_delta_auto_experiment():
    c = sim_fetch.get_config("chunk=4,image=32")
    exp = experiment.from_config(c)
    mcfg = exp.model
    assert (mcfg.transformer.num_actions, mcfg.action_mode, mcfg.real_action_dim, mcfg.image_size) == (4, "auto", 4, 32)
    assert c.data.tokenizer_path == "" and exp.optimizer.schedule.use_cosine_decay
    assert mcfg.num_views == 1  # no data: the main camera only


@pytest.mark.slow
def test_cli_help_lists_the_configs_and_print_config_prints_keys():
    run = lambda *args: subprocess.run(
        [sys.executable, "-m", "xvla_jax.train", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    helped = run("--help")
    assert "demo.py" in helped.stdout and "pretrain.py" in helped.stdout and "--print_config" in helped.stdout
    assert "§" not in helped.stdout
    printed = run("--config", "configs/demo.py:fake", "--config.batch_size=4", "--print_config")
    assert printed.returncode == 0 and "batch_size: 4" in printed.stdout, printed.stderr[-2000:]
    missing = run("--config", "configs/demo.py:fake")
    assert missing.returncode == 2 and "--workdir is required" in missing.stderr
