"""Converter: HF X-VLA state dicts (official + LeRobot layouts) ↔ our params, CLI round trip, clear refusals."""

import json
import os

import numpy as np
import pytest
import safetensors.numpy
from flax import nnx

from xvla_jax import checkpoint, convert
from xvla_jax.models import config as _config
from xvla_jax.models import hf_config, weights, xvla
from xvla_jax.models.florence import config as fconfig

TINY_FLORENCE = {"kind": "florence2", "size": "tiny"}


@pytest.fixture(scope="module")
def cfg():
    return _config.variant("tiny", encoder=TINY_FLORENCE)


@pytest.fixture(scope="module")
def params(cfg):
    """Random params of the right shapes (numpy, no JAX init compile)."""
    abstract = nnx.to_pure_dict(nnx.state(xvla.abstract(cfg), nnx.Param))
    rng = np.random.default_rng(0)
    flat = {k: rng.standard_normal(v.shape).astype(np.float32) for k, v in weights.flatten(abstract).items()}
    return weights.unflatten(flat)


def _shapes(cfg):
    return weights.param_shapes(nnx.to_pure_dict(nnx.state(xvla.abstract(cfg), nnx.Param)))


def _official_extras(cfg, tensors):
    """Buffers a real official checkpoint also stores (unused by the port)."""
    f = weights.florence_config(cfg)
    tensors["vlm.visual_temporal_embed.pos_idx_to_embed"] = weights.temporal_table(100, f.vision_dim)
    tensors["vlm.language_model.final_logits_bias"] = np.zeros((1, f.vocab_size), np.float32)
    return tensors


def _assert_same(a, b):
    fa, fb = weights.flatten(a), weights.flatten(b)
    assert sorted(fa) == sorted(fb)
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=".".join(k))


def test_rules_cover_every_parameter_exactly_once():
    for name, enc in (("0.9b", None), ("tiny", TINY_FLORENCE)):
        c = _config.variant(name) if enc is None else _config.variant(name, encoder=enc)
        shapes = _shapes(c)
        for layout in weights.LAYOUTS:
            rules = weights.xvla_rules(c, layout)
            weights.check_rules(rules, shapes)  # raises on gaps, overlaps or size mismatches
            assert len({r.src for r in rules}) == len(rules)
    # the released checkpoints' key names and torch shapes at 0.9b
    by_src = {r.src: r for r in weights.xvla_rules(_config.variant("0.9b"), "official")}
    assert by_src["transformer.blocks.23.attn.qkv.weight"].torch_shape == (3072, 1024)
    assert by_src["transformer.action_encoder.fc.weight"].torch_shape == (30, 72 * 1024)
    assert by_src["transformer.action_decoder.fc.weight"].torch_shape == (30, 20480)
    assert by_src["transformer.soft_prompt_hub.weight"].torch_shape == (30, 32768)
    assert by_src["transformer.pos_emb"].torch_shape == (1, 512, 1024)
    assert by_src["vlm.image_projection"].torch_shape == (2048, 1024)
    assert by_src["vlm.image_pos_embed.row_embeddings.weight"].torch_shape == (50, 1024)
    assert by_src["vlm.language_model.model.encoder.embed_positions.weight"].torch_shape == (4098, 1024)
    assert by_src["vlm.vision_tower.blocks.2.8.channel_block.conv1.fn.dw.weight"].torch_shape == (1024, 1, 3, 3)
    assert by_src["vlm.vision_tower.blocks.0.0.spatial_block.window_attn.fn.qkv.weight"].torch_shape == (768, 256)
    assert by_src["vlm.vision_tower.convs.0.proj.weight"].torch_shape == (256, 3, 7, 7)
    assert by_src["vlm.vision_tower.convs.1.norm.weight"].torch_shape == (256,)  # pre-norm over C_in
    lr = {r.src for r in weights.xvla_rules(_config.variant("0.9b"), "lerobot")}
    assert "model.vlm.multi_modal_projector.image_projection.weight" in lr
    assert "model.vlm.vision_tower.blocks.2.8.spatial_block.norm1.weight" in lr


