"""Grain pipeline on real array_record RLDS files: batches, mixture, cross-trajectory, resume, sharding, eval."""

import collections
import json

import grain
import numpy as np
import pytest
from data_fixtures import IMAGE, make_cfg, many_episodes_dict, quat_actions, step, synthetic_dict, write_custom

from xvla_jax import batch as _batch
from xvla_jax import normalization, transforms
from xvla_jax.data import config, malloc, normalize, pipeline, resample, rlds, samples, tokenizer
from xvla_jax.models import config as model_config
from xvla_jax.registry import Domain, Registry


@pytest.fixture
def synth_cfg():
    return make_cfg(synthetic_dict())


@pytest.fixture
def many_cfg():
    return make_cfg(many_episodes_dict(), frames_per_episode=2)


def _take(it, n):
    out = [next(it) for _ in range(n)]
    return out


def _flat(b):
    d = b.to_dict() if isinstance(b, _batch.Batch) else b
    return {k: np.asarray(v) for k, v in d.items()}


def _assert_same(b1, b2):
    f1, f2 = _flat(b1), _flat(b2)
    assert f1.keys() == f2.keys()
    for k in f1:
        np.testing.assert_array_equal(f1[k], f2[k], err_msg=k)


def test_train_batch_shapes_dtypes_masks_and_zeroed_missing_views(synth_cfg):
    it = pipeline.make_train_iterator(synth_cfg, batch_size=32)
    b = next(it)
    assert isinstance(b, _batch.Batch)
    o = b.observation
    assert o.images.shape == (32, 3, IMAGE, IMAGE, 3) and o.images.dtype == np.uint8
    assert o.image_mask.dtype == np.bool_ and o.text_ids.shape == (32, 50) and o.text_ids.dtype == np.int32
    assert o.proprio.shape == (32, 20) and o.proprio.dtype == np.float32 and o.domain_id.dtype == np.int32
    assert b.actions.shape == (32, 30, 20) and b.actions.dtype == np.float32 and b.action_mask.dtype == np.bool_
    reg = pipeline.domain_registry(synth_cfg)
    cams = {d.domain_id: len(d.cameras) for d in synth_cfg.domains}
    for i in range(32):
        did = int(o.domain_id[i])
        assert did in reg.values()
        n = cams[did]
        assert o.image_mask[i].tolist() == [True] * n + [False] * (3 - n)
        assert not o.images[i, n:].any() and o.images[i, 0].any()
        if did == reg["synth_joint"]:  # auto, 7 real dims
            assert b.action_mask[i, :, :7].all() and not b.action_mask[i, :, 7:].any()
            assert not b.actions[i, :, 7:].any()
        else:
            assert b.action_mask[i].all()
        if did in (reg["synth_quat"], reg["synth_euler"]):  # single arm: right arm zero
            assert not b.actions[i, :, 10:].any() and not o.proprio[i, 10:].any()
        assert (o.text_ids[i] != 0).sum() >= 5 and o.text_ids[i, -1] == 0
    assert b.actions[:, :, 9].min() >= 0 and b.actions[:, :, 9].max() <= 1  # binarized, then linearly resampled
    Batch = _batch.Batch.from_dict(b.to_dict())
    assert Batch.batch_size == 32
    it.close()


def test_samples_match_hand_resampling(synth_cfg):
    it = pipeline.make_train_iterator(synth_cfg, batch_size=8, as_dict=True, prefetch=0)
    b = next(it)
    by_id = {d.domain_id: d for d in synth_cfg.domains}
    for i in range(8):
        spec = by_id[int(b["domain_id"][i])]
        ep = rlds.DomainReader(spec).read(int(b["episode"][i]))
        p, a = resample.resample(ep.t, ep.traj, int(b["frame"][i]), spec.qdur)
        np.testing.assert_allclose(b["proprio"][i], p, atol=1e-6)
        np.testing.assert_allclose(b["actions"][i], a, atol=1e-6)
        assert int(b["frame"][i]) in ep.frames  # static frames are never sampled


