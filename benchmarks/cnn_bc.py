"""Baseline: a plain image-CNN behaviour-cloning policy in JAX, trained on the same RLDS demos, scored by the same eval.

    python benchmarks/cnn_bc.py --data DATA_DIR --workdir W --minutes 15 --episodes 50 --size 64 --exec 4 --json
    python benchmarks/cnn_bc.py --data DATA_DIR --workdir W --eval-only --size 64 --executor ensemble --exec 1 --json
    python benchmarks/cnn_bc.py --data DATA_DIR ... --views all   # every camera of the demos, one tower each

Same inputs as the X-VLA policy (the main camera resized by `xvla_jax.data.images`, the domain's normalized
proprio, the instruction's token ids from the same auto-built word-level tokenizer) and the same targets (the
normalized action chunk of `chunk` steps, padded steps masked) from the same Grain pipeline. The network: 4 conv
layers (32-32-64-64 channels, stride 2, GroupNorm, ReLU) -> spatial softmax keypoints, concatenated with the
proprio and a mean-of-token-embeddings instruction vector -> MLP (256, 256) -> chunk x action dim; MSE, AdamW,
random-shift augmentation (pad 4 px, random crop). `--views all` gives it every camera the demos recorded
(robomimic's layout: a conv tower per camera, the keypoints of all of them concatenated); the default is the
main camera alone, the plain baseline. Trains for a wall-clock budget, then runs
`xvla_jax.sim.eval.run_episodes` on seeds 10000+ with the flags of `python -m xvla_jax.sim.eval` (`--size`,
`--exec`, `--executor`: score an X-VLA checkpoint with the same ones). The trained weights are kept in
`W/cnn_params.npz` (with `W/cnn_train.json`); `--eval-only` scores them again, e.g. under another executor. The
last line with `--json` is `{"success": {...}, "mean": x, "train_steps": n, "samples_per_s": x, ...}`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from xvla_jax.data import config as _data_config
from xvla_jax.data import images as _images
from xvla_jax.data import normalize as _normalize
from xvla_jax.data import pipeline as _pipeline
from xvla_jax.data import rlds as _rlds
from xvla_jax.data import tokenizer as _tokenizer
from xvla_jax.models import conv_encoder, layers

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


class SpatialSoftmax(nnx.Module):
    """Feature map [b h w c] -> expected (x, y) of each channel's softmax [b 2c] (robomimic's keypoints)."""

    def __call__(self, x):
        b, h, w, c = x.shape
        logits = x.transpose(0, 3, 1, 2).reshape(b, c, h * w)
        p = jax.nn.softmax(logits, axis=-1)
        ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, h), jnp.linspace(-1, 1, w), indexing="ij")
        ex, ey = p @ xs.reshape(-1), p @ ys.reshape(-1)
        return jnp.concatenate([ex, ey], axis=-1)


class ConvTower(nnx.Module):
    """One camera's 4 stride-2 convs (GroupNorm, ReLU) read out as spatial-softmax keypoints `[b 2c]`."""

    def __init__(self, chans: tuple[int, ...], rngs: nnx.Rngs):
        self.convs, self.norms = nnx.List(), nnx.List()
        c_in = 3
        for c in chans:
            self.convs.append(nnx.Conv(c_in, c, (3, 3), strides=(2, 2), rngs=rngs))
            self.norms.append(nnx.GroupNorm(c, num_groups=8, rngs=rngs))
            c_in = c
        self.keypoints = SpatialSoftmax()

    def __call__(self, x):
        for conv, norm in zip(self.convs, self.norms):
            # The same sums as nnx.Conv / nnx.GroupNorm (same parameters, init, padding and eps) through the kernels
            # the X-VLA stem uses: on XLA:CPU they make this step 1.2x (64 px) to 1.5x (96 px) faster, so the
            # comparison is between the two policies, not between convolution kernels.
            x = conv_encoder.conv2d(x, conv.kernel[...], conv.strides[0]) + conv.bias[...]
            x = jax.nn.relu(layers.group_norm(x, norm.scale[...], norm.bias[...], norm.num_groups, norm.epsilon))
        return self.keypoints(x)


