"""Pure per-element transforms: resampling (docs/data.md), standardizations, normalization, images, text."""

import collections
import json
import os

import numpy as np
import pytest

from xvla_jax.actions import rot6d
from xvla_jax.data import config, images, normalize, resample, rlds, samples, standardize, tokenizer


def _traj(values):
    tr = np.zeros((len(values), 20))
    tr[:, 0] = values
    return tr


def test_resample_hand_computed_incl_end_compression():
    t = np.arange(5) / 10.0  # 10 Hz: t = 0, .1, .2, .3, .4
    tr = _traj([0.0, 1.0, 4.0, 9.0, 16.0])
    p, a = resample.resample(t, tr, 0, 0.3, num_points=4)  # q = 0, .1, .2, .3
    assert p[0] == 0.0
    np.testing.assert_allclose(a[:, 0], [1, 4, 9], atol=1e-6)
    p, a = resample.resample(t, tr, 1, 0.3, num_points=4)  # q = .1 .. .4
    np.testing.assert_allclose([p[0], *a[:, 0]], [1, 4, 9, 16], atol=1e-6)
    # near the end the window is compressed to [t[3], t_end] = [.3, .4], not padded
    p, a = resample.resample(t, tr, 3, 0.3, num_points=4)
    np.testing.assert_allclose([p[0], *a[:, 0]], [9, 9 + 7 / 3, 9 + 14 / 3, 16], atol=1e-5)
    # off-grid points interpolate linearly: q = 0, .05, ..., .25
    p, a = resample.resample(t, tr, 0, 0.25, num_points=6)
    np.testing.assert_allclose(a[:, 0], [0.5, 1, 2.5, 4, 6.5], atol=1e-6)


def test_resample_reference_shapes_and_soft_gripper():
    t = np.arange(40) / 30.0
    tr = np.zeros((40, 20))
    tr[:, 0] = np.arange(40)
    tr[20:, 9] = 1.0  # gripper closes at step 20
    p, a = resample.resample(t, tr, 5, qdur=1.0)  # 31 points over 1 s
    assert p.shape == (20,) and a.shape == (30, 20) and a.dtype == np.float32
    np.testing.assert_allclose(a[:, 0], 5 + np.arange(1, 31), atol=1e-4)  # 30 Hz grid = the frames themselves
    p, a = resample.resample(t, tr, 30, qdur=1.0)  # compressed over 9 steps
    assert a[-1, 0] == pytest.approx(39) and 0 < a[0, 0] - 30 < 1
    t2 = np.arange(40) / 15.0  # 15 Hz, 1 s -> half-step spacing: gripper crosses 19 -> 20 at a half point
    _, a = resample.resample(t2, tr, 10, qdur=1.0)
    assert 0.5 in set(np.round(a[:, 9], 6).tolist())


def test_static_frames_are_skipped_and_the_vectorized_check_agrees():
    t = np.arange(6) / 10.0
    tr = _traj([0, 0, 0, 1, 2, 2])
    assert resample.is_static(t, tr, 0, 0.1, num_points=2)
    assert not resample.is_static(t, tr, 2, 0.1, num_points=2)
    np.testing.assert_array_equal(resample.moving_frames(t, tr, 0.1, num_points=2), [2, 3])
    tr2 = _traj([0, 5e-6 * 30, 1, 1])  # moves 5e-6 in the first of 30 sub-steps over .1 s
    assert resample.is_static(np.arange(4) / 10.0, tr2, 0, 0.1)
    # vectorized candidates agree with the scalar check
    tr3 = np.cumsum(np.random.default_rng(0).choice([0.0, 1.0], size=(30, 20)), axis=0)
    tt = np.arange(30) / 30.0
    want = [i for i in range(29) if not resample.is_static(tt, tr3, i, 1.0)]
    np.testing.assert_array_equal(resample.moving_frames(tt, tr3, 1.0), want)


