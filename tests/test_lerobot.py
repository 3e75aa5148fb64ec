"""LeRobot v2.1 / v3.0 datasets: frame-exact reads, the shared Grain pipeline (alignment, resume, sharding,
mixing with RLDS), image features, conversion to RLDS and clear errors. Datasets are written here with
pyarrow + PyAV (`data.lerobot_writer`), in LeRobot's layout, with frames that encode (episode, frame)."""

from __future__ import annotations

import functools
import os
import shutil
import tempfile

import numpy as np
import pytest

pytest.importorskip("av")
pytest.importorskip("pyarrow")

from xvla_jax.data import (
    config,
    images,
    lerobot,
    lerobot_convert,
    lerobot_writer,
    pipeline,
    readers,
    resample,
    rlds,
    standardize,
    tokenizer,
)

FPS, SIZE, EPISODES, PIX = 30, 64, 5, 16
CAM, AUX = "observation.images.top", "observation.images.wrist"
TASKS = ("pick up the cube", "open the drawer")


def _pattern(e: int, j: int, T: int) -> np.ndarray:
    """Top half encodes the frame, bottom half the episode (flat grays survive lossy codecs within +-3)."""
    img = np.empty((SIZE, SIZE, 3), np.uint8)
    img[: SIZE // 2], img[SIZE // 2 :] = 8 + 10 * j, 20 + 45 * e
    return img


def _decode_pattern(img: np.ndarray) -> tuple[int, int]:
    h = img.shape[0]
    top, bottom = img[: h * 3 // 8].mean(), img[h * 5 // 8 :].mean()
    return round((bottom - 20) / 45), round((top - 8) / 10)


def _episodes():
    rng = np.random.default_rng(0)
    out = []
    for e in range(EPISODES):
        T = 18 + e
        pos = np.cumsum(rng.normal(0, 0.01, (T, 3)), 0) + [0.3, 0.0, 0.2]
        act = np.concatenate([pos, np.tile([np.pi, 0, 0], (T, 1)), (np.arange(T) > T // 2)[:, None]], 1)
        frames = np.stack([_pattern(e, j, T) for j in range(T)])
        out.append(
            {
                "action": act.astype(np.float32),
                "observation.state": (act + 0.001).astype(np.float32),
                CAM: frames,
                AUX: frames[:, ::-1].copy(),
                "task": TASKS[e % 2],
            }
        )
    return out


@functools.cache
def _root() -> str:
    d = tempfile.mkdtemp(prefix="xvla_lerobot_test_")
    import atexit

    atexit.register(shutil.rmtree, d, ignore_errors=True)
    tokenizer.train_word_level(list(TASKS), os.path.join(d, "tok"))
    return d


# v2.1 with H.264, v3.0 with AV1 packed 2 episodes per file, 2 files per chunk (so chunk-001 exists)
WRITE = {
    "v2.1": {"version": "v2.1", "codec": "libx264"},
    "v3.0": {"version": "v3.0", "codec": "libsvtav1", "episodes_per_file": 2, "chunks_size": 2},
    "v3.0-image": {"version": "v3.0", "camera_dtype": "image", "episodes_per_file": 3},
}


@functools.cache
def _dataset(kind: str) -> str:
    return lerobot_writer.write_dataset(os.path.join(_root(), kind), _episodes(), fps=FPS, **WRITE[kind])


def _spec(kind: str, **kw) -> config.DomainSpec:
    d = {
        "name": f"lr_{kind}",
        "tfds_name": kind,
        "data_dir": _root(),
        "domain_id": 0,
        "format": "lerobot",
        "main_camera": CAM,
        "aux_cameras": (AUX,),
        "action_key": "action",
        "proprio_key": "observation.state",
        "standardize": "ee_euler",
        "qdur": 0.3,
        "control_hz": FPS,
        "eval_fraction": 0.2,
    }
    _dataset(kind)
    return config.DomainSpec.from_dict({**d, **kw})


def _cfg(*specs, **kw) -> config.DataConfig:
    base = {"image_size": PIX, "shuffle_window": 4, "frames_per_episode": 4, "color_jitter": False, "num_views": 2}
    return config.DataConfig(domains=specs, tokenizer_path=os.path.join(_root(), "tok"), **{**base, **kw})


@pytest.mark.parametrize("kind", ["v2.1", "v3.0", "v3.0-image"])
def test_reader_returns_the_frame_of_every_timestamp(kind):
    r = readers.open_reader(_spec(kind))
    assert isinstance(r, lerobot.DomainReader) and len(r) == EPISODES
    for i, want in enumerate(_episodes()):
        ep = r.read(i)
        T = len(want["action"])
        np.testing.assert_allclose(ep.t, np.arange(T) / FPS, atol=1e-6)
        np.testing.assert_array_equal(ep.traj, standardize.apply("ee_euler", want["action"].astype(np.float64)))
        assert ep.text == TASKS[i % 2]
        for j in range(T):
            got = np.asarray(ep.images[CAM][j]) if kind != "v3.0-image" else None
            if got is None:  # image features: lossless PNG bytes in the Parquet rows
                got = images.preprocess(ep.images[CAM][j], SIZE)
                np.testing.assert_array_equal(got, want[CAM][j])
            assert _decode_pattern(got) == (i, j), (kind, i, j)
            assert np.abs(got.astype(int) - want[CAM][j]).mean() < 2  # lossy codecs: small error, no shift
    if kind == "v3.0":  # random access order too (seeks), incl. the wrist camera of another file
        ep = r.read(3)
        for j in (17, 2, 3, 9, 0):
            assert _decode_pattern(np.asarray(ep.images[AUX][j])[::-1]) == (3, j)


@pytest.mark.parametrize("kind", ["v2.1", "v3.0"])
def test_pipeline_alignment_and_mid_episode_resume(kind):
    spec = _spec(kind)
    cfg = _cfg(spec)
    r = readers.open_reader(spec)
    it = pipeline.make_train_iterator(cfg, batch_size=3, as_dict=True, prefetch=0)
    first = [next(it) for _ in range(2)]
    state = it.get_state()  # 6 samples in, K = 4 per episode read: mid-episode
    rest = [next(it) for _ in range(3)]
    it.close()
    for b in first + rest:
        for k in range(3):
            e, f = int(b["episode"][k]), int(b["frame"][k])
            ep = r.read(e)
            assert _decode_pattern(b["images"][k, 0]) == (e, f)
            assert _decode_pattern(b["images"][k, 1][::-1]) == (e, f)
            _, chunk = resample.resample(ep.t, ep.traj, f, spec.qdur, cfg.chunk_len + 1)
            np.testing.assert_allclose(b["actions"][k], chunk, atol=1e-6)
            np.testing.assert_allclose(b["proprio"][k], ep.proprio[f], atol=1e-6)
    it2 = pipeline.make_train_iterator(cfg, batch_size=3, as_dict=True, prefetch=0)
    it2.set_state(state)
    for want in rest:
        got = next(it2)
        for key in ("images", "actions", "episode", "frame", "text_ids"):
            np.testing.assert_array_equal(got[key], want[key])
    it2.close()


def test_processes_read_disjoint_episodes_eval_holds_out_the_last_and_stats_count_the_rest():
    spec = _spec("v3.0")
    cfg = _cfg(spec)
    seen = []
    for p in range(2):
        it = pipeline.make_train_iterator(cfg, batch_size=4, as_dict=True, process_index=p, process_count=2, prefetch=0)
        seen.append({int(e) for _ in range(4) for e in next(it)["episode"]})
        it.close()
    assert seen[0] and seen[1] and not seen[0] & seen[1]
    assert seen[0] | seen[1] <= {0, 1, 2, 3}  # episode 4 is held out (eval_fraction 0.2)
    ev = list(pipeline.make_eval_iterator(cfg, batch_size=2, as_dict=True, frames_per_episode=2))
    assert {int(e) for b in ev for e in b["episode"]} == {4}
    stats = pipeline.domain_stats(cfg)[spec.name]
    assert stats["num_episodes"] == 4 and stats["num_transitions"] == sum(18 + e for e in range(4))


def test_convert_to_rlds_and_mix_with_lerobot():
    out = os.path.join(_root(), "rlds")
    res = lerobot_convert.convert(_dataset("v3.0"), out, name="lr_rlds")
    assert res["splits"] == {"train": EPISODES}
    dom = dict(res["domain"], domain_id=1, standardize="ee_euler", qdur=0.3, eval_fraction=0.2)
    rspec = config.DomainSpec.from_dict(dom)
    lspec = _spec("v3.0")
    a, b = readers.open_reader(lspec), readers.open_reader(rspec)
    assert isinstance(b, rlds.DomainReader)
    by_len = {len(ep.t): ep for ep in (b.read(k) for k in range(len(b)))}  # TFDS reorders episodes by key hash
    for i in (0, 4):
        x = a.read(i)
        y = by_len[len(x.t)]
        np.testing.assert_array_equal(x.traj, y.traj)
        np.testing.assert_array_equal(x.proprio, y.proprio)
        assert x.text == y.text

        for j in (0, len(x.t) - 1):
            np.testing.assert_array_equal(np.asarray(x.images[CAM][j]), images.preprocess(y.images["top"][j], SIZE))
    it = pipeline.make_train_iterator(_cfg(lspec, rspec), batch_size=8, prefetch=0)
    ids = np.concatenate([next(it).observation.domain_id for _ in range(3)])
    it.close()
    assert set(ids.tolist()) == {0, 1}


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="control_hz=10.0 but meta/info.json has fps=30"):
        readers.open_reader(_spec("v2.1", control_hz=10.0))
    with pytest.raises(KeyError, match="camera 'observation.images.side' is not a video/image feature"):
        readers.open_reader(_spec("v2.1", main_camera="observation.images.side"))
    with pytest.raises(ValueError, match=r"action feature 'action' has shape \(7,\).*expected \(8,\)"):
        readers.open_reader(_spec("v2.1", standardize="ee_quat"))
    with pytest.raises(ValueError, match="version='v2.1' but the dataset is 'v3.0'"):
        readers.open_reader(_spec("v3.0", version="v2.1"))
    with pytest.raises(FileNotFoundError, match="no meta/info.json"):
        readers.open_reader(_spec("v2.1", data_dir=str(tmp_path)))
    broken = tmp_path / "broken"
    shutil.copytree(_dataset("v2.1"), broken)
    os.remove(broken / "videos" / "chunk-000" / CAM / "episode_000001.mp4")
    with pytest.raises(rlds.DataReadError, match="missing video file .*episode_000001.mp4"):
        readers.open_reader(_spec("v2.1", data_dir=str(tmp_path), tfds_name="broken")).read(1)


def test_delta_actions_and_proprio_selection_as_rlds():
    spec = _spec(
        "v3.0",
        action_mode="auto",
        real_action_dim=7,
        standardize="auto",
        action_kind="delta",
        proprio_dims=(0, 1, 2),
        proprio_standardize="auto",
    )
    ep = readers.open_reader(spec).read(1)
    want = _episodes()[1]
    T = len(want["action"])
    np.testing.assert_array_equal(ep.frames, np.arange(T - 1))  # every frame with a next step, none "static"
    np.testing.assert_allclose(ep.proprio[:, :3], want["observation.state"][:, :3], atol=1e-7)
    assert not ep.proprio[:, 3:].any()
    with pytest.raises(ValueError, match=r"proprio feature 'observation.state' has shape \(7,\); expected 1-D"):
        readers.open_reader(_spec("v3.0", proprio_dims=(0, 9), proprio_standardize="auto"))


def test_bad_values_are_skipped_and_counted(tmp_path):
    eps = _episodes()[:3]
    eps[1] = dict(eps[1], action=eps[1]["action"].copy())
    eps[1]["action"][4, 2] = np.nan
    lerobot_writer.write_dataset(str(tmp_path / "nan"), eps, fps=FPS, version="v3.0", codec="libx264")
    spec = _spec("v3.0", data_dir=str(tmp_path), tfds_name="nan", name="lr_nan", eval_fraction=0.0)
    r = readers.open_reader(spec)
    with pytest.raises(rlds.BadEpisode, match=r"'action' has NaN/Inf \(first at frame 4, dim 2\)"):
        r.read(1)
    it = pipeline.make_train_iterator(_cfg(spec), batch_size=4, as_dict=True, prefetch=0)
    assert {int(e) for _ in range(3) for e in next(it)["episode"]} <= {0, 2}
    it.close()
    assert pipeline.skip_counts()["lr_nan"]["bad_values"] >= 1
    with pytest.raises(ValueError, match="on_bad_values='skip'"):
        readers.open_reader(_spec("v3.0", data_dir=str(tmp_path), tfds_name="nan", on_bad_values="error")).read(1)
