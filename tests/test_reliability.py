"""Reliability on real files (fast part): workdir lock, damaged checkpoints, start-up checks, SIGTERM before the
loop, user errors, eval of a short held-out set. The end-to-end runs (two CLIs on one workdir, resume/eval after
each kind of damage, SIGKILL at random moments) are in `test_reliability_slow.py`."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from checkpoint_damage import DAMAGE, damage
from data_fixtures import make_cfg, quat_actions, step, synthetic_dict, write_custom
from policy_fixtures import save_checkpoint
from training_fixtures import make_setup, micro_config, train_config

from xvla_jax import checkpoint, serve, train, user_errors
from xvla_jax import eval as _eval
from xvla_jax.data import config as _data_config
from xvla_jax.data import pipeline, skips
from xvla_jax.serving import server as _server
from xvla_jax.training import config_values, data_setup, evaluation, experiment, workdir_lock
from xvla_jax.training import step as _step

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ----------------------------------------------------------------------------------------------- damaged steps
@pytest.fixture(scope="module")
def two_steps(tmp_path_factory):
    """A params + meta checkpoint at steps 1 and 2 (a small real param tree, no training)."""
    wd = str(tmp_path_factory.mktemp("two_steps"))
    rng = np.random.default_rng(0)
    params = {"w": rng.normal(size=(64, 256)).astype(np.float32), "b": {"x": np.arange(7, dtype=np.float32)}}
    for s in (1, 2):
        checkpoint.save_inference(wd, s, {k: (v * s if k == "w" else v) for k, v in params.items()}, {"model": {}})
    return wd, params


@pytest.mark.parametrize("kind", DAMAGE)
def test_damaged_latest_falls_back_or_names_intact_steps(two_steps, tmp_path, kind, caplog):
    src, params = two_steps
    wd = str(tmp_path / "wd")
    shutil.copytree(src, wd)
    damage(os.path.join(wd, "checkpoints", "2"), kind)
    p, meta = checkpoint.restore_params(wd)  # newest that restores: step 1, with a warning naming step 2
    assert meta["step"] == 1
    np.testing.assert_array_equal(p["w"], params["w"])
    assert "checkpoint step 2" in caplog.text and "falling back to step 1" in caplog.text
    with pytest.raises(checkpoint.CheckpointDamagedError) as e:
        checkpoint.restore_params(wd, 2)
    msg = str(e.value)
    assert f"step 2 in {wd}/checkpoints" in msg and "intact steps: [1]; pass --step 1" in msg
    assert "\n" not in msg and "TensorStore({" not in msg
    assert os.path.isdir(os.path.join(wd, "checkpoints", "2"))  # never deleted


def test_every_step_damaged_is_one_clear_error(two_steps, tmp_path):
    wd = str(tmp_path / "wd")
    shutil.copytree(two_steps[0], wd)
    damage(os.path.join(wd, "checkpoints", "2"), "no_meta")
    damage(os.path.join(wd, "checkpoints", "1"), "truncate")
    with pytest.raises(
        checkpoint.CheckpointDamagedError,
        match=r"no step restores: step 2: item 'meta' is missing; "
        r"step 1: reading params",
    ):
        checkpoint.restore_params(wd)


def test_params_that_decode_to_other_numbers_fail_their_checksum(two_steps, tmp_path, caplog):
    """Damage that raises no read error (here: step 2's params files replaced by other valid ones)."""
    src, params = two_steps
    wd, other = str(tmp_path / "wd"), str(tmp_path / "other")
    shutil.copytree(src, wd)
    checkpoint.save_inference(other, 2, {"w": params["w"] + 1e-3, "b": params["b"]}, {"model": {}})
    shutil.rmtree(os.path.join(wd, "checkpoints", "2", "params"))
    shutil.copytree(os.path.join(other, "checkpoints", "2", "params"), os.path.join(wd, "checkpoints", "2", "params"))
    _p, meta = checkpoint.restore_params(wd)
    assert meta["step"] == 1 and "params_checksums" not in meta
    assert "params ['w'] do not match the checksums saved with them" in caplog.text


def test_resume_skips_a_train_state_that_fails_its_checksum(tmp_path):
    def put(tree):
        return jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(
                x.shape, x.dtype, sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0])
            ),
            tree,
        )

    params = {"w": np.ones((8, 8), np.float32)}
    ts = {"step": np.int32(0), "mu": np.zeros((8, 8), np.float32)}
    wd, other = str(tmp_path / "wd"), str(tmp_path / "other")
    for s in (1, 2):
        with checkpoint.Manager(wd, keep=None, async_save=False) as m:
            m.save(s, params=params, train_state=dict(ts, step=np.int32(s)), meta={"model": {}})
    with checkpoint.Manager(other, keep=None, async_save=False) as m:
        m.save(2, params=params, train_state=dict(ts, step=np.int32(2), mu=ts["mu"] + 1), meta={"model": {}})
    shutil.rmtree(os.path.join(wd, "checkpoints", "2", "train_state"))
    shutil.copytree(
        os.path.join(other, "checkpoints", "2", "train_state"), os.path.join(wd, "checkpoints", "2", "train_state")
    )
    with checkpoint.Manager(wd, read_only=True) as m:
        got_step, _, got, meta, damaged = m.restore_newest(abstract_params=put(params), abstract_train_state=put(ts))
    assert got_step == 1 and int(got["step"]) == 1 and [e.step for e in damaged] == [2]
    assert "train_state ['mu'] do not match the checksums" in str(damaged[0])
    assert not any(k.endswith("_checksums") for k in meta)