def test_transforms_follow_reference_conventions(cfg):
    """Linear `.T`, conv OIHW→HWIO, depthwise [C,1,3,3]→[3,3,1,C], qkv split (3, n, h), domain tables row-major."""
    shapes = _shapes(cfg)
    rng = np.random.default_rng(1)
    tensors = {
        r.src: rng.standard_normal(r.torch_shape).astype(np.float32) for r in weights.xvla_rules(cfg, "official")
    }
    p = weights.flatten(
        weights.to_params(
            _official_extras(cfg, dict(tensors)),
            weights.xvla_rules(cfg, "official"),
            shapes,
            ignore=weights.ignorable(cfg, "official"),
        )
    )
    w = tensors["transformer.blocks.1.attn.qkv.weight"]  # [3d, d], d = 32, 2 heads
    np.testing.assert_array_equal(
        p[("transformer", "blocks", "blocks", "attn", "qkv_kernel")][1], w.T.reshape(32, 3, 2, 16)
    )
    np.testing.assert_array_equal(
        p[("transformer", "blocks", "blocks", "mlp", "fc1", "kernel")][0],
        tensors["transformer.blocks.0.mlp.fc1.weight"].T,
    )
    conv = tensors["vlm.vision_tower.convs.0.proj.weight"]  # [16, 3, 7, 7]
    np.testing.assert_array_equal(p[("encoder", "vision", "embed0", "proj", "kernel")], conv.transpose(2, 3, 1, 0))
    dw = tensors["vlm.vision_tower.blocks.2.1.channel_block.conv2.fn.dw.weight"]  # [48, 1, 3, 3]
    np.testing.assert_array_equal(
        p[("encoder", "vision", "stage2", "blocks", "channel", "conv2", "kernel")][1], dw.transpose(2, 3, 1, 0)
    )
    k = cfg.transformer.num_domains
    fc = tensors["transformer.action_encoder.fc.weight"]
    np.testing.assert_array_equal(p[("transformer", "action_encoder", "kernel")], fc.reshape(k, 72, 32))
    np.testing.assert_array_equal(
        p[("transformer", "soft_prompts", "table")], tensors["transformer.soft_prompt_hub.weight"].reshape(k, 4, 32)
    )
    q = tensors["vlm.language_model.model.encoder.layers.1.self_attn.k_proj.weight"]
    np.testing.assert_array_equal(
        p[("encoder", "text", "layers", "blocks", "self_attn", "qkv_kernel")][1][:, 1], q.T.reshape(32, 2, 16)
    )
    np.testing.assert_array_equal(
        p[
            (
                "encoder",
                "image_projection",
            )
        ],
        tensors["vlm.image_projection"],
    )  # x @ P


@pytest.mark.parametrize("layout", weights.LAYOUTS)
def test_cli_conversion_reproduces_params_config_and_assets(tmp_path, cfg, params, layout):
    """Random params → inverse mapping → safetensors + config.json with HF names → convert → identical arrays."""
    rules = weights.xvla_rules(cfg, layout)
    tensors = weights.from_params(params, rules)
    if layout == "official":
        tensors = _official_extras(cfg, tensors)
    src = tmp_path / "hf"
    src.mkdir()
    safetensors.numpy.save_file(tensors, str(src / "model.safetensors"))
    (src / "config.json").write_text(json.dumps(hf_config.config_to_hf(cfg, layout)))
    (src / "tokenizer.json").write_text("{}")
    out = tmp_path / "work"
    args = ["--checkpoint", str(src), "--out", str(out)]
    if layout == "official":  # image size from the processor file, text length and views are not in config.json
        size = {"height": cfg.image_size, "width": cfg.image_size}
        (src / "preprocessor_config.json").write_text(json.dumps({"size": size, "resample": 3}))
        args += ["--text-len", str(cfg.text_len), "--num-views", str(cfg.num_views)]
    else:
        args += ["--image-size", str(cfg.image_size)]
    assert convert.main(args) == 0
    restored, meta = checkpoint.restore_params(str(out))
    _assert_same(params, restored)
    got = _config.XVLAConfig.from_dict(meta["model"])
    assert got.transformer == cfg.transformer
    assert got.replace(encoder=cfg.encoder) == cfg
    assert fconfig.config_from_dict({k: v for k, v in got.encoder.items() if k != "kind"}) == fconfig.config_from_dict(
        {"size": "tiny"}
    )
    assert meta["source"] == "convert" and meta["converted_from"]["layout"] == layout
    assert meta["tokenizer"] == "assets/tokenizer" and (out / "assets" / "tokenizer" / "tokenizer.json").is_file()
    assert ("preprocessor_config.json" in meta["converted_from"]["assets"]) == (layout == "official")
    assert meta["domains"]["libero"]["domain_id"] == 3 and all(d["domain_id"] < 4 for d in meta["domains"].values())
    # The restored tree loads into a fresh model of the converted config.
    model = xvla.abstract(got)
    state = nnx.state(model, nnx.Param)
    nnx.replace_by_pure_dict(state, restored)
    with pytest.raises(FileExistsError, match="already exists"):
        convert.main(args)


