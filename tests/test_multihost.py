"""Multi-host training on one machine: several processes × fake CPU devices, gloo collectives, loopback.

Every run is the real CLI (`python -m xvla_jax.train`), the 2-process ones through `launch/local.sh`. The data
stream is split into 2 shards (`data.num_shards=2`), so 1 × 8 devices and 2 × 4 devices see the same global
batches; the checkpoint holds every shard's iterator state, so either topology resumes the other's run.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from flax import traverse_util

from xvla_jax import checkpoint
from xvla_jax.data import synthetic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 6
pytestmark = pytest.mark.slow


def _args(workdir, synth, steps):
    return [
        sys.executable,
        "-m",
        "xvla_jax.train",
        "--config",
        "configs/demo.py",
        "--workdir",
        str(workdir),
        f"--config.num_steps={steps}",
        "--config.batch_size=8",
        f"--config.synthetic.dir={synth}",
        "--config.data.num_shards=2",
        "--config.checkpoint.every=2",
        "--config.checkpoint.keep=0",
        "--config.eval.num_batches=0",
        "--config.log_every=1",
        "--config.progress_bar=False",
        "--config.tensorboard=False",
        "--config.optimizer.use_cosine_decay=False",
        # Adam's eps 1e-8 turns ~1e-9 reduction-order noise of near-zero gradients into lr-sized steps.
        "--config.optimizer.eps=1e-6",
        "--config.data.prefetch=0",
    ]


def _start(workdir, synth, nproc, steps=STEPS):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=8")
    cmd = _args(workdir, synth, steps)
    if nproc > 1:
        cmd = ["bash", os.path.join(ROOT, "launch", "local.sh"), str(nproc), str(8 // nproc), "--", *cmd]
    return subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )


def _run(workdir, synth, nproc, steps=STEPS):
    p = _start(workdir, synth, nproc, steps)
    out, _ = p.communicate(timeout=420)
    assert p.returncode == 0, out[-4000:]
    return out


def _losses(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return {r["step"]: r["train/loss"] for r in rows if "train/loss" in r}


def _params(workdir, step=STEPS):
    params, meta = checkpoint.restore_params(str(workdir), step)
    assert meta["step"] == step
    return {k: np.asarray(v) for k, v in traverse_util.flatten_dict(params, sep=".").items()}


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=2e-5, atol=2e-6, err_msg=k)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    synthetic.write_synthetic(str(d), episodes_per_domain=12, image_size=32)
    return str(d)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, synth):
    """1 process × 8 devices, uninterrupted."""
    wd = tmp_path_factory.mktemp("one_proc")
    _run(wd, synth, 1)
    return wd, _losses(wd), _params(wd)


def test_two_processes_match_one_process(tmp_path, synth, reference):
    _, losses, params = reference
    out = _run(tmp_path, synth, 2)
    # Process 0 alone says its start-up line, matched anywhere on a "[p0] " line (it once went missing under load
    # with the cause unseen: the assertion message was truncated, so a failure now prints every process line).
    lines = out.splitlines()
    said = any(line.startswith("[p0] ") and "process 0/2 (explicit)" in line for line in lines)
    process_lines = "\n".join(x for x in lines if "process" in x)[-4000:]
    assert said and any(line.startswith("[p1] ") for line in lines), process_lines
    two = _losses(tmp_path)
    assert sorted(two) == list(range(1, STEPS + 1))
    np.testing.assert_allclose([two[s] for s in sorted(two)], [losses[s] for s in sorted(losses)], rtol=1e-5)
    _assert_same(_params(tmp_path), params)
    # Process 0 alone writes side files; the checkpoint holds both shards' iterator states.
    with open(tmp_path / "checkpoints" / str(STEPS) / "data" / "metadata") as f:
        data = json.load(f)
    assert data["kind"] == "sharded" and sorted(data["shards"]) == ["0", "1"]


def test_killed_two_process_run_resumes_exactly_on_two_and_on_one_process(tmp_path, synth, reference):
    _, _, params = reference
    wd = tmp_path / "run"
    p = _start(wd, synth, 2)
    ckpt2 = wd / "checkpoints" / "2"
    deadline = time.time() + 400
    while not ckpt2.is_dir() and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)  # a crash of both processes (and the launcher)
    p.communicate(timeout=60)
    crashed_at = checkpoint.latest_step(str(wd))
    assert crashed_at is not None and crashed_at >= 2
    copy = tmp_path / "copy"
    shutil.copytree(wd, copy)
    _run(wd, synth, 2)  # same command again: resumes
    _assert_same(_params(wd), params)
    _run(copy, synth, 1)  # the 2-process checkpoint, resumed by one process
    _assert_same(_params(copy), params)


def test_one_process_checkpoint_resumes_on_two_processes(tmp_path, synth, reference):
    wd, _, params = reference
    copy = tmp_path / "copy"
    shutil.copytree(wd, copy)
    for step in (4, 6):
        shutil.rmtree(copy / "checkpoints" / str(step))
    os.remove(copy / "metrics.jsonl")
    out = _run(copy, synth, 2)
    assert "resumed from" in out
    assert sorted(_losses(copy)) == [3, 4, 5, 6]
    _assert_same(_params(copy), params)