# ----------------------------------------------------------------------------------------------- workdir lock
_HOLDER = """
import sys, time
from xvla_jax.training import workdir_lock
lock = workdir_lock.WorkdirLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(60)
"""


def _holder(wd: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, wd], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_run_on_a_locked_workdir_refuses_at_once(tmp_path):
    wd = str(tmp_path)
    holder = _holder(wd)
    try:
        t0 = time.time()
        with pytest.raises(workdir_lock.WorkdirLockedError) as e:
            train.main(train_config(), wd)
        assert time.time() - t0 < 5  # before any set-up
        msg = str(e.value)
        assert f"pid {holder.pid} on host" in msg and "is in use by another training run" in msg
        assert not os.path.exists(os.path.join(wd, "checkpoints"))
    finally:
        holder.kill()
        holder.wait()
    # the holder died without releasing: the kernel dropped its flock; the file still names it -> taken over
    lines = []
    lock = workdir_lock.WorkdirLock(wd, say=lines.append).acquire()
    assert len(lines) == 1 and "taking over a stale lock" in lines[0] and f"pid {holder.pid}" in lines[0]
    with open(os.path.join(wd, workdir_lock.LOCK_NAME)) as f:
        info = json.load(f)
    assert info["pid"] == os.getpid() and {"host", "started", "command"} <= set(info)
    with pytest.raises(workdir_lock.WorkdirLockedError):  # held: a second acquire (even this process) refuses
        workdir_lock.WorkdirLock(wd).acquire()
    lock.release()
    lines.clear()
    workdir_lock.WorkdirLock(wd, say=lines.append).acquire().release()  # clean release: no stale message
    assert lines == []


# ----------------------------------------------------------------------------------------------- start-up
def test_impossible_values_refused_at_startup(tmp_path):
    with pytest.raises(ValueError) as e:
        train.main(train_config(num_steps=-1, **{"checkpoint.every": -5, "eval.every": -1}), str(tmp_path))
    msg = str(e.value)
    assert "3 impossible config value(s)" in msg
    assert "config.num_steps=-1: expected >= 1" in msg and "config.checkpoint.every=-5: expected >= 0" in msg
    assert not os.path.exists(os.path.join(tmp_path, "checkpoints"))
    assert config_values.problems(train_config()) == []