def test_standardizations_against_known_rotations():
    s = np.sqrt(0.5)
    x = standardize.apply("ee_quat", np.array([[0.1, 0.2, 0.3, 0, 0, s, s, 0.9]]))[0]  # 90 deg about z, closed
    np.testing.assert_allclose(x[:10], [0.1, 0.2, 0.3, 0, -1, 1, 0, 0, 0, 1], atol=1e-6)
    assert not x[10:].any()
    x = standardize.apply("ee_quat", np.array([0, 0, 0, s, 0, 0, s, 0.1]), {"scalar_first": True, "layout": "col"})
    np.testing.assert_allclose(x[3:10], [0, 1, 0, -1, 0, 0, 0], atol=1e-6)
    x = standardize.apply("ee_euler", np.array([1, 2, 3, np.pi / 2, 0, 0, 1.0]), {"gripper_invert": True})
    np.testing.assert_allclose(x[3:10], [1, 0, 0, 0, 0, 1, 0], atol=1e-6)  # Rx90 [:, :2] row-major; open
    rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    arm = np.concatenate([[1, 2, 3], rz.reshape(9), [0.7]])
    x = standardize.apply("bimanual_rotmat", np.concatenate([arm, arm * 0 + np.r_[4, 5, 6, np.eye(3).ravel(), 0]]))
    np.testing.assert_allclose(x, [1, 2, 3, 0, -1, 1, 0, 0, 0, 1, 4, 5, 6, 1, 0, 0, 1, 0, 0, 0], atol=1e-6)
    x = standardize.apply("ee6d", x, {"input_layout": "row", "layout": "col"})
    np.testing.assert_allclose(x[3:9], rot6d.matrix_to_rot6d(rz, "col"), atol=1e-6)
    x = standardize.apply("ee_quat", np.array([0, 0, 0, 0, 0, 0, 1, 0.3]), {"gripper_threshold": None})
    assert x[9] == pytest.approx(0.3)  # continuous gripper kept (Droid)
    x = standardize.apply("auto", np.arange(7.0)[None], raw_dim=7)
    np.testing.assert_array_equal(x[0], [*range(7)] + [0] * 13)


def test_standardize_names_a_wrong_width_an_unknown_mode_and_bad_kwargs():
    with pytest.raises(ValueError, match="expected last dim 8"):
        standardize.apply("ee_quat", np.zeros((3, 7)))
    with pytest.raises(ValueError, match="unknown standardization 'nope'"):
        standardize.apply("nope", np.zeros(8))
    with pytest.raises(ValueError, match="does not take"):
        standardize.apply("ee_quat", np.zeros(8), {"seq": "xyz"})


def test_normalize_inverts_and_leaves_unmasked_dims_raw():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(100, 20)).astype(np.float32)
    st = {"mean": x.mean(0), "std": x.std(0), "q01": np.quantile(x, 0.01, 0), "q99": np.quantile(x, 0.99, 0)}
    m = normalize.default_mask("ee6d")
    assert not m[9] and not m[19] and m.sum() == 18
    y = normalize.normalize(x, st, m)
    np.testing.assert_allclose(y[:, 0].mean(), 0, atol=1e-5)
    np.testing.assert_array_equal(y[:, 9], x[:, 9])  # gripper untouched
    np.testing.assert_allclose(normalize.unnormalize(y, st, m), x, atol=1e-5)
    yb = normalize.normalize(x, st, mode="bounds")
    assert yb.min() >= -1 and yb.max() <= 1
    assert normalize.default_mask("auto", 7).sum() == 7
    np.testing.assert_array_equal(normalize.normalize(x, st, m, True), y)  # DomainSpec.normalize=True
    np.testing.assert_allclose(
        normalize.unnormalize(yb, st, mode="bounds")[:, 0].clip(st["q01"][0], st["q99"][0]),
        x[:, 0].clip(st["q01"][0], st["q99"][0]),
        atol=1e-4,
    )
    with pytest.raises(KeyError, match="missing"):
        normalize.normalize(x, {"mean": st["mean"]})


