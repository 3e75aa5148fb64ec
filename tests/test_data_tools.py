"""Command-line tools: synthetic writer, stats cache, tfrecord -> array_record converter."""

import glob
import json
import os
import shutil

import numpy as np
import pytest
from data_fixtures import synthetic_dict

from xvla_jax.data import config, convert, images, rlds, stats, synthetic, tokenizer


def test_synthetic_cli_writes_three_domains_their_config_tokenizer_and_stats(tmp_path, capsys):
    synthetic.main(["--out", str(tmp_path / "s"), "--episodes", "2", "--eval-episodes", "1", "--image-size", "16"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["domains"] == ["synth_quat", "synth_euler", "synth_bimanual"]
    with open(out["data_config"]) as f:
        cfg = config.DataConfig.from_dict(json.load(f))
    assert [d.control_hz for d in cfg.domains] == [15.0, 30.0, 30.0]
    assert [len(d.cameras) for d in cfg.domains] == [1, 3, 2]
    assert os.path.isfile(tmp_path / "s" / "tokenizer" / "tokenizer.json")
    assert glob.glob(str(tmp_path / "s" / "synth_quat" / "1.0.0" / "xvla_stats-*.json"))

    assert tokenizer.load(cfg.tokenizer_path).vocab_size < 1024


def test_synthetic_actions_follow_instruction_and_image():
    """The named object's image position sets where the arm goes: the data has something to learn."""
    spec = config.DataConfig.from_dict(synthetic_dict()).domain("synth_quat")
    r = rlds.DomainReader(spec)

    for i in range(len(r)):
        ep = r.read(i)
        color = ep.text.split()[3]
        img = images.preprocess(ep.images["image"][0], 16).astype(int)
        want = np.array(synthetic.COLORS[color])
        ys, xs = np.nonzero(np.abs(img - want).sum(-1) < 30)
        assert len(xs), (i, ep.text)
        grasp = ep.traj[np.argmax(ep.traj[:, 9] > 0.5), :2]  # position when the gripper closes
        px = (grasp + 0.5) * 16
        assert abs(px[0] - xs.mean()) < 2.0 and abs(px[1] - ys.mean()) < 2.0


def test_stats_are_cached_per_standardization_and_the_cli_prints_them(tmp_path, capsys):
    d = synthetic_dict()
    spec = config.DataConfig.from_dict(d).domain("synth_euler")
    s = stats.get_stats(spec)
    assert s["num_episodes"] == 6 and len(s["actions"]["mean"]) == 20
    assert s["num_samples"] + s["num_static_frames"] == s["num_transitions"] - 6  # min_future_steps=1 per episode
    assert np.all(np.array(s["actions"]["q01"]) <= np.array(s["actions"]["q99"]))
    p = stats.cache_path(spec)
    assert os.path.isfile(p) and os.path.dirname(p) == rlds.resolve_version_dir(spec)
    other = config.DomainSpec.from_dict(dict(spec.to_dict(), standardize_kwargs={"gripper_invert": False}))
    assert stats.cache_path(other) != p  # a different standardization never reuses cached stats
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(d))
    stats.main(["--config", str(cfg_path), "--domain", "synth_euler"])
    out = json.loads(capsys.readouterr().out)
    assert out["synth_euler"]["num_transitions"] == s["num_transitions"] and out["synth_euler"]["path"] == p


def _to_tfrecord(src_dir, dst_dir):
    """Rewrites an array_record TFDS dir as tfrecord (what Open-X downloads look like)."""
    from array_record.python import array_record_module

    os.makedirs(dst_dir)
    for f in glob.glob(os.path.join(src_dir, "*.array_record-*")):
        r = array_record_module.ArrayRecordReader(f)
        recs = r.read_all()
        r.close()
        convert.write_tfrecord(os.path.join(dst_dir, os.path.basename(f).replace(".array_record-", ".tfrecord-")), recs)
    shutil.copy(os.path.join(src_dir, "features.json"), dst_dir)
    with open(os.path.join(src_dir, "dataset_info.json")) as f:
        info = json.load(f)
    info["fileFormat"] = "tfrecord"
    with open(os.path.join(dst_dir, "dataset_info.json"), "w") as f:
        json.dump(info, f)


def test_tfrecord_to_array_record_keeps_every_episode_and_refuses_bad_inputs(tmp_path, capsys):
    spec = config.DataConfig.from_dict(synthetic_dict()).domain("synth_bimanual")
    vdir = rlds.resolve_version_dir(spec)
    tfr = tmp_path / "tfr" / "synth_bimanual" / "1.0.0"
    _to_tfrecord(vdir, str(tfr))
    try:
        import tensorflow  # noqa: F401
    except ImportError:
        assert convert.main(["--src", str(tfr), "--dst", str(tmp_path / "out_tf")]) == 2
        err = capsys.readouterr().err
        assert "needs TensorFlow" in err and "xvla_jax[tf]" in err and "--method bytes" in err
    counts = convert.convert(str(tfr), str(tmp_path / "out"), method="bytes")
    assert sum(counts.values()) == 6 + 2
    a = rlds.DomainReader(spec)
    b = rlds.DomainReader(config.DomainSpec.from_dict(dict(spec.to_dict(), data_dir=str(tmp_path / "out"))))
    for i in range(len(a)):
        ea, eb = a.read(i), b.read(i)
        np.testing.assert_array_equal(ea.traj, eb.traj)
        assert list(ea.images["wrist"]) == list(eb.images["wrist"]) and ea.text == eb.text
    with pytest.raises(ValueError, match="already array_record"):
        convert.convert(vdir, str(tmp_path / "again"), method="bytes")
    bad = tfr.parent.parent.parent / "broken" / "synth_bimanual" / "1.0.0"
    shutil.copytree(tfr, bad)
    f = glob.glob(str(bad / "*-train.tfrecord-*"))[0]
    os.truncate(f, os.path.getsize(f) - 100)
    with pytest.raises(ValueError, match="truncated tfrecord"):
        convert.convert(str(bad), str(tmp_path / "out2"), method="bytes")