def test_sampled_domain_shares_match_the_weights_within_2_points(synth_cfg):
    w = {"synth_quat": 0.5, "synth_euler": 0.3, "synth_bimanual": 0.15, "synth_joint": 0.05}
    doms = [dict(d.to_dict(), weight=w[d.name] * 7) for d in synth_cfg.domains]  # unnormalized on purpose
    cfg = synth_cfg.replace(domains=doms, frames_per_episode=8)
    it = iter(pipeline.train_samples(cfg))
    counts = collections.Counter(next(it)["domain"] for _ in range(10_000))
    for name, want in w.items():
        assert abs(counts[name] / 10_000 - want) < 0.02, (name, counts)
    assert pipeline.mixture_weights(cfg) == pytest.approx(w)


def test_balanced_weights_follow_transitions_and_a_named_mixture_samples_only_its_domains(synth_cfg):
    st = pipeline.domain_stats(synth_cfg)
    w = pipeline.mixture_weights(synth_cfg.replace(balance_by_transitions=True))
    tot = sum(s["num_transitions"] for s in st.values())
    assert w == pytest.approx({n: s["num_transitions"] / tot for n, s in st.items()})

    config.MIXTURES["test_mix"] = {"synth_quat": 3.0, "synth_euler": 1.0}
    w = pipeline.mixture_weights(synth_cfg.replace(mixture="test_mix"))
    assert w == pytest.approx({"synth_quat": 0.75, "synth_euler": 0.25, "synth_bimanual": 0, "synth_joint": 0})
    it = iter(pipeline.train_samples(synth_cfg.replace(mixture="test_mix")))
    assert {next(it)["domain"] for _ in range(200)} == {"synth_quat", "synth_euler"}


def test_a_batch_mixes_many_trajectories_at_most_4_samples_each(many_cfg):
    it = pipeline.make_train_iterator(many_cfg, batch_size=32, as_dict=True, prefetch=0)
    for _ in range(4):
        b = next(it)
        per_ep = collections.Counter(b["episode"].tolist())
        assert max(per_ep.values()) <= 4, per_ep  # K=2 frames per episode read
        assert len(per_ep) >= 12
    # the reference order (all frames of one trajectory, no window) would fail the same check
    seq = make_cfg(many_episodes_dict(), frames_per_episode=32, shuffle_window=1)
    b = next(pipeline.make_train_iterator(seq, batch_size=32, as_dict=True, prefetch=0))
    assert max(collections.Counter(b["episode"].tolist()).values()) > 4


@pytest.mark.parametrize("prefetch", [0, 2])
def test_set_state_resumes_the_same_batches_and_fresh_iterators_agree(synth_cfg, prefetch):
    it = pipeline.make_train_iterator(synth_cfg, batch_size=8, prefetch=prefetch)
    _take(it, 3)
    state = it.get_state()
    json.dumps(state)  # JSON-able
    want = _take(it, 4)
    it2 = pipeline.make_train_iterator(synth_cfg, batch_size=8, prefetch=prefetch)
    it2.set_state(state)
    for a, b in zip(want, _take(it2, 4)):
        _assert_same(a, b)
    # and a fresh iterator from the start is deterministic
    it3 = pipeline.make_train_iterator(synth_cfg, batch_size=8, prefetch=prefetch)
    first = _take(it3, 1)[0]
    _assert_same(first, _take(pipeline.make_train_iterator(synth_cfg, batch_size=8, prefetch=prefetch), 1)[0])
    for i in (it, it2, it3):
        i.close()


def test_restoring_any_saved_state_gives_the_batch_that_followed_it(synth_cfg):
    cfg = synth_cfg.replace(shuffle_window=16)  # several windows inside the checked range
    it = pipeline.make_train_iterator(cfg, batch_size=4, prefetch=0)
    states, batches = [], []
    for _ in range(8):
        states.append(it.get_state())
        batches.append(next(it))
    for k in (0, 1, 3, 4, 7):
        r = pipeline.make_train_iterator(cfg, batch_size=4, prefetch=0)
        r.set_state(states[k])
        _assert_same(next(r), batches[k])


