"""Parity with `transformers`' native Florence-2 (fp32, eval): DaViT per stage, projected image tokens, BART encoder.

The torch model is built offline from config dicts with random weights, its state dict is ported through the
converter's LeRobot-layout rules (native key names under `model.vlm.`), and both sides run the same inputs at
224x224 and at a non-square size. Needs the `parity` extra (torch==2.13.0, transformers>=5.4,<5.6).
"""

import functools
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="parity tests need the 'parity' extra: pip install -e '.[parity]'")
transformers = pytest.importorskip(
    "transformers", minversion="5.4", reason="parity tests need transformers>=5.4 (native Florence-2)"
)

import jax
import jax.numpy as jnp
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import convert, xla_compile
from xvla_jax.models import action_space, flow, weights, xvla
from xvla_jax.models import config as _config
from xvla_jax.models.florence import config as fconfig
from xvla_jax.models.florence import encoder as fenc
from xvla_jax.peers import torch_xvla

pytestmark = pytest.mark.parity
# The code users' programs get (the project's CPU options and XLA:CPU's default fusion emitters), not the suite's
# faster test code generation (tests/conftest.py): against the reference is where a code-generation error shows.
jit = functools.partial(jax.jit, compiler_options={**xla_compile.CPU_OPTIONS, "xla_cpu_use_fusion_emitters": True})
ATOL = 1e-4
TEXT_LEN = 12

