"""Random-shift augmentation (DataConfig.random_shift): a per-sample seeded translation of each view."""

import numpy as np
import pytest

from xvla_jax.data import config, images, samples


def _sample():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    return {"images_raw": [img], "domain": "d", "episode": 0, "frame": 0}, img


def test_shift_is_a_seeded_translation_with_edge_padding():
    s, img = _sample()
    out = [
        samples.finalize(s, image_size=16, num_views=2, rng=np.random.default_rng(k), jitter=False, shift=3)
        for k in (1, 1, 2)
    ]
    np.testing.assert_array_equal(out[0]["images"], out[1]["images"])  # same per-sample seed: same crop (exact resume)
    assert not np.array_equal(out[0]["images"][0], out[2]["images"][0])
    assert not out[0]["image_mask"][1] and np.all(out[0]["images"][1] == 0)  # a missing view stays zeros
    rng = np.random.default_rng(1)
    dy, dx = rng.integers(0, 7, size=2)
    padded = np.pad(img, ((3, 3), (3, 3), (0, 0)), mode="edge")
    np.testing.assert_array_equal(out[0]["images"][0], padded[dy : dy + 16, dx : dx + 16])
    plain = samples.finalize(s, image_size=16, num_views=1, rng=np.random.default_rng(1), jitter=False, shift=0)
    np.testing.assert_array_equal(plain["images"][0], img)
    np.testing.assert_array_equal(images.random_shift(img, 0, rng), img)


def test_random_shift_is_off_by_default_and_must_be_below_the_image_size():
    dom = dict(name="a", tfds_name="a", data_dir="/x", domain_id=0)
    assert config.DataConfig(domains=(dom,), tokenizer_path="", image_size=16).random_shift == 0
    with pytest.raises(ValueError, match="random_shift"):
        config.DataConfig(domains=(dom,), tokenizer_path="", image_size=16, random_shift=16)


def test_every_shift_equals_edge_padding_then_cropping():
    img = np.random.default_rng(0).integers(0, 256, (10, 7, 3), dtype=np.uint8)
    pad = 3
    padded = np.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    for dy in range(2 * pad + 1):
        for dx in range(2 * pad + 1):
            out = images.shifted(img, dy - pad, dx - pad)
            np.testing.assert_array_equal(out, padded[dy : dy + 10, dx : dx + 7], err_msg=f"offset {(dy, dx)}")
