"""Bad input: every error names dataset / episode / key and expected vs got; bad data is skipped and counted."""

import os
import shutil

import numpy as np
import pytest
from data_fixtures import make_cfg, quat_actions, step, synthetic_dict, write_custom

from xvla_jax.data import config, pipeline, rlds, stats


@pytest.fixture
def synth_cfg():
    return make_cfg(synthetic_dict())


@pytest.fixture(scope="module")
def bad_data_dir():
    eps = [
        [step(a) for a in quat_actions(12)],  # 0: good
        [step(a) for a in quat_actions(12)][:5]
        + [step(np.r_[np.nan, 0, 0.3, 0, 0, 0, 1, 0])]
        + [step(a) for a in quat_actions(6)],  # 1: NaN at step 5
        [],  # 2: empty
        [step(quat_actions(1)[0])],  # 3: one step
        [step(a) for a in quat_actions(12, x0=5.0)],  # 4: good
    ]
    return write_custom("bad", eps)


def _spec(data_dir, **kw):
    d = dict(
        name="bad",
        tfds_name="bad",
        data_dir=data_dir,
        domain_id=0,
        standardize="ee_quat",
        eval_fraction=0.0,
        qdur=0.5,
        control_hz=10.0,
    )
    d.update(kw)
    return config.DomainSpec.from_dict(d)


def _with_domain(cfg, **changes):
    d = dict(cfg.domains[0].to_dict(), **changes)
    return cfg.replace(domains=[d])


def test_missing_keys_splits_and_versions_are_named(synth_cfg):
    with pytest.raises(
        KeyError,
        match=r"dataset 'synth_quat'.*camera key 'observation/front' not found; observation "
        r"keys are \['image', 'state'\]",
    ):
        pipeline.make_train_iterator(_with_domain(synth_cfg, main_camera="front"), batch_size=2)
    with pytest.raises(KeyError, match=r"action key 'actions' not found"):
        rlds.DomainReader(_with_domain(synth_cfg, action_key="actions").domains[0])
    with pytest.raises(KeyError, match=r"proprio key 'observation/joint' not found"):
        rlds.DomainReader(_with_domain(synth_cfg, proprio_key="joint").domains[0])
    with pytest.raises(KeyError, match="language key 'task'"):
        rlds.DomainReader(_with_domain(synth_cfg, language_key="task").domains[0])
    with pytest.raises(KeyError, match=r"no split 'test'"):
        rlds.DomainReader(synth_cfg.domains[0], "test")
    with pytest.raises(FileNotFoundError, match=r"no version directory .*9.9.9"):
        rlds.DomainReader(_with_domain(synth_cfg, version="9.9.9").domains[0])


def test_wrong_shapes_and_dtypes_are_named_with_the_expected_ones(synth_cfg, bad_data_dir):
    with pytest.raises(
        ValueError,
        match=r"dataset 'synth_quat'.*action key 'action' has shape \(8,\) dtype float32, "
        r"expected \(7,\) float for standardize='ee_euler'",
    ):
        rlds.DomainReader(_with_domain(synth_cfg, standardize="ee_euler").domains[0])
    with pytest.raises(ValueError, match=r"camera 'observation/state' has shape \(8,\).*expected \[h, w, 3\] uint8"):
        rlds.DomainReader(_with_domain(synth_cfg, main_camera="state").domains[0])
    d = write_custom("intact", [[step([1, 2, 3, 0, 0, 0, 1, 0], dtype=np.int32)] * 3], action_dtype=np.int32)
    with pytest.raises(ValueError, match=r"action key 'action' has shape \(8,\) dtype int32, expected \(8,\) float"):
        rlds.DomainReader(_spec(d, name="intact", tfds_name="intact"))
    with pytest.raises(ValueError, match="standardize=.ee_quat. does not take"):
        rlds.DomainReader(_spec(bad_data_dir, standardize_kwargs={"seq": "xyz"}))


def test_bad_episodes_skipped_and_counted(bad_data_dir):
    spec = _spec(bad_data_dir)
    r = rlds.DomainReader(spec)
    reasons = {}
    for i in range(len(r)):
        try:
            r.read(i)
        except rlds.BadEpisode as e:
            reasons[i] = e.reason
            assert f"dataset 'bad' (split 'train') episode {i}" in str(e)
    assert sorted(reasons.values()) == ["bad_values", "empty", "one_step"]
    good = sorted(set(range(5)) - set(reasons))
    st = stats.compute_stats(spec)
    assert st["skipped_episodes"] == {"bad_values": 1, "empty": 1, "one_step": 1} and st["num_episodes"] == 2
    assert st["num_transitions"] == 24
    cfg = config.DataConfig(
        domains=(spec,),
        tokenizer_path=synthetic_dict()["tokenizer_path"],
        image_size=16,
        shuffle_window=8,
        frames_per_episode=4,
    )
    before = dict(pipeline.skip_counts().get("bad", {}))
    it = iter(pipeline.train_samples(cfg))
    eps = {int(next(it)["episode"]) for _ in range(40)}
    assert eps == set(good)  # never trained on the bad ones
    after = pipeline.skip_counts()["bad"]
    for reason in ("bad_values", "empty", "one_step"):
        assert after.get(reason, 0) > before.get(reason, 0)


def test_nan_in_error_mode_raises_naming_the_episode_step_and_dim(bad_data_dir):
    r = rlds.DomainReader(_spec(bad_data_dir, on_bad_values="error"))
    nan_ep = None
    for i in range(len(r)):
        try:
            r.read(i)
        except ValueError as e:
            nan_ep = i
            assert "key 'action' has NaN/Inf (first at step 5, dim 0)" in str(e) and f"episode {i}" in str(e)
        except rlds.BadEpisode:
            pass
    assert nan_ep is not None


def test_truncated_array_record_is_a_read_error_naming_the_dataset(tmp_path):
    src = synthetic_dict()["domains"][0]
    dst = tmp_path / "trunc"
    shutil.copytree(os.path.join(src["data_dir"], src["tfds_name"]), dst / src["tfds_name"])
    f = next((dst / src["tfds_name"] / "1.0.0").glob("*-train.array_record-*"))
    size = f.stat().st_size
    with open(f, "r+b") as fh:
        fh.truncate(size // 2)
    spec = config.DomainSpec.from_dict(dict(src, data_dir=str(dst)))
    with pytest.raises(rlds.DataReadError, match=r"dataset 'synth_quat'.*(truncated|corrupt)"):
        r = rlds.DomainReader(spec)
        for i in range(len(r)):
            r.read(i)