def test_named_mixture_resumes_after_domain_and_weight_changes(synth_cfg):
    three = synth_cfg.replace(domains=[d.to_dict() for d in synth_cfg.domains[:3]])
    it = pipeline.make_train_iterator(three, batch_size=8, prefetch=0)
    _take(it, 2)
    st = it.get_state()
    doms = [dict(d.to_dict(), weight=w) for d, w in zip(synth_cfg.domains, [5, 1, 1, 2])]  # + a domain, new weights
    it2 = pipeline.make_train_iterator(synth_cfg.replace(domains=doms), batch_size=8, prefetch=0)
    it2.set_state(st)
    ids = np.concatenate([b.observation.domain_id for b in _take(it2, 8)])
    assert set(ids.tolist()) == {0, 1, 2, 3}
    two = synth_cfg.replace(domains=[d.to_dict() for d in synth_cfg.domains[:2]])  # a domain removed
    it3 = pipeline.make_train_iterator(two, batch_size=8, prefetch=0)
    it3.set_state(st)
    assert set(next(it3).observation.domain_id.tolist()) <= {0, 1}


def test_iterator_saved_and_restored_through_orbax_continues_identically(synth_cfg, tmp_path):
    ocp = pytest.importorskip("orbax.checkpoint")
    it = pipeline.make_train_iterator(synth_cfg, batch_size=8)
    _take(it, 2)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
        mngr.wait_until_finished()
    want = _take(it, 3)
    fresh = pipeline.make_train_iterator(synth_cfg, batch_size=8)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.restore(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
    for a, b in zip(want, _take(fresh, 3)):
        _assert_same(a, b)
    it.close()
    fresh.close()


def test_two_processes_read_disjoint_episodes_and_too_many_are_refused(many_cfg):
    eps = []
    for pid in range(2):
        it = pipeline.make_train_iterator(
            many_cfg, batch_size=32, process_index=pid, process_count=2, as_dict=True, prefetch=0
        )
        eps.append({e for b in _take(it, 4) for e in b["episode"].tolist()})
    assert eps[0] and eps[1] and not eps[0] & eps[1]
    assert eps[0] | eps[1] <= set(range(40)) and len(eps[0] | eps[1]) >= 30
    with pytest.raises(ValueError, match="cannot be sharded over 41 processes"):
        pipeline.make_train_iterator(many_cfg, batch_size=4, process_index=40, process_count=41)


def test_eval_batches_are_deterministic_cover_every_domain_and_hold_out_the_last_episodes(synth_cfg):
    def run(cfg, **kw):
        return [_flat(b) for b in pipeline.make_eval_iterator(cfg, batch_size=4, as_dict=True, **kw)]

    a, b = run(synth_cfg), run(synth_cfg)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        _assert_same(x, y)
    assert {int(i) for x in a for i in x["domain_id"]} == set(pipeline.domain_registry(synth_cfg).values())
    assert len(run(synth_cfg, max_batches=3)) == 3
    # held-out fraction of the train split: eval and train episodes are disjoint
    doms = [dict(d.to_dict(), eval_split=None, eval_fraction=0.34) for d in synth_cfg.domains]
    cfg = synth_cfg.replace(domains=doms)
    ev = {int(e) for x in run(cfg) for e in x["episode"]}
    assert ev and ev <= {3, 4, 5}  # ceil(0.34 * 6) = 3: the last 3 episodes are held out
    it = pipeline.make_train_iterator(cfg, batch_size=32, as_dict=True, prefetch=0)
    tr = {int(e) for bb in _take(it, 3) for e in bb["episode"]}
    assert tr and not tr & ev


@pytest.mark.slow
def test_iterator_with_worker_processes_resumes_exactly(synth_cfg):
    cfg = synth_cfg.replace(num_workers=2)
    it = pipeline.make_train_iterator(cfg, batch_size=8)
    _take(it, 2)
    st = it.get_state()
    want = _take(it, 2)
    it2 = pipeline.make_train_iterator(cfg, batch_size=8)
    it2.set_state(st)
    for a, b in zip(want, _take(it2, 2)):
        _assert_same(a, b)
    it.close()
    it2.close()


def test_normalized_actions_and_proprio_match_the_stats_and_invert(synth_cfg):
    st = pipeline.domain_stats(synth_cfg)["synth_quat"]
    doms = [dict(synth_cfg.domains[0].to_dict(), normalize="mean_std", proprio_key="state")]
    cfg = synth_cfg.replace(domains=doms)
    b = next(pipeline.make_train_iterator(cfg, batch_size=8, as_dict=True, prefetch=0))
    spec = cfg.domains[0]
    mask = normalize.default_mask("ee6d")
    for i in range(8):
        ep = rlds.DomainReader(spec).read(int(b["episode"][i]))
        f = int(b["frame"][i])
        _, a = resample.resample(ep.t, ep.traj, f, spec.qdur)
        np.testing.assert_allclose(b["actions"][i], normalize.normalize(a, st["actions"], mask), atol=1e-5)
        np.testing.assert_allclose(b["proprio"][i], normalize.normalize(ep.proprio[f], st["proprio"], mask), atol=1e-5)
        np.testing.assert_allclose(normalization.actions(b["actions"][i], Domain.from_spec(spec, st)), a, atol=1e-4)
    meta = pipeline.checkpoint_meta(cfg)
    json.dumps(meta)
    assert meta["domain_registry"] == {"synth_quat": 0} and meta["stats"]["synth_quat"]["num_episodes"] == 6


def test_serving_observation_matches_training(synth_cfg):
    """The policy's input transform, fed the registry a training run records, sees a training frame's inputs."""
    spec = synth_cfg.domain("synth_euler")
    ep = rlds.DomainReader(spec).read(0)
    raw = np.array([0.1, 0.2, 0.3, np.pi, 0, 0.5, 0.0])
    mcfg = model_config.variant("tiny", image_size=IMAGE, num_views=3, text_len=50)
    registry = Registry.from_meta({"domains": pipeline.describe(synth_cfg), "data": synth_cfg.to_dict()}, mcfg)
    tok = tokenizer.load(synth_cfg.tokenizer_path, 50)
    inputs = transforms.InputTransform(mcfg, registry, tok)
    ob = {"images": [ep.images[c][0] for c in spec.cameras], "instruction": ep.text, "proprio": raw}
    o, doms = inputs([{**ob, "domain": spec.name}])
    assert o.images.shape == (1, 3, IMAGE, IMAGE, 3) and o.image_mask.tolist() == [[True, True, True]]
    train = samples.finalize(
        samples.frame_sample(ep, 0, spec, chunk_len=30, text_ids=o.text_ids[0]), image_size=IMAGE, num_views=3
    )
    np.testing.assert_array_equal(o.images[0], train["images"])
    np.testing.assert_array_equal(o.text_ids[0], tok.encode(ep.text))
    np.testing.assert_allclose(o.proprio[0], rlds.standardize_proprio(spec, raw), atol=1e-6)  # the reader's path
    assert o.proprio[0, 9] == 1.0  # raw gripper 0 = closed for this robot (gripper_invert)
    assert o.domain_id.tolist() == [spec.domain_id] and o.text_ids.shape == (1, 50) and doms[0].name == spec.name


def test_each_epoch_is_a_new_addressable_permutation_and_describe_lists_domain_settings(synth_cfg):
    src = pipeline.EpochShuffledIndices([10, 11, 12, 13, 14], seed=3)
    e0, e1 = [src[i] for i in range(5)], [src[i] for i in range(5, 10)]
    assert sorted(e0) == sorted(e1) == [10, 11, 12, 13, 14] and e0 != e1  # every epoch a new permutation
    assert [src[i] for i in range(5)] == e0  # position-addressable (resume = one index)
    d = pipeline.describe(synth_cfg)
    assert d["synth_euler"]["standardize_kwargs"] == {"gripper_invert": True} and d["synth_euler"]["normalize"] is None
    assert d["synth_joint"]["action_mode"] == "auto" and d["synth_joint"]["real_action_dim"] == 7
    assert sum(v["weight"] for v in d.values()) == pytest.approx(1.0)


def test_record_parser_equals_tfds_parser(synth_cfg):
    import gc

    for spec in synth_cfg.domains:
        r = rlds.DomainReader(spec)
        assert r._fast
        for i in range(len(r)):
            rec = r._src[i]
            got, got_meta = r._parse(rec)
            want, want_meta = r._parse_tfds(rec)
            assert got.keys() == want.keys() and got_meta.keys() == want_meta.keys(), spec.name
            for k in want:
                g, w = got[k], want[k]
                if k in {"observation/" + c for c in spec.cameras}:
                    assert len(g) == len(w) and all(isinstance(x, bytes) for x in g)
                    assert list(g) == list(w), f"{spec.name} episode {i} key {k}"
                else:
                    assert g.dtype == w.dtype and g.shape == w.shape, f"{spec.name} key {k}"
                    np.testing.assert_array_equal(g, w, err_msg=f"{spec.name} episode {i} key {k}")
            for k, w in want_meta.items():
                np.testing.assert_array_equal(got_meta[k], w)
        # the image sequence outlives the record and the parsed message
        del rec, got_meta, want, want_meta
        cams = {c: got["observation/" + c] for c in spec.cameras}
        del got
        gc.collect()
        ep = r.read(len(r) - 1)
        for c in spec.cameras:
            assert list(cams[c]) == list(ep.images[c]) and len(ep.images[c]) == len(ep.t)


def test_record_parser_routes_ragged_records_to_tfds(synth_cfg, monkeypatch):
    from tensorflow_datasets.proto import tf_example_pb2

    r = rlds.DomainReader(synth_cfg.domains[0])
    ex = tf_example_pb2.Example.FromString(r._src[0])
    ex.features.feature["steps/extra/ragged_row_lengths_0"].int64_list.value.append(1)
    monkeypatch.setattr(r, "_parse_tfds", lambda rec: ("tfds", rec))
    assert r._parse(ex.SerializeToString())[0] == "tfds"
    assert r._parse(r._src[0])[0] != "tfds"


def test_tune_malloc_leaves_the_users_settings_alone(monkeypatch):
    import sys

    monkeypatch.setattr(malloc, "_MALLOC_TUNED", False)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1000000")
    assert malloc.tune() is False  # the user's own malloc settings win
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    if sys.platform.startswith("linux"):
        assert malloc.tune() is True and malloc.tune() is True


def test_frames_by_length_makes_every_frame_about_equally_likely():
    # Two episodes, 6 and 30 moving frames: per episode read K=4 frames each, or about 4 * n / 18 by length.
    d = write_custom("lengths", [[step(a) for a in quat_actions(7)], [step(a) for a in quat_actions(31, x0=3.0)]])
    spec = dict(name="lengths", tfds_name="lengths", data_dir=d, domain_id=0, standardize="ee_quat", eval_fraction=0.0)
    counts = {}
    for by_length in (False, True):
        tok = synthetic_dict()["tokenizer_path"]
        cfg = make_cfg({"domains": [spec], "tokenizer_path": tok}, frames_by_length=by_length, shuffle_window=1)
        it = iter(pipeline.train_samples(cfg))
        counts[by_length] = collections.Counter(int(next(it)["episode"]) for _ in range(2000))
    plain, by_len = counts[False], counts[True]
    assert plain[1] / plain[0] == pytest.approx(1.0, abs=0.1)  # per episode: both fill the stream alike
    assert by_len[1] / by_len[0] == pytest.approx(30 / 6, rel=0.2)  # per frame: 5x the frames, 5x the samples