def test_sigterm_during_data_setup_exits_cleanly(tmp_path, monkeypatch, capsys):
    def iterator_then_sigterm(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises here, long before this ends
        raise AssertionError("SIGTERM did not stop the start-up")

    monkeypatch.setattr(data_setup, "train_iterator", iterator_then_sigterm)
    out = train.main(train_config(), str(tmp_path))
    assert out["interrupted"] and out["step"] == 0
    assert "SIGTERM during start-up, before training began: exiting; nothing was lost (no checkpoint yet)" in (
        capsys.readouterr().out
    )
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler restored
    workdir_lock.WorkdirLock(str(tmp_path)).acquire().release()  # lock released


def test_user_error_is_one_line_exit_2(capsys, monkeypatch):
    def bad():
        raise KeyError("dataset 'x': no split 'test'")

    monkeypatch.delenv(user_errors.DEBUG_ENV, raising=False)
    with pytest.raises(SystemExit) as e:
        user_errors.run(bad, prog="xvla_jax.train")
    assert e.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["xvla_jax.train: error (--debug or XVLA_DEBUG=1 for the traceback): dataset 'x': no split 'test'"]
    with pytest.raises(KeyError):
        user_errors.run(bad, prog="p", debug=True)
    monkeypatch.setenv(user_errors.DEBUG_ENV, "1")
    with pytest.raises(KeyError):
        user_errors.run(bad, prog="p")
    with pytest.raises(ZeroDivisionError):  # a bug is not a user error: its traceback stays
        user_errors.run(lambda: 1 / 0, prog="p")


@pytest.fixture(scope="module")
def tiny_two_steps(tiny_ckpt, tmp_path_factory):
    """The tiny model's checkpoint (step 1) plus a second step 2."""
    wd = str(tmp_path_factory.mktemp("tiny_two") / "wd")
    shutil.copytree(tiny_ckpt[0], wd)
    save_checkpoint(wd, tiny_ckpt[1], step=2)
    return wd


def test_eval_cli_damaged_step_is_one_line(tiny_two_steps, tmp_path, capsys):
    wd = str(tmp_path / "wd")
    shutil.copytree(tiny_two_steps, wd)
    damage(os.path.join(wd, "checkpoints", "2"), "truncate")
    with pytest.raises(SystemExit) as e:
        _eval.main(["--workdir", wd, "--step", "2"])
    assert e.value.code == 2
    # (pytest may print unraisable-exception warnings of earlier tests on stderr too)
    (first,) = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("xvla_jax.eval: error")]
    assert (
        f"error (--debug or XVLA_DEBUG=1 for the traceback): checkpoint step 2 in {wd}/checkpoints cannot be "
        "restored" in first
    )
    assert first.endswith("(intact steps: [1]; pass --step 1)")


# ----------------------------------------------------------------------------------------------- serving
def test_serve_skips_a_damaged_latest_step(tiny_two_steps, tmp_path, caplog):
    wd = str(tmp_path / "wd")
    shutil.copytree(tiny_two_steps, wd)
    damage(os.path.join(wd, "checkpoints", "2"), "zero")
    pol = serve.load_policy(wd)
    assert pol.meta["step"] == 1 and "checkpoint step 2" in caplog.text
    with pytest.raises(SystemExit) as e:
        serve.main(["--checkpoint", wd, "--step", "2", "--warmup-steps", "--log-level", "warning"])
    assert e.value.code == 2