class CNNPolicy(nnx.Module):
    """`images [b v h w 3]` (v = `num_views` cameras, one tower each), proprio, token ids -> a chunk."""

    def __init__(
        self, *, vocab: int, proprio_dim: int, chunk: int, action_dim: int, rngs: nnx.Rngs, num_views: int = 1
    ):
        chans = (32, 32, 64, 64)
        self.towers = nnx.List([ConvTower(chans, rngs) for _ in range(num_views)])
        self.embed = nnx.Embed(vocab, 32, rngs=rngs)
        d = 2 * chans[-1] * num_views + proprio_dim + 32
        self.mlp = nnx.List([nnx.Linear(d, 256, rngs=rngs), nnx.Linear(256, 256, rngs=rngs)])
        self.head = nnx.Linear(256, chunk * action_dim, rngs=rngs)
        self.chunk, self.action_dim = chunk, action_dim

    def __call__(self, images, proprio, text_ids):
        x = (images.astype(jnp.float32) / 255.0 - MEAN) / STD
        feats = [tower(x[:, v]) for v, tower in enumerate(self.towers)]
        feats += [proprio, jnp.mean(self.embed(text_ids), axis=1)]
        h = jnp.concatenate(feats, axis=-1)
        for lin in self.mlp:
            h = jax.nn.relu(lin(h))
        return self.head(h).reshape(-1, self.chunk, self.action_dim)


def proprio_width(spec) -> int:
    """The proprio dims the policy sees (as X-VLA: the selected `proprio_dims`, else the action's width)."""
    return len(spec.proprio_dims) or spec.real_action_dim