def test_images_resize_bicubic_and_seeded_jitter_is_reproducible():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    out = images.preprocess(images.encode(img, "png"), 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    from PIL import Image

    np.testing.assert_array_equal(out, np.asarray(Image.fromarray(img).resize((224, 224), Image.BICUBIC)))
    a = images.preprocess(img, 32, rng=np.random.default_rng(1))
    b = images.preprocess(img, 32, rng=np.random.default_rng(1))
    c = images.preprocess(img, 32)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c).mean() > 0.5  # jitter changed the image
    with pytest.raises(ValueError, match="cannot decode"):
        images.preprocess(b"not an image", 32, where="dataset 'x' episode 3")
    with pytest.raises(ValueError, match="expected uint8"):
        images.preprocess(np.zeros((8, 8, 3), np.float32), 8)


def _reference_jitter(img, rng, strength):
    """torchvision ColorJitter(b, c, s, 0) on a PIL image, spelled out with PIL's ImageEnhance (the reference)."""
    from PIL import ImageEnhance

    factors = [rng.uniform(max(0.0, 1 - x), 1 + x) for x in strength]
    enhancers = (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color)
    for i in rng.permutation(3):
        img = enhancers[i](img).enhance(factors[i])
    return img


def _test_images(rng):
    yield rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)  # full range: clipping at 0 and 255
    yield np.clip(rng.normal(128, 90, (24, 24, 3)), 0, 255).astype(np.uint8)  # many saturated pixels
    yield np.full((5, 7, 3), 201, np.uint8)  # constant
    yield np.zeros((3, 3, 3), np.uint8)
    yield np.full((1, 1, 3), 255, np.uint8)
    low = rng.normal(size=(4, 4, 3))
    yield np.clip(128 + 40 * np.kron(low, np.ones((8, 8, 1))) + rng.normal(0, 8, (32, 32, 3)), 0, 255).astype(np.uint8)


def test_jitter_ops_bit_identical_to_imageenhance():
    from PIL import Image, ImageEnhance, ImageStat

    rng = np.random.default_rng(0)
    ref = {
        images.brightness: ImageEnhance.Brightness,
        images.contrast: ImageEnhance.Contrast,
        images.saturation: ImageEnhance.Color,
    }
    for a in _test_images(rng):
        pil = Image.fromarray(a)
        gray = pil.convert("L")
        assert images._l_mean(pil) == int(ImageStat.Stat(gray).mean[0] + 0.5)
        for factor in (0.0, 0.5, 0.8, 0.93, 1.0, 1.07, 1.2, 1.9, 3.0, *rng.uniform(0.8, 1.2, 8)):
            for op, enh in ref.items():
                got, want = np.asarray(op(pil, factor)), np.asarray(enh(pil).enhance(factor))
                np.testing.assert_array_equal(got, want, err_msg=f"{op.__name__} factor {factor} shape {a.shape}")
    for base in (0, 1, 77, 128, 254, 255):  # the table is PIL's own blend, value by value
        for factor in (0.0, 0.8, 1.0, 1.2, 2.5):
            want = [
                np.asarray(Image.blend(Image.new("L", (1, 1), base), Image.new("L", (1, 1), v), factor))[0, 0]
                for v in range(256)
            ]
            assert images.blend_table(base, factor) == [int(x) for x in want]