# ----------------------------------------------------------------------------------------------- eval
def test_eval_uses_a_short_remainder_and_refuses_nothing(tmp_path):
    """Held-out frames fewer than the eval batch: padded + masked (every real sample counted once)."""
    cfg = make_cfg(synthetic_dict())
    cfg = cfg.replace(domains=[cfg.domains[0]])  # one domain: 2 held-out episodes x 2 frames = 4 samples
    setup = make_setup(micro_config(num_views=cfg.num_views, image_size=cfg.image_size, text_len=cfg.text_len))
    seen = []

    def fake_eval_fn(params, b, rng):
        seen.append(int(b.actions.shape[0]))
        return {"l1": jnp.abs(b.actions).mean(axis=(1, 2)), "domain_id": b.observation.domain_id}

    def batches():
        return pipeline.make_eval_iterator(cfg, batch_size=8, frames_per_episode=2, drop_remainder=False)

    host = [np.asarray(b.actions) for b in batches()]
    assert [len(a) for a in host] == [4]
    res = evaluation.evaluate(setup, fake_eval_fn, None, batches(), {cfg.domains[0].domain_id: "d"}, 0, batch_size=8)
    assert seen == [8]  # padded to the compiled size
    assert res["d"] == pytest.approx(float(np.abs(host[0]).mean(axis=(1, 2)).mean()), rel=1e-6)
    with pytest.raises(ValueError, match="nothing to evaluate: no held-out samples"):
        evaluation.evaluate(setup, fake_eval_fn, None, [], {}, 0, batch_size=8)


# ----------------------------------------------------------------------------------------------- skip counts
@pytest.fixture(scope="module")
def skip_dataset():
    """Real array_record episodes: 2 good, NaN, empty, one-step, and 2 nearly static (moving at 3 of 40 steps)."""
    nan = quat_actions(12)
    nan[4] = np.r_[np.nan, 0, 0.3, 0, 0, 0, 1, 0]
    eps = [
        quat_actions(12),
        [step(a) for a in nan],
        [],
        quat_actions(1),
        quat_actions(40, moving={5, 20, 30}),
        quat_actions(12, x0=3.0),
        quat_actions(40, moving={2, 12, 33}),
    ]
    eps = [e if not e or isinstance(e[0], dict) else [step(a) for a in e] for e in eps]
    return write_custom("skips", eps)


def _skip_spec(data_dir, **kw):
    d = {
        "name": "skips",
        "tfds_name": "skips",
        "data_dir": data_dir,
        "domain_id": 0,
        "standardize": "ee_quat",
        "eval_fraction": 0.0,
        "qdur": 0.3,
        "control_hz": 10.0,
    }
    return _data_config.DomainSpec.from_dict(dict(d, **kw))


def test_skip_counts_per_dataset_and_reason(skip_dataset):
    cfg = _data_config.DataConfig(
        domains=(_skip_spec(skip_dataset),),
        image_size=16,
        shuffle_window=8,
        frames_per_episode=4,
        tokenizer_path=synthetic_dict()["tokenizer_path"],
        read_threads=0,
    )  # reads inline: no reader thread still counting later
    rep = skips.scan(cfg, -1)["skips"]
    assert rep["episodes"] == 7 and rep["skipped"] == {"bad_values": 1, "empty": 1, "one_step": 1}
    assert rep["frames"] == 11 + 39 + 11 + 39  # candidates of the 4 read episodes (T - min_future_steps)
    assert rep["static"] >= 2 * (39 - 3 * 3)  # each nearly-static episode moves within ~3 qdur windows only
    assert rep["episode_share"] == pytest.approx(3 / 7)
    assert len(skips.scan(cfg, 2)) == 1 and skips.scan(cfg, 2)["skips"]["episodes"] == 2  # first N only
    lines = skips.lines({"skips": rep}, "test")
    assert lines[0].startswith("data skips (test): skips: 3 of 7 episodes skipped (bad_values 1, empty 1, one_step 1)")
    assert skips.line({"skips": rep}, "now").startswith("data skips (now): skips 3/7 episodes skipped, ")
    loud = skips.warnings({"skips": rep}, 0.4)
    assert len(loud) == 2 and "loses 43% of its episodes" in loud[0] and "of its candidate frames" in loud[1]
    assert skips.warnings({"skips": rep}, 0.9) == []
    watch = skips.Watch(0.4)
    assert len(watch.new_warnings({"skips": rep})) == 2 and watch.new_warnings({"skips": rep}) == []
    # the training pipeline counts what it reads (same reasons), and eval reads are not counted
    skips.COUNTS.reset()
    it = iter(pipeline.train_samples(cfg))
    for _ in range(30):
        next(it)
    run = skips.COUNTS.report()["skips"]
    assert set(run["skipped"]) == {"bad_values", "empty", "one_step"} and run["static"] > 0
    n = skips.COUNTS.report()["skips"]["episodes"]
    list(
        pipeline.make_eval_iterator(
            cfg.replace(domains=[_skip_spec(skip_dataset, eval_fraction=0.5)]), batch_size=2, drop_remainder=False
        )
    )
    assert skips.COUNTS.report()["skips"]["episodes"] == n
    sc = skips.scalars({"skips": rep})
    assert sc["skips/skipped_empty"] == 1 and sc["skips/episode_share"] == pytest.approx(3 / 7)


