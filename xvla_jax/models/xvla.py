"""XVLA: a VL encoder + the soft-prompted action transformer, trained by flow matching.

API in the style of openpi:
    loss, metrics = model.compute_loss(rng, batch, train=True)      # per-sample loss [b], metrics of [b]
    actions = model.sample_actions(rng, observation, num_steps=10)   # [b t a], gripper probabilities in ee6d

Images arrive as uint8 `[b v h w 3]` already resized (data pipeline / policy); the model scales them to [0, 1]
and applies ImageNet mean/std on device (the reference's CLIPImageProcessor). The VL encoder runs once per
`sample_actions` call, not once per denoising step.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from xvla_jax import batch as _batch
from xvla_jax import pytree
from xvla_jax.models import action_space, encoders, flow, layers
from xvla_jax.models import config as _config
from xvla_jax.models import transformer as _transformer

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def compute_dtype(cfg: _config.XVLAConfig):
    return jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32


def normalize_images(images: jax.Array, dtype=jnp.float32) -> jax.Array:
    """uint8 `[... h w 3]` → ImageNet-normalized float."""
    x = images.astype(jnp.float32) / 255.0
    x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
    return x.astype(dtype)


def pose_mask(action_mode: str, real_action_dim: int, dim: int) -> np.ndarray:
    """1 on the pose dims (ee6d: xyz + Rotate6D of both arms, not the grippers; auto: the real dims), else 0."""
    m = np.zeros(dim, np.float32)
    if action_mode == "ee6d":
        m[action_space.POS_IDX] = m[action_space.ROT_IDX] = 1.0
    else:
        m[:real_action_dim] = 1.0
    return m


class XVLA(nnx.Module):
    def __init__(self, cfg: _config.XVLAConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = compute_dtype(cfg)
        self.encoder = encoders.build(
            cfg.encoder,
            image_size=cfg.image_size,
            text_len=cfg.text_len,
            dtype=dtype,
            remat=cfg.transformer.remat,
            rngs=rngs,
        )
        if self.encoder.output_dim != cfg.transformer.vl_dim:
            raise ValueError(
                f"encoder emits {self.encoder.output_dim}-d tokens but transformer.vl_dim={cfg.transformer.vl_dim}"
            )
        # An encoder may hand the action tokens a per-sample state of every view beside the proprio (conv_text's
        # `keypoints_to_action`); the action encoder's input widens by it. 0 for every other encoder.
        self.action_state_dim = getattr(self.encoder, "action_state_dim", 0) * cfg.num_views
        tcfg = cfg.transformer
        if self.action_state_dim:
            tcfg = dataclasses.replace(tcfg, dim_proprio=tcfg.dim_proprio + self.action_state_dim)
        self.transformer = _transformer.SoftPromptedTransformer(tcfg, dtype=dtype, rngs=rngs)
        if cfg.residual_proprio:  # zero-init the offset head: the untrained model holds the current pose
            dec = self.transformer.action_decoder
            dec.kernel[...] = jnp.zeros(dec.kernel.shape, jnp.float32)
        self.dtype = dtype

    # -- shared pieces --
    def _check(self, obs: _batch.Observation) -> None:
        cfg = self.cfg
        exp = (cfg.num_views, cfg.image_size, cfg.image_size, 3)
        if tuple(obs.images.shape[1:]) != exp:
            raise ValueError(
                f"observation.images has shape {tuple(obs.images.shape)}, expected (b, {exp[0]}, "
                f"{exp[1]}, {exp[2]}, 3) (model.num_views, model.image_size)"
            )
        if obs.text_ids.shape[1] != cfg.text_len:
            raise ValueError(
                f"observation.text_ids has length {obs.text_ids.shape[1]}, expected model.text_len={cfg.text_len}"
            )
        if obs.proprio.shape[-1] != cfg.transformer.dim_proprio:
            raise ValueError(
                f"observation.proprio has dim {obs.proprio.shape[-1]}, expected {cfg.transformer.dim_proprio}"
            )

    def encode_observation(self, obs: _batch.Observation, *, train: bool = False, rng=None, with_state=False):
        """→ (vlm_features `[b s d]`, aux tokens `[b s_aux d]`), and with `with_state` the encoder's state for
        the action tokens `[b action_state_dim]` (None when the encoder gives none) as a third item."""
        self._check(obs)
        r1, r2 = layers.split_rng(rng, 2)
        images = normalize_images(obs.images, self.dtype)
        mask = obs.image_mask.astype(bool)
        state = None
        if self.action_state_dim:
            vl, state = self.encoder.encode_with_state(images[:, 0], obs.text_ids, mask[:, 0], train=train, rng=r1)
        else:
            vl = self.encoder.encode(images[:, 0], obs.text_ids, mask[:, 0], train=train, rng=r1)
        if self.cfg.num_views > 1 and self.action_state_dim:
            aux, aux_state = self.encoder.encode_aux_with_state(images[:, 1:], mask[:, 1:], train=train, rng=r2)
            state = jnp.concatenate([state, aux_state], axis=-1)
        elif self.cfg.num_views > 1:
            aux = self.encoder.encode_aux(images[:, 1:], mask[:, 1:], train=train, rng=r2)
        else:
            aux = jnp.zeros((images.shape[0], 0, self.encoder.output_dim), vl.dtype)
        return (vl, aux, state) if with_state else (vl, aux)

    def denoise(
        self, obs: _batch.Observation, vl, aux, x_t, t, *, state=None, train: bool = False, rng=None
    ) -> jax.Array:
        """One network evaluation: Â = f(x_t, t | observation); `state`: the encoder's action-token state."""
        noisy, proprio = action_space.preprocess(self.cfg.action_mode, x_t, obs.proprio.astype(jnp.float32))
        if self.action_state_dim:
            if state is None or state.shape[-1] != self.action_state_dim:
                got = None if state is None else tuple(state.shape)
                raise ValueError(
                    f"denoise: the encoder feeds the action tokens a [b {self.action_state_dim}] state "
                    f"(encode_observation(..., with_state=True)); got {got}"
                )
            proprio = jnp.concatenate([proprio, state.astype(jnp.float32)], axis=-1)
        out = self.transformer(
            domain_id=obs.domain_id,
            vlm_features=vl,
            aux_visual_inputs=aux,
            noisy_action=noisy,
            proprio=proprio,
            t=t,
            train=train,
            rng=rng,
        )
        if self.cfg.residual_proprio:  # Â = current pose + predicted offset on the pose dims
            mask = pose_mask(self.cfg.action_mode, self.cfg.real_action_dim, out.shape[-1])
            out = out + obs.proprio.astype(jnp.float32)[:, None, :] * mask
        return out

    # -- public API --
    def compute_loss(self, rng: jax.Array, batch: _batch.Batch, *, train: bool = True):
        """Flow-matching loss per sample `[b]` and a dict of per-sample loss parts."""
        with layers.unrolled_stacks(self.cfg.transformer.unroll_layers):
            return self._compute_loss(rng, batch, train=train)

    def _compute_loss(self, rng: jax.Array, batch: _batch.Batch, *, train: bool):
        obs = batch.observation
        r_t, r_noise, r_enc, r_tf = jax.random.split(rng, 4)
        vl, aux, state = self.encode_observation(obs, train=train, rng=r_enc if train else None, with_state=True)
        k = self.cfg.flow_draws  # > 1: k (noise, t) draws per encoded sample, sample-major (training/recipe option)
        rep = (lambda x: x) if k == 1 else (lambda x: None if x is None else jnp.repeat(x, k, axis=0))
        obs, vl, aux, state = jax.tree.map(rep, obs), rep(vl), jax.tree.map(rep, aux), rep(state)
        actions, mask = rep(batch.actions.astype(jnp.float32)), rep(batch.action_mask)
        b = actions.shape[0]
        t = flow.shift_time(flow.stratified_time(r_t, b), self.cfg.flow_time_shift)
        noise = jax.random.normal(r_noise, actions.shape, jnp.float32)
        x_t = flow.interpolate(actions, noise, t)
        pred = self.denoise(obs, vl, aux, x_t, t, state=state, train=train, rng=r_tf if train else None)
        loss, parts = action_space.loss(self.cfg.action_mode, pred, actions, mask, real_dim=self.cfg.real_action_dim)
        if k > 1:  # per sample: the mean over its draws
            loss, parts = jax.tree.map(lambda x: x.reshape(-1, k, *x.shape[1:]).mean(1), (loss, parts))
        return loss, parts

    def sample_actions(
        self, rng: jax.Array, obs: _batch.Observation, *, num_steps: int = 10, noise: jax.Array | None = None
    ) -> jax.Array:
        """Sampled chunk `[b t a]` (gripper channels as probabilities in ee6d mode)."""
        tc = self.cfg.transformer
        if noise is None:
            noise = jax.random.normal(rng, (obs.batch_size, tc.num_actions, tc.dim_action), jnp.float32)
        vl, aux, state = self.encode_observation(obs, train=False, with_state=True)
        denoise = lambda x_t, t: self.denoise(obs, vl, aux, x_t, t, state=state, train=False)
        with layers.layers_sliced_once(self.transformer):  # no per-step copies of the layer weights
            out = flow.sample(denoise, noise, num_steps, self.cfg.flow_time_shift)
        return action_space.postprocess(self.cfg.action_mode, out)


