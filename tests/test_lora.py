"""Parameter-level LoRA: targets, zero-init equivalence, frozen base, adapters-only checkpoints, merge."""

import jax
import numpy as np
import pytest
from training_fixtures import make_setup, micro_config

from xvla_jax import checkpoint, loading, lora
from xvla_jax.training import fake_data, state, step


def _specs(cfg):
    return state.model_abstract(cfg)[2]


def test_targets_cover_linear_kernels_only():
    cfg = micro_config()
    _, shapes, specs = state.model_abstract(cfg)
    tg = lora.targets(shapes, specs, lora.LoraConfig())
    assert "transformer.blocks.blocks.attn.qkv_kernel" in tg
    assert tg["transformer.blocks.blocks.attn.qkv_kernel"] == (1, 1, 32, 3 * 32)  # [L, d, 3, n, h] → d × 3nh
    assert tg["transformer.blocks.blocks.attn.out_kernel"] == (1, 2, 32, 32)  # [L, n, h, d] → nh × d
    assert "encoder.patch_embed.kernel" in tg and "transformer.vlm_proj.kernel" in tg
    assert not any(k.startswith(("transformer.action_", "transformer.soft_prompts")) for k in tg)
    assert "encoder.token_embed" not in tg and "transformer.pos_emb" not in tg


def test_lora_with_zero_b_is_the_base_and_merge_adds_the_scaled_product():
    cfg = micro_config()
    s = make_setup(cfg)
    base = jax.device_get(state.init_model_params(s, 0))
    lc = lora.LoraConfig(rank=4, alpha=8.0)
    tr, fr = lora.to_trainable(base, lc, _specs(cfg), seed=0)
    merged = lora.merge(tr, fr, scale=lc.scale)
    for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(merged)):
        np.testing.assert_array_equal(a, np.asarray(b))
    ab = tr["lora"]["transformer"]["vlm_proj"]["kernel"]
    ab["b"] = np.ones_like(ab["b"])
    merged = lora.merge(tr, fr, scale=lc.scale)
    want = base["transformer"]["vlm_proj"]["kernel"] + 2.0 * ab["a"] @ ab["b"]
    np.testing.assert_allclose(merged["transformer"]["vlm_proj"]["kernel"], want, rtol=1e-6)


@pytest.fixture(scope="module")
def lora_run():
    cfg = micro_config()
    lc = lora.LoraConfig()
    specs = _specs(cfg)
    s = make_setup(cfg, (1, 2, 1), split=lora.make_split(lc, specs), lr=1e-2)
    base = state.init_model_params(s, 0)
    host_base = jax.device_get(base)
    st = state.create(s, base, 0, to_trainable=lambda p: lora.to_trainable(jax.device_get(p), lc, specs))
    fn = step.compile_train_step(s, 8)
    it = fake_data.FakeIterator(cfg, 8)
    for _ in range(2):
        st, m = fn(st, step.put_batch(s, next(it)), step.total_steps_input(s))
    return s, st, host_base, float(m["loss"])


def test_lora_trains_adapters_and_full_modules_only(lora_run):
    s, st, base, loss = lora_run
    assert np.isfinite(loss)
    fr = jax.device_get(st.frozen)
    np.testing.assert_array_equal(
        fr["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"],
        base["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"],
    )
    tr = jax.device_get(st.params)
    assert np.abs(tr["lora"]["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]["b"]).max() > 0
    assert (
        np.abs(tr["model"]["transformer"]["soft_prompts"]["table"] - base["transformer"]["soft_prompts"]["table"]).max()
        > 0
    )
    n = lora.count(tr)
    total = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(base))
    assert 0 < n["lora"] + n["full_modules"] < total
    merged = jax.device_get(state.model_params(s, st))
    assert (
        np.abs(
            merged["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
            - base["transformer"]["blocks"]["blocks"]["mlp"]["fc1"]["kernel"]
        ).max()
        > 0
    )


def test_adapters_only_checkpoint_merges_with_base(lora_run, tmp_path):
    s, st, base, _ = lora_run
    model = s.model_cfg.to_dict()
    checkpoint.save_inference(str(tmp_path / "base"), 0, base, {"source": "convert", "model": model})
    meta = {
        "model": model,
        "lora": {
            "rank": 8,
            "alpha": 16.0,
            "adapters_only": True,
            "base": {"workdir": str(tmp_path / "base"), "step": 0},
        },
    }
    checkpoint.save_inference(str(tmp_path / "ad"), 2, lora.adapter_params(st.params), meta)
    adapters, _ = checkpoint.restore_params(str(tmp_path / "ad"))  # storage returns the item as saved
    assert set(adapters) == {"lora", "model"}
    merged = loading.load(str(tmp_path / "ad")).params  # the model's params: merged with the recorded base
    want = jax.device_get(state.model_params(s, st))
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(merged)):
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-7)
    # with target shardings (what eval/serving pass) the merged params land in them
    placed = loading.load(str(tmp_path / "ad"), place=lambda *_: s).params
    k = placed["transformer"]["vlm_proj"]["kernel"]
    assert k.sharding == s.model_param_shardings["transformer"]["vlm_proj"]["kernel"]