@pytest.mark.parametrize("tied", ["shared", "alts", "both"])
def test_tied_embeddings_stored_once_or_twice(cfg, params, tied):
    rules = weights.xvla_rules(cfg, "official")
    tensors = weights.from_params(params, rules, tied=tied)
    keys = {k for k in tensors if k.endswith(("shared.weight", "embed_tokens.weight"))}
    assert len(keys) == (2 if tied == "both" else 1)
    back = weights.to_params(tensors, rules, _shapes(cfg))
    _assert_same(params, back)


def test_tied_embeddings_that_differ_are_refused(cfg, params):
    rules = weights.xvla_rules(cfg, "official")
    tensors = weights.from_params(params, rules, tied="both")
    tensors["vlm.language_model.model.encoder.embed_tokens.weight"] = (
        tensors["vlm.language_model.model.encoder.embed_tokens.weight"] + 1.0
    )
    with pytest.raises(weights.ConversionError, match="tied tensors differ"):
        weights.to_params(tensors, rules, _shapes(cfg))


def test_errors_list_unmapped_missing_and_mismatched_keys(cfg, params):
    rules = weights.xvla_rules(cfg, "official")
    tensors = weights.from_params(params, rules)
    del tensors["transformer.blocks.1.mlp.fc2.bias"]
    del tensors["vlm.vision_tower.convs.2.norm.weight"]
    tensors["vlm.language_model.model.decoder.layers.0.fc1.weight"] = np.zeros((4, 4), np.float32)
    tensors["transformer.pos_emb"] = np.zeros((1, 64, 32), np.float32)
    tensors["vlm.language_model.final_logits_bias"] = np.zeros((1, 7), np.float32)
    with pytest.raises(weights.ConversionError) as e:
        weights.to_params(tensors, rules, _shapes(cfg), ignore=weights.ignorable(cfg, "official"), where="x.st")
    probs = e.value.problems
    assert len(probs) == 5, probs
    text = str(e.value)
    assert text.startswith("x.st: 5 problem(s)")
    assert "missing key transformer.blocks.1.mlp.fc2.bias (expected shape (32,))" in text
    assert "missing key vlm.vision_tower.convs.2.norm.weight" in text
    assert "unmapped key vlm.language_model.model.decoder.layers.0.fc1.weight (4, 4)" in text
    assert "shape mismatch transformer.pos_emb: checkpoint (1, 64, 32), model expects (1, 128, 32)" in text
    assert "shape mismatch vlm.language_model.final_logits_bias: checkpoint (1, 7), expected (1, 1024)" in text


