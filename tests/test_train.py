"""`train.main` end to end: exact resume (data stream included), NaN guard, SIGTERM save, CLI checks."""

import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest
from training_fixtures import micro_config, persistent_compile_cache, train_config

from xvla_jax import checkpoint, train
from xvla_jax.data import synthetic
from xvla_jax.training import data_setup, fake_data, metrics

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module", autouse=True)
def _compile_cache(tmp_path_factory):
    # identical train steps across main() calls are compiled once (persistent cache, this module only)
    with persistent_compile_cache(tmp_path_factory.mktemp("jax_cache")):
        yield


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("synth"))
    synthetic.write_synthetic(
        d, episodes_per_domain=4, eval_episodes=2, image_size=16, domains=["synth_quat", "synth_bimanual"]
    )
    return d


def _data_config(synth, steps):
    c = train_config(
        **{
            "num_steps": steps,
            "fake_data": False,
            "synthetic.dir": synth,
            "data.frames_per_episode": 4,
            "data.shuffle_window": 16,
            "data.prefetch": 0,
            "model": micro_config(num_views=2).to_dict(),
            "eval.num_batches": 1,
            "eval.batch_size": 8,
            "eval.every": 0,
            "eval.frames_per_episode": 2,
        }
    )
    return c


@pytest.mark.slow  # ~25 s: three runs on a real data stream
def test_resume_on_real_data_is_bit_identical_and_meta_records_domains_and_tokenizer(synth, tmp_path):
    N = 2
    full = train.main(_data_config(synth, 4 * N), str(tmp_path / "full"))
    part = str(tmp_path / "part")
    train.main(_data_config(synth, 2 * N), part)
    assert checkpoint.latest_step(part) == 2 * N
    resumed = train.main(_data_config(synth, 4 * N), part)
    assert full["step"] == resumed["step"] == 4 * N
    a, ma = checkpoint.restore_params(str(tmp_path / "full"))
    b, mb = checkpoint.restore_params(part)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)  # bit for bit on CPU
    assert full["train"]["loss"] == resumed["train"]["loss"]
    # meta contract: domains with ids, tokenizer copied into the workdir
    assert set(ma["domains"]) == {"synth_quat", "synth_bimanual"}
    assert ma["domains"]["synth_bimanual"]["domain_id"] == 2 and ma["source"] == "train"
    assert ma["tokenizer"] == "assets/tokenizer"
    assert os.path.isfile(os.path.join(part, "assets", "tokenizer", "tokenizer.json"))
    assert set(full["eval"]) == {"synth_quat", "synth_bimanual", "mean"}


class _PoisonedIterator(fake_data.FakeIterator):
    """Fake batches whose actions turn NaN from batch `bad` on (or that SIGTERM the process at `kill`)."""

    bad = None
    kill = None

    def __next__(self):
        i = self.next_index
        b = super().__next__()
        if self.kill is not None and i == self.kill:
            os.kill(os.getpid(), signal.SIGTERM)
        if self.bad is not None and i >= self.bad:
            b = b.replace(actions=np.full_like(b.actions, np.nan))
        return b


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    it = _PoisonedIterator(micro_config(), 8)
    it.bad = 2  # batch index 2 = step 3
    monkeypatch.setattr(data_setup, "train_iterator", lambda *a, **k: it)
    with pytest.raises(metrics.NonFiniteError, match="at step 3"):
        train.main(train_config(num_steps=6), str(tmp_path))
    assert checkpoint.latest_step(str(tmp_path)) == 2
    p, _ = checkpoint.restore_params(str(tmp_path))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(p))


def test_sigterm_saves_and_exits(tmp_path, monkeypatch):
    it = _PoisonedIterator(micro_config(), 8)
    it.kill = 2  # SIGTERM while fetching the batch of step 3
    monkeypatch.setattr(data_setup, "train_iterator", lambda *a, **k: it)
    out = train.main(train_config(num_steps=50, **{"checkpoint.every": 100}), str(tmp_path))
    assert out["step"] == 3 and checkpoint.latest_step(str(tmp_path)) == 3


def _cli(*args):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "xvla_jax.train", *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )


def test_cli_rejects_unknown_config_key(tmp_path):
    r = _cli("--config", "configs/demo.py", "--workdir", str(tmp_path), "--config.optimizer.lr_typo=1")
    assert r.returncode != 0
    assert "lr_typo" in r.stderr
    assert not os.path.exists(os.path.join(tmp_path, "checkpoints"))


def test_bad_action_mode_or_indivisible_batch_is_refused_at_startup(tmp_path):
    c = train_config(**{"model.action_mode": "bogus"})
    with pytest.raises(ValueError, match="action_mode='bogus'"):
        train.main(c, str(tmp_path))
    c = train_config(batch_size=6, mesh_devices=0)
    with pytest.raises(ValueError, match="batch_size=6 is not divisible"):
        train.main(c, str(tmp_path))
