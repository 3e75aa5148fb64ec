"""The Fetch harness on a real mujoco env: observations, experts, RLDS demos readable by plain tfds, closed-loop eval."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # read when mujoco is first imported (headless rendering)
pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")

from configs import sim_fetch
from xvla_jax.data import config as _data_config
from xvla_jax.data import images as _images
from xvla_jax.data import rlds as _rlds
from xvla_jax.sim import demos as _demos
from xvla_jax.sim import eval as _eval
from xvla_jax.sim import experts as _experts
from xvla_jax.sim import fetch as _fetch
from xvla_jax.training import experiment

SIZE = 16


def test_env_observation_layout_and_action_checks():
    with _fetch.FetchEnv("push", image_size=SIZE) as env:
        obs = env.reset(seed=3)
        assert obs["image"].shape == (SIZE, SIZE, 3) and obs["image"].dtype == np.uint8
        assert obs["state"].shape == (_fetch.STATE_DIM,) and obs["instruction"] == _fetch.TASKS["push"].instruction
        s = obs["state"]
        np.testing.assert_allclose(env.goal_marker(), s[_fetch.STATE_FIELDS["goal"]], atol=1e-5)  # goal is visible
        np.testing.assert_allclose(s[_fetch.STATE_FIELDS["rel"]], s[4:7] - s[0:3], atol=1e-5)
        obs2, ok = env.step([1.0, 0.0, 0.0, 0.0])
        assert obs2["state"][0] > s[0] and not ok and env.steps == 1  # +x command moves the hand along +x
        with pytest.raises(ValueError, match="expected shape \\[4\\]"):
            env.step([0.0, 0.0])
    with pytest.raises(ValueError, match="unknown Fetch task"):
        _fetch.task("stack")


def test_reach_expert_succeeds_and_eval_counts_it(tmp_path):
    def expert_fn(observations):  # the scripted expert as an `ActFn`: one 4-step chunk per observation
        ex = _experts.expert("reach")
        return [np.stack([ex.act(o["state"])] * 4) for o in observations]

    res = _eval.run_episodes(
        expert_fn, ["reach"], 2, exec_steps=2, image_size=SIZE, gif_dir=str(tmp_path), gifs=1, progress=False
    )
    assert res["success"] == {"reach": 1.0} and res["mean"] == 1.0
    assert [f for f in os.listdir(tmp_path) if f.endswith(".gif")] == ["reach_seed10000_success.gif"]
    idle = _eval.run_episodes(
        lambda obs: [np.zeros((5, 4))] * len(obs), ["push"], 1, exec_steps=5, image_size=SIZE, progress=False
    )
    assert idle["success"] == {"push": 0.0} and idle["details"]["push"]["steps"] == [50]  # runs to the time limit


def test_demos_are_plain_rlds_and_train_with_the_delta_spec(tmp_path):
    import tensorflow_datasets as tfds

    out = _demos.write_demos(str(tmp_path), ["reach"], episodes=1, val_episodes=1, size=SIZE, hold=1)
    assert out["report"]["train"]["reach"]["kept"] == 1
    src = tfds.builder_from_directory(str(tmp_path / "fetch" / "1.0.0")).as_data_source("train")
    ep = src[0]
    assert ep["episode_metadata"]["seed"] == 0 and ep["steps"][0]["observation"]["image"].shape == (SIZE, SIZE, 3)
    with open(tmp_path / "data_config.json") as f:
        spec = _data_config.DomainSpec.from_dict(json.load(f)["domains"][0])
    assert spec.action_kind == "delta" and spec.proprio_dims == (0, 1, 2, 3)
    read = _rlds.DomainReader(spec).read(0)
    np.testing.assert_allclose(read.traj[:, :4], np.stack([s["action"] for s in ep["steps"]]), atol=1e-6)
    np.testing.assert_allclose(read.proprio[:, :4], np.stack([s["observation"]["state"][:4] for s in ep["steps"]]))
    assert read.text == _fetch.TASKS["reach"].instruction


def test_a_second_camera_renders_its_own_view_and_demos_record_it_as_an_aux_view(tmp_path):
    import tensorflow_datasets as tfds

    views = ("image", "image_side")
    with _fetch.FetchEnv("push", image_size=SIZE, views=views) as env:
        obs = env.reset(seed=3)
        assert obs["image_side"].shape == obs["image"].shape and obs["image_side"].dtype == np.uint8
        assert np.abs(obs["image_side"].astype(int) - obs["image"]).mean() > 10  # another camera, not a copy
    with _fetch.FetchEnv("push", image_size=SIZE) as env:
        np.testing.assert_array_equal(env.reset(seed=3)["image"], obs["image"])  # the main view is unchanged
        assert "image_side" not in env.reset(seed=3)
        with pytest.raises(ValueError, match="not rendered by this env"):
            env.render("image_side")
    for bad, match in ((("image_side",), "'image' first"), (("image", "wrist"), "unknown Fetch views")):
        with pytest.raises(ValueError, match=match):
            _fetch.parse_views(bad)

    _demos.write_demos(str(tmp_path), ["reach"], episodes=1, val_episodes=1, size=SIZE, hold=1, views=views)
    ep = tfds.builder_from_directory(str(tmp_path / "fetch" / "1.0.0")).as_data_source("train")[0]
    with open(tmp_path / "data_config.json") as f:
        spec = _data_config.DomainSpec.from_dict(json.load(f)["domains"][0])
    assert spec.cameras == views
    read = _rlds.DomainReader(spec).read(0)
    assert set(read.images) == set(views)
    for v in views:  # each camera's frames, stored as rendered
        np.testing.assert_array_equal(np.asarray(_images.decode(read.images[v][0])), ep["steps"][0]["observation"][v])

    seen = []

    def two_view_fn(observations):  # an ActFn that names its cameras gets them rendered
        seen.append(sorted(k for k in observations[0] if k.startswith("image")))
        return [np.zeros((4, 4))] * len(observations)

    two_view_fn.views = views
    _eval.run_episodes(two_view_fn, ["reach"], 1, exec_steps=4, image_size=SIZE, progress=False)
    assert seen and all(s == list(views) for s in seen)

    # configs/sim_fetch.py gives the model one view per recorded camera
    exp = experiment.from_config(sim_fetch.get_config(f"data={tmp_path},image=32"))
    cfg = _data_config.DataConfig.from_dict(exp.data.resolve_fields(exp.model, 0))
    assert exp.model.num_views == cfg.num_views == 2 and cfg.domains[0].cameras == views


def _cnn_bc():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "cnn_bc.py")
    spec = importlib.util.spec_from_file_location("cnn_bc", path)
    cnn_bc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cnn_bc)
    return cnn_bc


def test_cnn_tower_computes_what_its_flax_conv_and_group_norm_compute():
    # The baseline runs the X-VLA stem's kernels on nnx.Conv / nnx.GroupNorm parameters: the same numbers.
    import jax
    from flax import nnx

    tower = _cnn_bc().ConvTower((8, 16), nnx.Rngs(0))
    x = np.random.default_rng(0).normal(size=(2, 17, 17, 3)).astype(np.float32)  # odd size: SAME padding's end
    ref = x
    for conv, norm in zip(tower.convs, tower.norms):
        ref = jax.nn.relu(norm(conv(ref)))
    np.testing.assert_allclose(np.asarray(tower(x)), np.asarray(tower.keypoints(ref)), atol=1e-5)


@pytest.mark.slow  # ~40 s: two short trainings and four evals
def test_cnn_baseline_keeps_its_weights_and_eval_only_scores_them_again(tmp_path):
    cnn_bc = _cnn_bc()
    data, wd = str(tmp_path / "demos"), str(tmp_path / "cnn")
    _demos.write_demos(data, ["reach"], episodes=2, val_episodes=1, size=SIZE, hold=1)
    common = ["--data", data, "--workdir", wd, "--image-size", str(SIZE), "--size", str(SIZE), "--tasks", "reach"]
    common += ["--episodes", "2", "--gifs", "0", "--batch-size", "8"]
    with pytest.raises(FileNotFoundError, match="cnn_params.npz"):
        cnn_bc.main(common + ["--eval-only"])
    trained = cnn_bc.main(common + ["--minutes", "0.05"])
    assert trained["train_steps"] > 0 and os.path.exists(os.path.join(wd, "cnn_params.npz"))
    again = cnn_bc.main(common + ["--eval-only"])  # same weights, same seeds: the same episodes
    assert again["details"] == trained["details"] and again["train_steps"] == trained["train_steps"]
    ensemble = cnn_bc.main(common + ["--eval-only", "--executor", "ensemble", "--exec", "1"])
    assert set(ensemble["success"]) == {"reach"}
    two = str(tmp_path / "demos2")  # every camera: a tower per view, both rendered at eval
    _demos.write_demos(two, ["reach"], episodes=2, val_episodes=1, size=SIZE, hold=1, views=("image", "image_side"))
    wd2 = str(tmp_path / "cnn2")
    args2 = [{data: two, wd: wd2}.get(a, a) for a in common] + ["--views", "all", "--minutes", "0.05"]
    both = cnn_bc.main(args2)
    assert both["train_steps"] > 0 and set(both["success"]) == {"reach"}
    cfg2 = cnn_bc.data_config(two, wd2, image_size=SIZE, chunk=8, all_views=True)
    assert cfg2.num_views == 2 and len(cnn_bc.build(cfg2).towers) == 2
    assert cnn_bc.data_config(two, wd2, image_size=SIZE, chunk=8).num_views == 1  # the plain baseline: main only
    with pytest.raises(SystemExit):
        cnn_bc.main(common + ["--eval-only", "--executor", "smooth"])


def _sim_pair_module():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "sim_pair.py")
    spec = importlib.util.spec_from_file_location("sim_pair", path)
    sim_pair = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sim_pair)
    return sim_pair


def test_sim_pair_one_at_a_time_trains_each_alone_in_order_with_its_own_probe(tmp_path, monkeypatch):
    sim_pair = _sim_pair_module()
    assert sim_pair.machine_gflops(seconds=0.05, n=64) > 0  # the real probe measures a rate
    calls, probes = [], iter([50.0, 80.0, 99.0])
    monkeypatch.setattr(sim_pair, "_run_all", lambda cmds, out, stage, env: calls.append(sorted(cmds)))
    monkeypatch.setattr(sim_pair, "machine_gflops", lambda: next(probes))
    train = {"xvla": ["x"], "cnn": ["c"]}
    assert sim_pair.train_policies(train, str(tmp_path), {}, ["cnn", "xvla"]) == {"cnn": 50.0, "xvla": 80.0}
    assert calls == [["cnn"], ["xvla"]]  # each alone, in the order asked
    calls.clear()
    assert sim_pair.train_policies(train, str(tmp_path), {}, None) == {"xvla": 99.0, "cnn": 99.0}
    assert calls == [["cnn", "xvla"]]  # both at once, one probe for both


@pytest.mark.slow  # ~60 s: two short trainings in subprocesses, then two evals
def test_sim_pair_trains_and_scores_both_policies_side_by_side(tmp_path):
    sim_pair = _sim_pair_module()
    data = str(tmp_path / "demos")
    _demos.write_demos(data, ["reach"], episodes=2, val_episodes=1, size=SIZE, hold=1, views=("image", "image_side"))
    res = sim_pair.main(
        ["--data", data, "--out", str(tmp_path / "pair"), "--minutes", "0.4", "--episodes", "1", "--size", str(SIZE)]
        + ["--tasks", "reach", "--xvla-args", f"image={SIZE},grid=2,batch=8"]
        + ["--cnn-args", f"--views all --image-size {SIZE} --batch-size 8"]
    )
    for name in ("xvla", "cnn"):
        assert set(res[name]["success"]) == {"reach"} and res[name]["train_steps"] > 0
    assert res["gap"] == pytest.approx(res["xvla"]["mean"] - res["cnn"]["mean"], abs=1e-4)
    assert res["xvla"]["views"] == ["image", "image_side"]  # X-VLA was scored on both cameras
