"""Reliability end to end (slow): two CLI runs on one workdir, resume / eval / serve after each kind of damage,
SIGKILL at 10 random moments (async saves included) then a bit-identical resume, SIGTERM during restore and
compile, user errors of the CLI (one line, exit code 2), training on one's own dataset from the command line.

The CLI runs train the micro model on fake data: `--config tests/training_fixtures.py:steps=N,every=K`.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest
from checkpoint_damage import DAMAGE, damage
from data_fixtures import quat_actions, step, synthetic_dict, write_custom
from training_fixtures import train_config

from xvla_jax import checkpoint, serve, train
from xvla_jax import eval as _eval
from xvla_jax.training import step as _step

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CLI_CONFIG = os.path.join(HERE, "training_fixtures.py")  # its get_config: the micro model on fake data

pytestmark = pytest.mark.slow


def _cmd(workdir: str, *extra: str, steps: int = 8, every: int = 2) -> list[str]:
    return [
        sys.executable,
        "-m",
        "xvla_jax.train",
        "--config",
        f"{CLI_CONFIG}:steps={steps},every={every}",
        "--workdir",
        workdir,
        *extra,
    ]


def _env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    env.pop("XVLA_DEBUG", None)
    return env


def _run(cmd: list[str], *, timeout: float) -> subprocess.CompletedProcess:
    """A CLI run from the repo root to its end, stdout and stderr captured as text."""
    return subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout, check=False)


def _popen(cmd: list[str], *, stderr=subprocess.PIPE) -> subprocess.Popen:
    """A CLI run from the repo root in the background (stdout piped as text, to wait for a line)."""
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=stderr, text=True)


def _jsonl(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(ln) for ln in f]


def _params(workdir: str, at: int | None = None):
    p, meta = checkpoint.restore_params(workdir, at)
    return meta["step"], jax.tree.leaves(p)


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


# ----------------------------------------------------------------------------------------------- two runs
def test_second_cli_run_on_a_busy_workdir_exits_2_and_the_first_finishes_cleanly(tmp_path):
    wd = str(tmp_path / "wd")
    first = _popen(_cmd(wd, steps=300, every=50), stderr=subprocess.STDOUT)
    try:
        for line in first.stdout:
            if "train step compiled" in line:
                break
        t0 = time.time()
        second = _run(_cmd(wd, steps=300, every=50), timeout=120)
        assert second.returncode == 2, second.stderr[-2000:]
        err = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert "Traceback" not in second.stderr, second.stderr
        assert f"is in use by another training run: pid {first.pid} on host" in err[-1]
        assert time.time() - t0 < 60
        rest = first.stdout.read()
        assert first.wait(timeout=300) == 0, rest[-3000:]
    finally:
        if first.poll() is None:
            first.kill()
    steps = [row["step"] for row in _jsonl(os.path.join(wd, "metrics.jsonl"))]
    assert steps == sorted(steps) and len(steps) == len(set(steps)) and steps[-1] == 300
    assert checkpoint.latest_step(wd) == 300
    assert not [d for d in os.listdir(os.path.join(wd, "checkpoints")) if "tmp" in d]


# ----------------------------------------------------------------------------------------------- damage
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 4-step fake-data run with checkpoints at 2 and 4, and the same run continued to 6 steps."""
    base = str(tmp_path_factory.mktemp("trained") / "wd")
    train.main(train_config(num_steps=4, **{"eval.num_batches": 1}), base)
    full = str(tmp_path_factory.mktemp("full") / "wd")
    train.main(train_config(num_steps=6), full)
    return base, _params(full)


@pytest.mark.parametrize("kind", DAMAGE)
def test_damaged_latest_step_resume_eval_serve(trained, tmp_path, kind, capsys, caplog):
    base, (full_step, full_params) = trained
    wd = str(tmp_path / "wd")
    shutil.copytree(base, wd)
    damage(os.path.join(wd, "checkpoints", "4"), kind)
    # eval: the newest intact step, with a warning; the damaged step by name: one clear error
    res = _eval.evaluate_workdir(wd)
    assert res["step"] == 2 and np.isfinite(res["l1"]["mean"])
    assert "checkpoint step 4" in caplog.text and "falling back to step 2" in caplog.text
    with pytest.raises(checkpoint.CheckpointDamagedError, match=r"step 4 .*\(intact steps: \[2\]; pass --step 2\)"):
        _eval.evaluate_workdir(wd, 4)
    # serve: the same
    pol = serve.load_policy(wd, tokenizer=synthetic_dict()["tokenizer_path"])
    assert pol.meta["step"] == 2
    with pytest.raises(checkpoint.CheckpointDamagedError, match=r"intact steps: \[2\]"):
        serve.load_policy(wd, 4, tokenizer=synthetic_dict()["tokenizer_path"])
    # resume: from step 2, the damaged step moved aside (not deleted), and the same params as never damaged
    capsys.readouterr()
    out = train.main(train_config(num_steps=6), wd)
    said = capsys.readouterr().out
    assert out["step"] == 6 and "resuming from step 2 instead" in said and "cannot be restored" in said
    assert os.path.isdir(os.path.join(wd, checkpoint.DAMAGED_DIRNAME, "4"))
    got_step, params = _params(wd)
    assert got_step == full_step == 6 and _same(params, full_params)