VISION = dict(
    embed_dim=[16, 32, 48, 64],
    depths=[1, 1, 2, 1],
    num_heads=[2, 2, 4, 4],
    num_groups=[2, 4, 4, 8],
    window_size=12,
    projection_dim=32,
    drop_path_rate=0.1,
    max_position_embeddings=50,
    max_temporal_embeddings=100,
)
TEXT = dict(
    model_type="bart",
    vocab_size=300,
    d_model=32,
    encoder_layers=2,
    decoder_layers=1,
    encoder_attention_heads=4,
    decoder_attention_heads=4,
    encoder_ffn_dim=64,
    decoder_ffn_dim=64,
    max_position_embeddings=128,
    dropout=0.1,
    attention_dropout=0.1,
    activation_dropout=0.1,
    activation_function="gelu",
    scale_embedding=False,
)


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    torch.set_num_threads(2)
    cfg = transformers.Florence2Config(vision_config=dict(VISION), text_config=dict(TEXT))
    tm = transformers.Florence2Model(cfg).eval()
    with torch.no_grad():  # perturb everything so that a swapped weight/bias or scale/shift cannot hide
        for name, p in tm.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn_like(p))
            elif name.endswith("bias"):
                p.copy_(0.05 * torch.randn_like(p))
    # The converter's LeRobot layout: XVLAModel.vlm = Florence2Model without the text decoder, prefix "model.vlm.".
    sd = {
        f"model.vlm.{k}": v.detach().numpy()
        for k, v in tm.state_dict().items()
        if not k.startswith("language_model.decoder.")
    }
    fields = fconfig.from_hf_florence_config(
        {"vision_config": cfg.vision_config.to_dict(), "text_config": cfg.text_config.to_dict()}
    )
    fcfg = fconfig.config_from_dict(fields)
    assert fcfg.embed_dim == (16, 32, 48, 64) and fcfg.max_position_embeddings == 128 and fcfg.window_size == 12
    with nnx.use_eager_sharding(False):
        abstract = nnx.eval_shape(lambda: fenc.Encoder(fcfg, image_size=224, text_len=TEXT_LEN, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    shapes = weights.param_shapes(nnx.to_pure_dict(state))
    rules = weights.florence_rules(fcfg, "lerobot", "model.vlm.")
    mm = "model.vlm.multi_modal_projector."
    params = weights.to_params(sd, rules, shapes, ignore={f"{mm}visual_temporal_embed.pos_idx_to_embed": (None, 64)})
    nnx.replace_by_pure_dict(state, jax.tree.map(jnp.asarray, params))
    return tm, nnx.merge(graphdef, state)


def test_these_tests_compile_with_the_fusion_emitters_users_get():
    """The suite's XLA_FLAGS pick the LLVM-IR fusion emitters (conftest); this module's `jit` must override them. A
    scatter shows which: a while loop with the LLVM-IR emitters, fused kernels only with XLA's default ones."""
    f = lambda x, i: x.at[i].add(1.0)
    args = (jnp.ones((64, 32)), jnp.arange(8))
    if "--xla_cpu_use_fusion_emitters=false" in os.environ.get("XLA_FLAGS", ""):
        assert " while(" in jax.jit(f).lower(*args).compile().as_text()
    assert " while(" not in jit(f).lower(*args).compile().as_text()


@pytest.fixture(scope="module")
def run_jax():
    @jit
    def run(enc, img, ids):
        _, stages = enc.vision(img, return_stages=True)
        return stages, enc.image_features(img), enc.encode(img, ids, jnp.ones((img.shape[0],), bool))

    return run


@pytest.mark.parametrize("hw", [(224, 224), (192, 256)])
def test_florence2_matches_transformers(models, run_jax, hw):
    tm, enc = models
    h, w = hw
    r = np.random.default_rng(h)
    pix = r.standard_normal((2, 3, h, w)).astype(np.float32)
    ids = r.integers(0, TEXT["vocab_size"], (2, TEXT_LEN)).astype(np.int64)
    with torch.no_grad():
        x = torch.from_numpy(pix)
        ref_stages = []
        for conv, block in zip(tm.vision_tower.convs, tm.vision_tower.blocks):
            x = conv(x)
            for layer in block:
                x = layer(x)
            ref_stages.append(x.permute(0, 2, 3, 1).numpy())
        ref_img = tm.get_image_features(torch.from_numpy(pix)).pooler_output
        embeds = torch.cat([ref_img, tm.get_input_embeddings()(torch.from_numpy(ids))], dim=1)
        ref_enc = tm.language_model.encoder(
            inputs_embeds=embeds, attention_mask=torch.ones(embeds.shape[:2], dtype=torch.long)
        )[0]
    stages, img, out = run_jax(enc, jnp.asarray(pix.transpose(0, 2, 3, 1)), jnp.asarray(ids, jnp.int32))
    grids = fconfig.stage_grids(enc.cfg, hw)
    print(
        hw,
        "max abs diff: stages",
        [float(np.abs(np.asarray(g) - r).max()) for g, r in zip(stages, ref_stages)],
        "image",
        float(np.abs(np.asarray(img) - ref_img.numpy()).max()),
        "bart",
        float(np.abs(np.asarray(out) - ref_enc.numpy()).max()),
    )
    for i, (got, ref) in enumerate(zip(stages, ref_stages)):
        assert got.shape == ref.shape == (2, *grids[i], VISION["embed_dim"][i])
        np.testing.assert_allclose(np.asarray(got), ref, atol=ATOL, rtol=0, err_msg=f"DaViT stage {i} at {hw}")
    n = fconfig.tokens_per_image(enc.cfg, hw)
    assert img.shape == tuple(ref_img.shape) == (2, n, 32)
    np.testing.assert_allclose(np.asarray(img), ref_img.numpy(), atol=ATOL, rtol=0, err_msg=f"image tokens {hw}")
    assert out.shape == tuple(ref_enc.shape) == (2, n + TEXT_LEN, 32)
    np.testing.assert_allclose(np.asarray(out), ref_enc.numpy(), atol=ATOL, rtol=0, err_msg=f"BART encoder {hw}")


def test_temporal_buffer_matches_our_constant(models):
    tm, _ = models
    buf = tm.multi_modal_projector.visual_temporal_embed.pos_idx_to_embed.numpy()
    np.testing.assert_allclose(buf, weights.temporal_table(*buf.shape), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(fenc.temporal_embedding(buf.shape[1])), buf[0])


def test_drop_path_rates_match(models):
    tm, enc = models
    ours = fconfig.drop_path_rates(enc.cfg)
    for i, block in enumerate(tm.vision_tower.blocks):
        for j, unit in enumerate(block):
            for k, sub in enumerate((unit.spatial_block, unit.channel_block)):
                ref = getattr(sub.drop_path1, "drop_prob", 0.0)
                assert ours[i][j][k] == pytest.approx(ref, abs=1e-7), (i, j, k)


# -- the whole policy: native Florence-2 + the PyTorch SoftPromptedTransformer of `xvla_jax.peers.torch_xvla` ----


def _our_policy(cfg, params) -> xvla.XVLA:
    graphdef, state = nnx.split(xvla.abstract(cfg))
    nnx.replace_by_pure_dict(state, jax.tree.map(jnp.asarray, params))
    return nnx.merge(graphdef, state)


def _policy_inputs(r: np.random.Generator, mask, domain, vocab_size: int, num_actions: int):
    """Random 2-view 64 px uint8 images, text ids, proprio and noise for `len(domain)` samples, and their Observation."""
    b = len(domain)
    images = r.integers(0, 256, (b, 2, 64, 64, 3), dtype=np.uint8)
    ids = r.integers(0, vocab_size, (b, TEXT_LEN)).astype(np.int32)
    proprio = r.standard_normal((b, 20)).astype(np.float32)
    noise = r.standard_normal((b, num_actions, 20)).astype(np.float32)
    obs = _batch.Observation(
        images=jnp.asarray(images),
        image_mask=jnp.asarray(mask),
        text_ids=jnp.asarray(ids),
        proprio=jnp.asarray(proprio),
        domain_id=jnp.asarray(domain),
    )
    return images, ids, proprio, noise, obs


def _loss_case(r: np.random.Generator, cfg, t):
    """A 3-sample, 2-view ee6d training case (one aux view masked): torch inputs, our Observation, and our loss."""
    tc = cfg.transformer
    mask, domain = np.array([[True, True], [True, False], [True, True]]), np.array([0, 3, 1], np.int32)
    images, ids, proprio, noise, obs = _policy_inputs(r, mask, domain, 1024, tc.num_actions)
    actions = r.standard_normal((len(domain), tc.num_actions, 20)).astype(np.float32)
    actions[..., [9, 19]] = r.integers(0, 2, (len(domain), tc.num_actions, 2))
    torch_args = [torch.from_numpy(a) for a in (images, mask, ids, proprio, domain, actions, t, noise)]

    def our_loss(m):
        x_t = flow.interpolate(jnp.asarray(actions), jnp.asarray(noise), jnp.asarray(t))
        vl, aux = m.encode_observation(obs)
        pred = m.denoise(obs, vl, aux, x_t, jnp.asarray(t))
        return jnp.mean(action_space.loss("ee6d", pred, jnp.asarray(actions), None, real_dim=20)[0])

    return torch_args, obs, noise, our_loss


def test_whole_policy_matches_torch_after_conversion(models):
    """LeRobot-layout state dict (native Florence-2 + transformer) → converter → XVLA.sample_actions == torch."""
    tm, enc = models
    fields = {k: (list(v) if isinstance(v, tuple) else v) for k, v in enc.cfg.to_dict().items()}
    cfg = _config.variant(
        "tiny", encoder={"kind": "florence2", **fields}, image_size=64, text_len=TEXT_LEN, num_views=2
    )
    torch.manual_seed(1)
    tt = torch_xvla.SoftPromptedTransformer(cfg.transformer).eval()
    torch_xvla.perturb(tt)
    sd = {
        f"model.vlm.{k}": v.numpy() for k, v in tm.state_dict().items() if not k.startswith("language_model.decoder.")
    }
    sd.update({f"model.transformer.{k}": v.detach().numpy() for k, v in tt.state_dict().items()})
    params, how = convert.convert_tensors(sd, cfg)
    assert how == {"layout": "lerobot", "prefix": "model."}
    model = _our_policy(cfg, params)
    b, tc = 2, cfg.transformer
    mask, domain = np.array([[True, True], [True, False]]), np.array([3, 1], np.int32)
    images, ids, proprio, noise, obs = _policy_inputs(
        np.random.default_rng(7), mask, domain, TEXT["vocab_size"], tc.num_actions
    )
    got = jit(lambda m, o, x: m.sample_actions(jax.random.key(0), o, num_steps=2, noise=x))(model, obs, noise)

    with torch.no_grad():  # LeRobot XVLAModel.forward_vlm + generate_actions, ee6d pre/post-processing
        mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
        pix = torch.from_numpy(((images / 255.0 - mean) / std).astype(np.float32)).permute(0, 1, 4, 2, 3)
        feats = tm.get_image_features(pix.flatten(0, 1)).pooler_output
        feats = feats * torch.from_numpy(mask.reshape(-1, 1, 1).astype(np.float32))
        feats = feats.view(b, 2, *feats.shape[1:])
        merged = torch.cat([feats[:, 0], tm.get_input_embeddings()(torch.from_numpy(ids).long())], 1)
        vl = tm.language_model.encoder(inputs_embeds=merged, attention_mask=torch.ones(merged.shape[:2]).long())[0]
        aux = feats[:, 1:].reshape(b, -1, feats.shape[-1])
        x1, a_hat = torch.from_numpy(noise), torch.zeros(b, tc.num_actions, 20)
        prop = torch.from_numpy(proprio).clone()
        prop[:, [9, 19]] = 0
        for i in (2, 1):
            t = torch.full((b,), i / 2)
            x_t = x1 * t[:, None, None] + a_hat * (1 - t[:, None, None])
            x_t[..., [9, 19]] = 0
            a_hat = tt(torch.from_numpy(domain).long(), vl, aux, x_t, prop, t)
        a_hat[..., [9, 19]] = torch.sigmoid(a_hat[..., [9, 19]])
    print("whole policy max abs diff", float(np.abs(np.asarray(got) - a_hat.numpy()).max()))
    np.testing.assert_allclose(np.asarray(got), a_hat.numpy(), atol=ATOL, rtol=0)


@pytest.mark.slow  # ~11 s
def test_reference_policy_matches_ours_in_train_loss_and_sampling():
    """`peers.torch_xvla.build` (what benchmarks/peer_speed.py times) holds the same policy: loss and chunks agree."""
    enc = dict(
        kind="florence2",
        size="tiny",
        window_size=4,
        dropout=0.1,
        attention_dropout=0.1,
        activation_dropout=0.1,
        drop_path_rate=0.1,
    )
    cfg = _config.variant("tiny", encoder=enc, image_size=64, text_len=TEXT_LEN, num_views=2)
    tm, params = torch_xvla.build(cfg, seed=3)
    tm.eval()
    model = _our_policy(cfg, params)
    targs, obs, noise, our_loss = _loss_case(np.random.default_rng(5), cfg, np.array([0.1, 0.5, 0.9], np.float32))
    with torch.no_grad():
        ref_loss = float(tm.compute_loss(*targs))
    ref = tm.sample_actions(*targs[:5], targs[-1], num_steps=3).numpy()

    got_loss = float(jit(our_loss)(model))
    got = jit(lambda m, o, x: m.sample_actions(jax.random.key(0), o, num_steps=3, noise=x))(model, obs, noise)
    assert got_loss == pytest.approx(ref_loss, rel=1e-5)
    np.testing.assert_allclose(np.asarray(got), ref, atol=ATOL, rtol=0)


def test_whole_policy_gradients_match_torch():
    """d(loss)/d(every parameter) agrees with torch autograd (eval mode), mapped through the same converter rules.

    Guards the hand-written backwards (dense, LayerNorm, erf GELU, the depthwise conv's CPU form): the loss
    matching torch says nothing about them. The converter's rules are re-layouts only (transposes, splits), so
    they map torch's `.grad` tensors onto our parameter tree exactly as they map the weights.
    """
    enc = dict(kind="florence2", size="tiny", window_size=4)
    cfg = _config.variant("tiny", encoder=enc, image_size=64, text_len=TEXT_LEN, num_views=2)
    tm, params = torch_xvla.build(cfg, seed=4)
    tm.eval()
    targs, _, _, our_loss = _loss_case(np.random.default_rng(6), cfg, np.array([0.2, 0.6, 0.95], np.float32))
    tm.zero_grad(set_to_none=False)
    tm.compute_loss(*targs).backward()
    # keep_vars: tied names (BART's shared / embed_tokens) both hold the one Parameter, hence its one gradient
    held = {f"model.vlm.{k}": v for k, v in tm.vlm.state_dict(keep_vars=True).items()}
    held.update({f"model.transformer.{k}": v for k, v in tm.transformer.state_dict(keep_vars=True).items()})
    tensors = torch_xvla.state_dict_numpy(tm)  # buffers keep their values; every parameter gets its gradient
    for k in tensors:
        if isinstance(held.get(k), torch.nn.Parameter):
            g = held[k].grad
            tensors[k] = np.zeros_like(tensors[k]) if g is None else g.detach().numpy()
    ref, _ = weights.convert_tensors(tensors, cfg)

    graphdef, _ = nnx.split(xvla.abstract(cfg))
    got = jit(jax.grad(lambda p: our_loss(nnx.merge(graphdef, nnx.State(p)))))(jax.tree.map(jnp.asarray, params))
    flat_ref = dict(jax.tree_util.tree_flatten_with_path(ref)[0])
    checked = 0
    for path, g in jax.tree_util.tree_flatten_with_path(got)[0]:
        want = np.asarray(flat_ref[path])
        scale = max(float(np.abs(want).max()), 1e-6)
        np.testing.assert_allclose(np.asarray(g) / scale, want / scale, atol=2e-4, err_msg=jax.tree_util.keystr(path))
        checked += 1
    assert checked == len(jax.tree.leaves(params))