def create(cfg: _config.XVLAConfig, seed: int = 0) -> XVLA:
    """A concrete model on the default device (sharded placement is the training code's job)."""
    with nnx.use_eager_sharding(False):
        return XVLA(cfg, rngs=nnx.Rngs(seed))


def abstract(cfg: _config.XVLAConfig) -> XVLA:
    """The model with `ShapeDtypeStruct` leaves: shapes and metadata, no memory. A fresh module each call, of one
    trace per config (`_abstract_parts`)."""
    return nnx.merge(*_abstract_parts(cfg), copy=True)  # copy: callers may set the Variables of theirs


@functools.lru_cache(maxsize=8)
def _abstract_parts(cfg: _config.XVLAConfig) -> tuple[nnx.GraphDef, nnx.State]:
    # Tracing the constructor takes 0.2 s (tiny) to 0.6 s (0.9B), and start-up asks for it several times (the
    # converter, the train state, parameter counts, the fine-tuning init), the tests many more.
    with nnx.use_eager_sharding(False):
        return nnx.split(nnx.eval_shape(lambda: XVLA(cfg, rngs=nnx.Rngs(0))))


def param_counts(model: nnx.Module, depth: int = 2) -> dict[str, int]:
    """Parameter counts by module path prefix (up to `depth` levels) plus "total"."""
    import numpy as np

    counts: dict[str, int] = {}
    total = 0
    for path, leaf in jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.Param)):
        keys = [k for k in pytree.path_keys(path) if k != "value"]
        n = int(np.prod(leaf.shape))
        total += n
        for d in range(1, min(depth, len(keys)) + 1):
            name = ".".join(keys[:d])
            counts[name] = counts.get(name, 0) + n
    counts["total"] = total
    return counts