def test_cli_lists_unmapped_and_missing_keys_and_writes_nothing(tmp_path, cfg, params, capsys):
    tensors = weights.from_params(params, weights.xvla_rules(cfg, "official"))
    tensors["vlm.extra_thing"] = np.zeros(3, np.float32)
    del tensors["transformer.norm.bias"]
    safetensors.numpy.save_file(tensors, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps(hf_config.config_to_hf(cfg, "official")))
    with pytest.raises(weights.ConversionError) as e:
        convert.main(
            [
                "--checkpoint",
                str(tmp_path / "model.safetensors"),
                "--out",
                str(tmp_path / "w"),
                "--image-size",
                "32",
                "--text-len",
                "16",
            ]
        )
    assert len(e.value.problems) == 2 and "unmapped key vlm.extra_thing (3,)" in str(e.value)
    assert "missing key transformer.norm.bias" in str(e.value)
    assert not (tmp_path / "w" / "checkpoints").exists()


def test_layout_is_told_by_key_names_and_a_wrong_temporal_table_is_refused(cfg, params):
    off = weights.from_params(params, weights.xvla_rules(cfg, "official"))
    lr = weights.from_params(params, weights.xvla_rules(cfg, "lerobot"))
    old_lr = weights.from_params(params, weights.xvla_rules(cfg, "official", prefix="model."))
    assert weights.detect_layout(off) == ("official", "")
    assert weights.detect_layout(lr) == ("lerobot", "model.")
    assert weights.detect_layout(old_lr) == ("official", "model.")
    back, how = convert.convert_tensors(old_lr, cfg, layout="official")  # forced layout keeps the keys' prefix
    assert how == {"layout": "official", "prefix": "model."}
    _assert_same(params, back)
    with pytest.raises(ValueError, match="cannot tell the checkpoint layout"):
        weights.detect_layout(["foo.bar"])
    off = _official_extras(cfg, off)
    off["vlm.visual_temporal_embed.pos_idx_to_embed"] = off["vlm.visual_temporal_embed.pos_idx_to_embed"] * 0
    with pytest.raises(weights.ConversionError, match="row 0 differs from the cosine table"):
        weights.to_params(
            off, weights.xvla_rules(cfg, "official"), _shapes(cfg), ignore=weights.ignorable(cfg, "official")
        )


def test_released_config_json_maps_to_the_0_9b_variant():
    """The X-VLA-0.9B config.json (vendored Florence format) → our 0.9b variant."""
    hf = {
        "model_type": "xvla",
        "hidden_size": 1024,
        "depth": 24,
        "num_heads": 16,
        "mlp_ratio": 4.0,
        "num_domains": 30,
        "len_soft_prompts": 32,
        "dim_time": 32,
        "max_len_seq": 512,
        "use_hetero_proj": False,
        "num_actions": 30,
        "action_mode": "ee6d",
        "florence_config": {
            "vision_config": {
                "model_type": "davit",
                "drop_path_rate": 0.1,
                "patch_size": [7, 3, 3, 3],
                "patch_stride": [4, 2, 2, 2],
                "patch_padding": [3, 1, 1, 1],
                "patch_prenorm": [False, True, True, True],
                "enable_checkpoint": False,
                "dim_embed": [256, 512, 1024, 2048],
                "num_heads": [8, 16, 32, 64],
                "num_groups": [8, 16, 32, 64],
                "depths": [1, 1, 9, 1],
                "window_size": 12,
                "projection_dim": 1024,
                "visual_temporal_embedding": {"type": "COSINE", "max_temporal_embeddings": 100},
                "image_pos_embed": {"type": "learned_abs_2d", "max_pos_embeddings": 50},
                "image_feature_source": ["spatial_avg_pool", "temporal_avg_pool"],
            },
            "text_config": {
                "vocab_size": 51289,
                "d_model": 1024,
                "encoder_layers": 12,
                "decoder_layers": 12,
                "encoder_attention_heads": 16,
                "encoder_ffn_dim": 4096,
                "activation_function": "gelu",
                "dropout": 0.1,
                "attention_dropout": 0.1,
                "activation_dropout": 0.1,
                "max_position_embeddings": 4096,
                "scale_embedding": False,
            },
        },
    }
    got = hf_config.config_from_hf(hf)
    ref = _config.variant("0.9b")
    assert got.transformer == ref.transformer and got.replace(encoder=ref.encoder) == ref
    assert weights.florence_config(got) == weights.florence_config(ref)
    lerobot = dict(hf, type="xvla", chunk_size=30, max_state_dim=20, tokenizer_max_length=50, num_image_views=2)
    del lerobot["num_actions"], lerobot["model_type"]
    got = hf_config.config_from_hf(lerobot)
    assert got.num_views == 2 and got.transformer == ref.transformer
    with pytest.raises(ValueError, match="action_mode='joint' is not implemented"):
        hf_config.config_from_hf(dict(hf, action_mode="joint"))
    with pytest.raises(ValueError, match="use_hetero_proj=True"):
        hf_config.config_from_hf(dict(hf, use_hetero_proj=True))
    top = json.loads(json.dumps(hf))  # the vendored Florence2Config may carry projection_dim on top only
    del top["florence_config"]["vision_config"]["projection_dim"]
    top["florence_config"]["projection_dim"] = 768
    with pytest.raises(ValueError, match="projection_dim=768 must equal d_model=1024"):
        hf_config.config_from_hf(top)
    bad = json.loads(json.dumps(hf))
    bad["florence_config"]["vision_config"]["image_feature_source"] = ["temporal_avg_pool"]
    with pytest.raises(ValueError, match="image_feature_source"):
        hf_config.config_from_hf(bad)