# ----------------------------------------------------------------------------------------------- SIGKILL
def _wait_for_tmp_dir(ckpt_dir: str, proc: subprocess.Popen, since: float, timeout: float) -> bool:
    """Polls until Orbax's temporary directory of a save in progress appears (True), or the process ended.
    Only directories made after `since` count: an earlier kill may have left one behind."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if any("tmp" in d and os.path.getmtime(os.path.join(ckpt_dir, d)) >= since for d in os.listdir(ckpt_dir)):
                return True
        except OSError:  # not there yet, or renamed while we looked
            pass
        time.sleep(0.002)
    return False


def _wait_for_new_step(wd: str, before: int | None, proc: subprocess.Popen, timeout: float) -> None:
    """Polls until the workdir holds a checkpoint step newer than `before`, or the process ended."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if os.path.isdir(os.path.join(wd, "checkpoints")) and (checkpoint.latest_step(wd) or -1) > (before or -1):
            return
        time.sleep(0.05)


def test_sigkill_at_random_moments_then_exact_resume(tmp_path):
    """10 kills: during start-up, restore, steps and async saves (a save every step); params at the end are
    bit-identical to an uninterrupted run."""
    steps = 60
    ref = str(tmp_path / "ref")
    r = _run(_cmd(ref, steps=steps, every=1), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    wd = str(tmp_path / "wd")
    rng = random.Random(12)
    table = []
    for k in range(10):
        before = checkpoint.latest_step(wd) if os.path.isdir(wd) else None
        started = time.time()
        p = _popen(_cmd(wd, steps=steps, every=1), stderr=subprocess.STDOUT)
        if k % 3 == 0:  # start-up: imports, mesh, lock, restore
            time.sleep(rng.uniform(0.5, 6.0))
            moment = "start-up"
        elif k % 3 == 1:  # while an async save is being written (its temporary directory exists)
            moment = (
                "during a save" if _wait_for_tmp_dir(os.path.join(wd, "checkpoints"), p, started, 60) else "after exit"
            )
        else:  # in the loop, at a random moment after the compile and this run's first finished save
            for line in p.stdout:
                if "train step compiled" in line:
                    break
            threading.Thread(target=p.stdout.read, daemon=True).start()  # keep the pipe drained
            # a fixed delay after the compile is not enough: on a loaded machine the first save can take longer
            _wait_for_new_step(wd, before, p, 120)
            time.sleep(rng.uniform(0.5, 4.0))
            moment = "loop"
        p.send_signal(signal.SIGKILL)
        p.wait()
        after = checkpoint.latest_step(wd) if os.path.isdir(os.path.join(wd, "checkpoints")) else None
        tmp_left = [d for d in os.listdir(os.path.join(wd, "checkpoints")) if "tmp" in d] if after is not None else []
        table.append((k, moment, before, after, len(tmp_left)))
        assert after is None or before is None or after >= before
    print("\nkill | moment | latest before | latest after | tmp dirs left")
    for row in table:
        print(" | ".join(map(str, row)))
    r = _run(_cmd(wd, steps=steps, every=1), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _params(wd)[0] == _params(ref)[0] == steps
    assert _same(_params(wd)[1], _params(ref)[1])
    assert any(row[3] is not None and row[3] > 0 for row in table)  # some kills came after saves
    assert sum(row[1] == "during a save" for row in table) >= 2


# ----------------------------------------------------------------------------------------------- SIGTERM
@pytest.mark.parametrize("where", ["restore", "compile"])
def test_sigterm_during_restore_or_compile_exits_with_nothing_lost(trained, tmp_path, monkeypatch, capsys, where):
    wd = str(tmp_path / "wd")
    shutil.copytree(trained[0], wd)
    target = (checkpoint.Manager, "restore_newest") if where == "restore" else (_step, "compile_train_step")
    original = getattr(*target)

    def sigterm_then(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        return original(*a, **k)

    monkeypatch.setattr(*target, sigterm_then)
    out = train.main(train_config(num_steps=6), wd)
    assert out["interrupted"] and out["step"] == 4
    assert "nothing was lost (the newest checkpoint is still step 4)" in capsys.readouterr().out
    assert checkpoint.latest_step(wd) == 4 and sorted(os.listdir(os.path.join(wd, "checkpoints"))) == ["2", "4"]


def test_sigterm_during_cli_startup_exits_0_saying_nothing_was_lost(tmp_path):
    p = _popen(_cmd(str(tmp_path / "wd")))
    for line in p.stdout:
        if line.startswith("workdir:"):  # set-up done, compile next
            break
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0 and "Traceback" not in err, err[-3000:]
    assert "SIGTERM during start-up, before training began: exiting; nothing was lost (no checkpoint yet)" in out


# ----------------------------------------------------------------------------------------------- user errors
def test_cli_user_errors_one_line_exit_2(tmp_path):
    wd = str(tmp_path / "wd")
    r = _run(_cmd(wd, "--config.num_steps=-1", "--config.checkpoint.every=-5"), timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "config.num_steps=-1: expected >= 1" in lines[0], r.stderr
    assert "config.checkpoint.every=-5" in lines[0]
    r = _run(_cmd(wd, "--config.num_steps=-1", "--debug"), timeout=120)
    assert r.returncode != 0 and "Traceback" in r.stderr
    r = _run(_cmd(wd, "--config.optimizer.lr_typo=1"), timeout=120)
    assert r.returncode == 2 and "lr_typo" in r.stderr and "Traceback" not in r.stderr


def test_cli_nan_error_mode_message_is_last_line(tmp_path):
    nan = quat_actions(12)
    nan[4] = np.r_[np.nan, 0, 0.3, 0, 0, 0, 1, 0]
    d = write_custom("nan_error", [[step(a) for a in nan]] * 3)
    spec = {
        "name": "n",
        "tfds_name": "nan_error",
        "data_dir": d,
        "domain_id": 0,
        "standardize": "ee_quat",
        "eval_fraction": 0.0,
        "qdur": 0.3,
        "control_hz": 10.0,
        "on_bad_values": "error",
    }
    r = _run(
        _cmd(
            str(tmp_path / "wd"),
            "--config.fake_data=False",
            "--config.skips.scan_episodes=0",
            f"--config.data.domains_json={json.dumps([spec])}",
            f"--config.data.tokenizer_path={synthetic_dict()['tokenizer_path']}",
        ),
        timeout=300,
    )
    assert r.returncode == 2, r.stderr[-3000:]
    last = [ln for ln in r.stderr.splitlines() if ln.strip()][-1]
    assert "key 'action' has NaN/Inf (first at step 4, dim 0)" in last and "Traceback" not in r.stderr


# ----------------------------------------------------------------------------------------------- own dataset
def test_train_on_own_dataset_from_cli_with_skip_totals(tmp_path):
    """`--config.data.domains_json` on a dataset with NaN, empty, one-step and nearly static episodes: totals at
    start-up, a loud warning, counts in the checkpoint meta and the metrics; then eval of it."""
    nan = quat_actions(12)
    nan[4] = np.r_[np.nan, 0, 0.3, 0, 0, 0, 1, 0]
    eps = [
        quat_actions(12),
        nan,
        [],
        quat_actions(1),
        quat_actions(40, moving={5, 20, 30}),
        quat_actions(12, x0=3.0),
        quat_actions(40, moving={2}),
        quat_actions(12, x0=1.0),
        quat_actions(12, x0=2.0),
    ]
    d = write_custom("own", [[step(a) for a in e] for e in eps])
    spec = {
        "name": "mine",
        "tfds_name": "own",
        "data_dir": d,
        "domain_id": 1,
        "standardize": "ee_quat",
        "eval_fraction": 0.2,
        "qdur": 0.3,
        "control_hz": 10.0,
    }
    wd = str(tmp_path / "wd")
    r = _run(
        _cmd(
            wd,
            "--config.fake_data=False",
            f"--config.data.domains_json={json.dumps([spec])}",
            f"--config.data.tokenizer_path={synthetic_dict()['tokenizer_path']}",
            "--config.data.frames_per_episode=2",
            "--config.data.shuffle_window=8",
            "--config.skips.max_share=0.3",
            "--config.eval.num_batches=1",
            "--config.eval.frames_per_episode=3",
            steps=4,
        ),
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "data skips (start-up scan of the first 64 episodes): mine: 3 of 7 episodes skipped" in r.stdout
    assert "WARNING: dataset 'mine' loses 43% of its episodes" in r.stdout
    assert "data skips (read so far, step 4): mine " in r.stdout
    with checkpoint.Manager(wd, read_only=True) as m:
        meta = m.meta(4)
    assert meta["data_skips"]["scan"]["mine"]["skipped"] == {"bad_values": 1, "empty": 1, "one_step": 1}
    assert meta["data_skips"]["running"]["mine"]["episodes"] > 0
    rows = _jsonl(os.path.join(wd, "metrics.jsonl"))
    assert any("data/skips/mine/episode_share" in row for row in rows)
    res = _eval.evaluate_workdir(wd)  # the held-out episodes: fewer frames than one eval batch, still evaluated
    assert set(res["l1"]) == {"mine", "mean"} and np.isfinite(res["l1"]["mine"])