# ----------------------------------------------------------------------------------------------- own dataset
def test_own_dataset_from_the_command_line(skip_dataset, tmp_path):
    tok = synthetic_dict()["tokenizer_path"]
    spec = {"name": "mine", "tfds_name": "skips", "data_dir": skip_dataset, "domain_id": 1, "standardize": "ee_quat"}
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"domains": [spec], "tokenizer_path": tok}))
    for value in (json.dumps([spec]), str(path)):
        c = train_config(
            fake_data=False, **{"data.domains_json": value, "data.tokenizer_path": tok, "synthetic.dir": "synthetic"}
        )
        exp = experiment.from_config(c)
        dcfg = data_setup.resolve(exp.data, exp.model, exp.seed, str(tmp_path))
        assert [(d.name, d.domain_id, d.standardize) for d in dcfg.domains] == [("mine", 1, "ee_quat")]
        assert dcfg.tokenizer_path == tok and not os.path.exists(tmp_path / "synthetic")  # no synthetic set
    for bad, msg in (
        ("[1]", "must be a JSON object"),
        ("{", "not valid JSON"),
        ("nofile.json", "neither inline"),
        ("[]", "non-empty list"),
    ):
        with pytest.raises((ValueError, FileNotFoundError), match=msg):
            data_setup.domains_from_json(bad)


# ----------------------------------------------------------------------------------------------- server
def test_client_disconnecting_mid_body_is_one_info_line(tiny_policy, caplog):
    app = _server.create_app(tiny_policy, warmup_steps=())
    with _server.BackgroundServer(app) as s, caplog.at_level(logging.INFO, logger=_server.log.name):
        with socket.create_connection((s.host, s.port)) as c:
            c.sendall(
                b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n"
                b'\r\n{"proprio": '
            )
        deadline = time.time() + 10
        while "disconnected" not in caplog.text and time.time() < deadline:
            time.sleep(0.05)
    recs = [r for r in caplog.records if r.name == _server.log.name]
    assert any(r.levelno == logging.INFO and "disconnected" in r.getMessage() for r in recs), caplog.text
    assert not any(r.levelno >= logging.ERROR or r.exc_info for r in recs)


def test_nothing_to_evaluate_fails_at_startup(tmp_path, monkeypatch):
    monkeypatch.setattr(_step, "compile_train_step", lambda *a, **k: pytest.fail("got to the compile"))

    d = write_custom("bad_heldout", [[step(a) for a in quat_actions(12)]] * 3 + [[]])  # held out: the empty episode
    spec = {
        "name": "h",
        "tfds_name": "bad_heldout",
        "data_dir": d,
        "domain_id": 0,
        "standardize": "ee_quat",
        "eval_fraction": 0.25,
        "qdur": 0.3,
        "control_hz": 10.0,
    }
    c = train_config(
        fake_data=False,
        **{
            "data.domains_json": json.dumps([spec]),
            "eval.num_batches": 1,
            "data.tokenizer_path": synthetic_dict()["tokenizer_path"],
            "skips.scan_episodes": 0,
        },
    )
    with pytest.raises(ValueError, match="eval: no held-out samples"):
        train.main(c, str(tmp_path))
    assert checkpoint.latest_step(str(tmp_path)) is None