def test_bf16_safetensors_are_read(tmp_path):
    import ml_dtypes

    x = np.arange(6, dtype=np.float32).reshape(2, 3) / 4
    raw = x.astype(ml_dtypes.bfloat16).tobytes()
    header = json.dumps({"a": {"dtype": "BF16", "shape": [2, 3], "data_offsets": [0, len(raw)]}}).encode()
    header += b" " * (-len(header) % 8)
    path = tmp_path / "m.safetensors"
    path.write_bytes(len(header).to_bytes(8, "little") + header + raw)
    r = convert.SafetensorsReader([str(path)])
    assert r.shapes == {"a": (2, 3)} and list(r) == ["a"]
    np.testing.assert_array_equal(r["a"], x)
    assert os.path.basename(convert.resolve(str(path))[1][0]) == "m.safetensors"


def test_official_names_are_the_vendored_spelling_of_the_native_ones():
    """The vendored→native renames (as LeRobot's remapper documents them) turn every official rule into the LeRobot
    rule for the same parameter slot; the LeRobot names are checked against transformers in the parity test."""
    import re

    renames = [
        (r"vision_tower\.convs\.(\d+)\.proj\.", r"vision_tower.convs.\1.conv."),
        (r"\.conv([12])\.fn\.dw\.", r".conv\1."),
        (r"\.(window_attn|channel_attn)\.norm\.", ".norm1."),
        (r"\.(window_attn|channel_attn)\.fn\.", r".\1."),
        (r"\.ffn\.norm\.", ".norm2."),
        (r"\.ffn\.fn\.net\.", ".ffn."),
        (r"^vlm\.image_proj_norm\.", "vlm.multi_modal_projector.image_proj_norm."),
        (r"^vlm\.image_pos_embed\.", "vlm.multi_modal_projector.image_position_embed."),
        (r"^vlm\.language_model\.model\.", "vlm.language_model."),
        (r"^vlm\.image_projection$", "vlm.multi_modal_projector.image_projection.weight"),
    ]
    c = _config.variant("tiny", encoder=TINY_FLORENCE)
    native = {(r.dst, str(r.index)): r for r in weights.xvla_rules(c, "lerobot")}
    for r in weights.xvla_rules(c, "official"):
        name = r.src
        for pat, rep in renames:
            name = re.sub(pat, rep, name)
        n = native[(r.dst, str(r.index))]
        assert n.src == "model." + name, (r.src, n.src)
        transposed = r.src == "vlm.image_projection"
        assert n.torch_shape == (r.torch_shape[::-1] if transposed else r.torch_shape)