def test_color_jitter_equals_torchvision_pil_reference_on_fixed_seeds():
    from PIL import Image

    rng = np.random.default_rng(1)
    for k, a in enumerate(list(_test_images(rng)) * 8):
        pil = Image.fromarray(a)
        for strength in (images.JITTER, (0.9, 0.9, 0.9), (0.2, 0.0, 0.5)):
            seed = 1000 * k + int(10 * strength[0])
            got = images.color_jitter(pil, np.random.default_rng(seed), strength)
            want = _reference_jitter(pil, np.random.default_rng(seed), strength)
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=f"image {k} strength {strength}")
    # and through preprocess (decode -> resize -> jitter) on a PNG, as the pipeline calls it
    a = rng.integers(0, 256, (40, 30, 3), dtype=np.uint8)
    got = images.preprocess(images.encode(a, "png"), 32, rng=np.random.default_rng(5))
    want = _reference_jitter(
        Image.fromarray(a).resize((32, 32), Image.BICUBIC), np.random.default_rng(5), images.JITTER
    )
    np.testing.assert_array_equal(got, np.asarray(want))
    with pytest.raises(ValueError, match="RGB"):
        images.color_jitter(Image.fromarray(a).convert("L"), np.random.default_rng(0))


def test_color_jitter_factor_ranges_and_random_order(monkeypatch):
    calls = []
    ops = tuple((lambda img, f, i=i: calls.append((i, f)) or img) for i in range(3))
    monkeypatch.setattr(images, "_OPS", ops)
    from PIL import Image

    img = Image.new("RGB", (2, 2))
    rng = np.random.default_rng(0)
    orders = collections.Counter()
    for _ in range(600):
        calls.clear()
        images.color_jitter(img, rng)
        assert sorted(i for i, _ in calls) == [0, 1, 2]  # each op once (hue = 0 is skipped)
        orders[tuple(i for i, _ in calls)] += 1
        assert all(0.8 <= f <= 1.2 for _, f in calls)
    assert len(orders) == 6 and min(orders.values()) > 60  # all 3! orders, roughly uniform
    fs = []
    for _ in range(2000):
        calls.clear()
        images.color_jitter(img, rng)
        fs += [f for _, f in calls]
    assert abs(np.mean(fs) - 1.0) < 0.01 and np.min(fs) < 0.802 and np.max(fs) > 1.198


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    import struct
    import zlib

    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