def random_shift(rng: np.random.Generator, images: np.ndarray, pad: int = 4) -> np.ndarray:
    """DrQ-style augmentation: edge-pad by `pad` pixels and crop back at a random offset per image `[b v h w 3]`."""
    b, v, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    out = np.empty_like(images)
    for i, (dy, dx) in enumerate(rng.integers(0, 2 * pad + 1, size=(b * v, 2))):
        out[i // v, i % v] = padded[i // v, i % v, dy : dy + h, dx : dx + w]
    return out


def data_config(
    data_dir: str, workdir: str, *, image_size: int, chunk: int, all_views: bool = False
) -> _data_config.DataConfig:
    """The demos' domain as X-VLA reads it; without `all_views` the main camera only (its aux cameras dropped)."""
    with open(os.path.join(data_dir, "data_config.json")) as f:
        d = json.load(f)
    if not all_views:
        d["domains"] = [dict(dom, aux_cameras=[]) for dom in d["domains"]]
    views = max(1 + len(dom.get("aux_cameras") or ()) for dom in d["domains"])
    tok = os.path.join(workdir, "auto_tokenizer")
    cfg = _data_config.DataConfig.from_dict(
        {
            "domains": d["domains"],
            "tokenizer_path": tok,
            "image_size": image_size,
            "text_len": 16,
            "num_views": views,
            "chunk_len": chunk,
            "frames_per_episode": 4,
            "shuffle_window": 1024,
            "color_jitter": False,
        }
    )
    _tokenizer.build_from_datasets(cfg, tok)
    return cfg


def build(cfg: _data_config.DataConfig, seed: int = 0) -> CNNPolicy:
    spec = cfg.domains[0]
    vocab = _tokenizer.load(cfg.tokenizer_path, cfg.text_len).vocab_size
    return CNNPolicy(
        vocab=vocab,
        proprio_dim=proprio_width(spec),
        chunk=cfg.chunk_len,
        action_dim=spec.real_action_dim,
        rngs=nnx.Rngs(seed),
        num_views=cfg.num_views,
    )


def train(cfg: _data_config.DataConfig, *, minutes: float, batch_size: int, lr: float, shift: int, seed: int = 0):
    spec = cfg.domains[0]
    model = build(cfg, seed)
    opt = nnx.Optimizer(model, optax.adamw(lr, weight_decay=1e-4), wrt=nnx.Param)
    a_dim = spec.real_action_dim

    @nnx.jit
    def step(model, opt, images, proprio, text_ids, actions, mask):
        def loss_fn(m):
            pred = m(images, proprio, text_ids)
            err = jnp.square(pred - actions) * mask
            return jnp.sum(err) / jnp.maximum(jnp.sum(mask), 1.0)

        loss, grads = nnx.value_and_grad(loss_fn)(model)
        opt.update(model, grads)
        return loss

    it = _pipeline.make_train_iterator(cfg, batch_size=batch_size)
    rng = np.random.default_rng(seed)
    t0, n, loss = time.time(), 0, float("nan")
    try:
        while time.time() - t0 < 60.0 * minutes:
            b = next(it)
            imgs = b.observation.images
            if shift:
                imgs = random_shift(rng, imgs, shift)
            loss = float(
                step(
                    model,
                    opt,
                    imgs,
                    b.observation.proprio[:, : proprio_width(spec)],
                    b.observation.text_ids,
                    b.actions[..., :a_dim],
                    b.action_mask[..., :a_dim].astype(np.float32),
                )
            )
            n += 1
            if n % 100 == 0:
                print(
                    f"cnn_bc step {n} loss {loss:.4f} ({n * batch_size / (time.time() - t0):.0f} samples/s)",
                    file=sys.stderr,
                    flush=True,
                )
    finally:
        it.close()
    secs = time.time() - t0
    return model, {
        "train_steps": n,
        "train_seconds": round(secs, 1),
        "samples_per_s": round(n * batch_size / secs, 1),
        "final_loss": loss,
    }


PARAMS_FILE, TRAIN_FILE = "cnn_params.npz", "cnn_train.json"


def save(model: CNNPolicy, info: dict, workdir: str) -> None:
    """The weights (leaves of the param state, in tree order) and the training figures, each written whole."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]
    tmp = os.path.join(workdir, PARAMS_FILE + ".tmp.npz")
    np.savez(tmp, *leaves)
    os.replace(tmp, os.path.join(workdir, PARAMS_FILE))
    with open(os.path.join(workdir, TRAIN_FILE), "w") as f:
        json.dump(info, f)


def load(model: CNNPolicy, workdir: str) -> dict:
    """Restore `save`'s weights into a freshly built `model` (same data config and flags); its training figures."""
    path = os.path.join(workdir, PARAMS_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no trained CNN here (train without --eval-only first)")
    state = nnx.state(model, nnx.Param)
    leaves, treedef = jax.tree.flatten(state)
    with np.load(path) as z:
        saved = [z[f"arr_{i}"] for i in range(len(z.files))]
    shapes = [x.shape for x in leaves]
    if [x.shape for x in saved] != shapes:
        raise ValueError(f"{path}: {len(saved)} arrays {[x.shape for x in saved]} do not fit the model's {shapes}")
    nnx.update(model, jax.tree.unflatten(treedef, [jnp.asarray(x) for x in saved]))
    with open(os.path.join(workdir, TRAIN_FILE)) as f:
        return json.load(f)


class CNNActor:
    """`xvla_jax.sim.eval.ActFn` for the CNN: the policy's preprocessing, un-normalized chunks out."""

    def __init__(self, model: CNNPolicy, cfg: _data_config.DataConfig):
        self.model, self.cfg, self.spec = model, cfg, cfg.domains[0]
        self.stats = _pipeline.domain_stats(cfg)[self.spec.name]
        self.mask = _normalize.default_mask(self.spec.action_mode, self.spec.real_action_dim)
        self.proprio_mask = _normalize.proprio_mask(self.spec)
        self.tok = _tokenizer.load(cfg.tokenizer_path, cfg.text_len)
        self.fn = nnx.jit(lambda m, i, p, t: m(i, p, t))
        self.views = self.spec.cameras  # the cameras `sim.eval` renders for it

    def __call__(self, observations):
        a = self.spec.real_action_dim
        size = self.cfg.image_size
        imgs = np.stack([[_images.preprocess(o[v], size) for v in self.views] for o in observations])
        prop = np.stack([_rlds.standardize_proprio(self.spec, o["state"]) for o in observations])
        if self.spec.normalize:
            prop = _normalize.normalize(prop, self.stats["proprio"], self.proprio_mask, self.spec.normalize_mode)
        ids = np.stack([self.tok.encode(o["instruction"]) for o in observations])
        out = np.asarray(self.fn(self.model, imgs, prop[:, : proprio_width(self.spec)], ids))
        full = np.zeros(out.shape[:-1] + (20,), np.float32)
        full[..., :a] = out
        if self.spec.normalize:
            full = _normalize.unnormalize(full, self.stats["actions"], self.mask, self.spec.normalize_mode)
        return list(full[..., :a])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="the demos' data_dir (python -m xvla_jax.sim.demos --out)")
    p.add_argument("--workdir", required=True)
    p.add_argument("--minutes", type=float, default=4.0, help="wall-clock training budget")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--chunk", type=int, default=8, help="actions predicted per observation")
    p.add_argument("--shift", type=int, default=4, help="random-shift augmentation in pixels (0: off)")
    p.add_argument("--tasks", default="reach,push,pick_and_place")
    p.add_argument("--episodes", type=int, default=20, help="eval episodes per task after training (0: train only)")
    p.add_argument("--exec", type=int, default=4, dest="exec_steps", help="re-plan every this many env steps")
    p.add_argument("--executor", default="none", help="how chunks become env actions (as sim.eval's --executor)")
    p.add_argument("--size", type=int, default=128, help="rendered image size, as sim.eval's (the policy resizes)")
    p.add_argument(
        "--views", choices=("main", "all"), default="main", help="the main camera only, or every camera of the demos"
    )
    p.add_argument("--eval-only", action="store_true", help="score the weights a previous run kept in --workdir")
    p.add_argument("--gifs", type=int, default=1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from xvla_jax.sim import eval as _sim_eval

    os.makedirs(a.workdir, exist_ok=True)
    cfg = data_config(a.data, a.workdir, image_size=a.image_size, chunk=a.chunk, all_views=a.views == "all")
    if a.executor not in _sim_eval.EXECUTORS:
        p.error(f"--executor {a.executor!r}: expected one of {_sim_eval.EXECUTORS}")
    if a.eval_only:
        model = build(cfg)
        info = load(model, a.workdir)
    else:
        model, info = train(cfg, minutes=a.minutes, batch_size=a.batch_size, lr=a.lr, shift=a.shift)
        save(model, info, a.workdir)
        if a.episodes <= 0:  # train only: `--eval-only` scores the saved weights later
            print(f"cnn_bc trained: {info['train_steps']} steps, {info['samples_per_s']} samples/s", flush=True)
            return info
    res = _sim_eval.run_episodes(
        CNNActor(model, cfg),
        a.tasks,
        a.episodes,
        exec_steps=a.exec_steps,
        executor=a.executor,
        image_size=a.size,
        gif_dir=os.path.join(a.workdir, "sim_eval") if a.gifs else None,
        gifs=a.gifs,
    )
    res.update(info)
    for k, v in res["success"].items():
        print(f"cnn_bc success {k}: {v:.3f}")
    print(f"cnn_bc success mean: {res['mean']:.3f} ({info['train_steps']} steps, {info['samples_per_s']} samples/s)")
    if a.json:
        print(json.dumps({k: v for k, v in res.items() if k != "details"}), flush=True)
    return res


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main(sys.argv[1:])
