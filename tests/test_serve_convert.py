"""Converter output → Policy → server: a (tiny) Florence-2 X-VLA in the HF layout served over the /act protocol."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import safetensors.numpy
from flax import nnx

from xvla_jax import convert, policy
from xvla_jax.data import tokenizer
from xvla_jax.models import config, hf_config, weights, xvla
from xvla_jax.serving import client, server

pytestmark = pytest.mark.slow  # ~30 s: compiling the Florence-2 sampler on 2 cores


def test_converted_checkpoint_serves_libero_requests(tmp_path):
    cfg = config.variant("tiny", encoder={"kind": "florence2", "size": "tiny"})
    shapes = nnx.to_pure_dict(nnx.state(xvla.abstract(cfg), nnx.Param))
    rng = np.random.default_rng(0)
    params = weights.unflatten(
        {k: (0.02 * rng.standard_normal(v.shape)).astype(np.float32) for k, v in weights.flatten(shapes).items()}
    )
    src = tmp_path / "hf"
    src.mkdir()
    safetensors.numpy.save_file(
        weights.from_params(params, weights.xvla_rules(cfg, "lerobot")), str(src / "model.safetensors")
    )
    (src / "config.json").write_text(json.dumps(hf_config.config_to_hf(cfg, "lerobot")))
    tokenizer.train_word_level(["put the bowl on the plate"], str(src))
    out = str(tmp_path / "work")
    assert convert.main(["--checkpoint", str(src), "--out", out, "--image-size", str(cfg.image_size)]) == 0

    pol = policy.Policy.from_checkpoint(out)
    assert pol.meta["source"] == "convert" and pol.domain("libero").domain_id == 3
    with server.BackgroundServer(server.create_app(pol)) as s:
        c = client.Client(s.host, s.port)
        img = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
        proprio = np.r_[0.1, 0.2, 0.3, 1.0, 0, 0, 0, 1, 0, 0.0, np.zeros(10)]
        pol.reseed(0)
        a = c.act([np.flip(img, (0, 1)), img], "put the bowl on the plate", proprio, 3)
        assert a.shape == (30, 20) and np.all(np.isfinite(a))
        pol.reseed(0)
        want = pol.predict(
            {
                "images": [np.flip(img, (0, 1)), img],
                "instruction": "put the bowl on the plate",
                "proprio": proprio,
                "domain": 3,
            }
        )
        np.testing.assert_allclose(a, want, atol=1e-6)
        assert os.path.isfile(os.path.join(out, "assets", "tokenizer", "tokenizer.json"))