@pytest.mark.parametrize("inflate", ["isal", "pil"])
def test_png_fast_decode_identical_to_pil_and_falls_back(inflate, monkeypatch):
    import io

    if inflate == "isal":
        assert images._inflate is not None, "isal (a dependency) is not installed"
    else:  # without isal the fast path hands PIL the deflate stream itself
        monkeypatch.setattr(images, "_inflate", None)

    from PIL import Image, PngImagePlugin

    def pil(data):
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def png(a, **kw):
        buf = io.BytesIO()
        (a if isinstance(a, Image.Image) else Image.fromarray(a)).save(buf, format="PNG", **kw)
        return buf.getvalue()

    rng = np.random.default_rng(0)
    rgb = lambda h, w: rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    info = PngImagePlugin.PngInfo()
    info.add_text("Comment", "an ancillary chunk before IDAT")
    fast = [
        png(rgb(h, w), compress_level=c)
        for h, w, c in ((1, 1, 6), (7, 300, 1), (224, 224, 1), (224, 224, 9), (480, 640, 0), (31, 17, 6))
    ]  # several IDATs too
    fast += [png(rgb(20, 20), pnginfo=info), png(rgb(9, 9), transparency=(1, 2, 3))]  # tEXt, tRNS
    for data in fast:
        assert images._png_rgb8(data) is not None
        np.testing.assert_array_equal(np.asarray(images.decode(data)), pil(data))
    good = fast[2]
    slow = [
        png(rng.integers(0, 256, (9, 9, 4), dtype=np.uint8)),  # RGBA
        png(rng.integers(0, 256, (9, 9), dtype=np.uint8)),  # L
        png(Image.fromarray(rng.integers(0, 60000, (9, 9)).astype(np.uint16))),  # 16-bit gray
        png(Image.fromarray(rgb(9, 9)).convert("P")),  # palette
        good[:33] + _png_chunk(b"ZZZZ", b"") + good[33:],  # unknown critical chunk: PIL decides
        images.encode(rgb(9, 9), "jpeg"),
    ]
    for data in slow[:4] + slow[5:]:
        assert images._png_rgb8(data) is None
        np.testing.assert_array_equal(np.asarray(images.decode(data)), pil(data))
    assert images._png_rgb8(slow[4]) is None
    bad_header = good[:29] + bytes([good[29] ^ 1]) + good[30:]  # IHDR checksum
    assert images._png_rgb8(bad_header) is None
    for data in (good[: len(good) // 2], good[:60] + bytes(200) + good[260:], bad_header):
        with pytest.raises(ValueError, match="dataset 'x' episode 1: cannot decode image bytes"):
            images.decode(data, where="dataset 'x' episode 1")


def test_word_level_and_bart_tokenizers_pad_truncate_and_keep_eos(tmp_path):
    tokenizer.train_word_level(["pick up the red block", "put down the blue ball"], str(tmp_path / "wl"))
    tok = tokenizer.Tokenizer(str(tmp_path / "wl"), text_len=6)
    ids = tok.encode("Pick up the BLUE block now please")
    assert ids.shape == (6,) and ids.dtype == np.int32 and tok.pad_id == 0
    assert tok.encode("red")[1:].tolist() == [0] * 5  # padded with the pad id
    assert (ids != 0).all()  # truncated at 6
    assert tokenizer.Tokenizer(str(tmp_path / "wl" / "tokenizer.json"), 6).encode("red")[0] == tok.encode("red")[0]
    # BART-style vocab.json + merges.txt (byte-level BPE with <s> ... </s>)
    vocab = {"<s>": 0, "<pad>": 1, "</s>": 2, "<unk>": 3, "p": 4, "i": 5, "c": 6, "k": 7, "Ġ": 8, "pi": 9, "ck": 10}
    os.makedirs(tmp_path / "bart")
    (tmp_path / "bart" / "vocab.json").write_text(json.dumps(vocab))
    (tmp_path / "bart" / "merges.txt").write_text("#version: 0.2\np i\nc k\n")
    bt = tokenizer.Tokenizer(str(tmp_path / "bart"), text_len=8)
    assert bt.pad_id == 1
    np.testing.assert_array_equal(bt.encode("pick"), [0, 9, 10, 2, 1, 1, 1, 1])
    # Like HF BartTokenizer(truncation=True, max_length=n): the text is cut, `</s>` stays the last id.
    short = tokenizer.Tokenizer(str(tmp_path / "bart"), text_len=4)
    np.testing.assert_array_equal(short.encode("pick pick pick"), [0, 9, 10, 2])
    with pytest.raises(FileNotFoundError, match="vocab.json"):
        tokenizer.Tokenizer(str(tmp_path / "nothing"))


def test_auto_masks_only_the_real_dims_and_ee6d_all():
    t = np.arange(10) / 10.0
    tr = np.zeros((10, 20), np.float32)
    tr[:, :7] = np.arange(10)[:, None]
    ep = rlds.Episode("d", 3, t, tr, None, {"image": [b"x"] * 10}, "hi", np.arange(9), 0)
    auto = config.DomainSpec(
        name="d", tfds_name="d", data_dir="/", domain_id=0, action_mode="auto", real_action_dim=7, qdur=0.5
    )
    s = samples.frame_sample(ep, 2, auto, chunk_len=5, text_ids=np.zeros(4, np.int32))
    assert s["action_mask"].shape == (5, 20) and s["action_mask"][:, :7].all() and not s["action_mask"][:, 7:].any()
    np.testing.assert_allclose(s["actions"][:, 0], [3, 4, 5, 6, 7])
    assert s["proprio"][0] == 2 and s["images_raw"] == [b"x"]
    ee = config.DomainSpec(name="d", tfds_name="d", data_dir="/", domain_id=0)
    assert samples.frame_sample(ep, 2, ee, chunk_len=5, text_ids=np.zeros(4, np.int32))["action_mask"].all()
