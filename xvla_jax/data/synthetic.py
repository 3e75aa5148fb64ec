"""A small multi-domain RLDS dataset (array_record, no downloads) with something to learn.

Scene: coloured squares on a grey table seen from above; the instruction names one object (or, for the
bimanual domain, which arm takes which object); the end effector (a white dot in the images) waits a few
steps (static frames, skipped by the pipeline), moves over the named object, closes the gripper and lifts.
So the action chunk depends on where that object is in the image and on the instruction.

Domains (they differ the way real ones do):
  synth_quat      single arm, 15 Hz, 1 camera,  action [xyz, quat xyzw, gripper in 0..1]    -> ee_quat
  synth_euler     single arm, 30 Hz, 3 cameras, action [xyz, euler xyz, gripper 1 = open]  -> ee_euler (inverted)
  synth_bimanual  two arms,   30 Hz, 2 cameras, action [xyz, R(9), grip] x 2                -> bimanual_rotmat
  synth_joint     (optional) 15 Hz, 1 camera, 7 "joint" values                              -> auto (real dim 7)

    python -m xvla_jax.data.synthetic --out DIR [--episodes 64] [--image-size 64] [--with-auto]

writes DIR/<domain>/1.0.0/..., DIR/tokenizer/tokenizer.json, DIR/data_config.json (a `DataConfig` dict) and
the per-domain stats cache.
"""

from __future__ import annotations

import argparse
import json
import os
import types

import numpy as np

from xvla_jax import allocator
from xvla_jax.actions import rot6d as _rot6d
from xvla_jax.data import config as _config
from xvla_jax.data import images as _images
from xvla_jax.data import stats as _stats
from xvla_jax.data import tokenizer as _tokenizer

COLORS = {"red": (220, 40, 40), "blue": (40, 70, 220), "green": (40, 180, 60), "yellow": (230, 210, 40)}
VERSION = "1.0.0"
_STATIC_STEPS = 3
_Z_HOVER, _Z_GRASP, _Z_LIFT = 0.30, 0.05, 0.25


def _domain_table(with_auto: bool):
    doms = [
        dict(name="synth_quat", arms=1, hz=15.0, qdur=2.0, cams=("image",), kind="quat", length=(26, 36)),
        dict(
            name="synth_euler",
            arms=1,
            hz=30.0,
            qdur=1.0,
            cams=("image", "wrist", "side"),
            kind="euler",
            length=(40, 56),
        ),
        dict(name="synth_bimanual", arms=2, hz=30.0, qdur=1.0, cams=("image", "wrist"), kind="rotmat", length=(40, 56)),
    ]
    if with_auto:
        doms.append(dict(name="synth_joint", arms=1, hz=15.0, qdur=2.0, cams=("image",), kind="joint", length=(26, 36)))
    return doms


def _ease(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _arm_path(T: int, start: np.ndarray, target: np.ndarray, yaw0: float, yaw1: float):
    """Poses [T, 3] xyz, yaw [T], gripper closed fraction [T] for wait -> reach -> grasp -> lift."""
    s = np.arange(T, dtype=np.float64)
    move = max(T - _STATIC_STEPS, 4)
    u = (s - _STATIC_STEPS) / move  # 0 at the end of the wait, 1 at the end
    reach = _ease(u / 0.55)
    xy = start[:2] + (target[:2] - start[:2]) * reach[:, None]
    z = _Z_HOVER + (_Z_GRASP - _Z_HOVER) * _ease(u / 0.55)
    z = z + (_Z_LIFT - _Z_GRASP) * _ease((u - 0.75) / 0.25)
    grip = _ease((u - 0.55) / 0.15)
    yaw = yaw0 + (yaw1 - yaw0) * reach
    return np.concatenate([xy, z[:, None]], axis=1), yaw, grip


def _to_px(xy, size):
    return np.clip(((np.asarray(xy) + 0.5) * size).astype(int), 0, size - 1)


def _render(size, objects, ee_list, view: str):
    """Top view ("image"), wrist crop around the first arm, or side view (x vs z)."""
    img = np.full((size, size, 3), 110, np.uint8)
    half = max(size // 14, 1)
    if view == "side":
        img[size * 3 // 4 :] = 80  # the table
        for name, xy in objects:
            c = _to_px(xy, size)
            img[size * 3 // 4 - 2 * half : size * 3 // 4, max(c[0] - half, 0) : c[0] + half] = COLORS[name]
        for ee in ee_list:
            px = _to_px(ee[:1], size)[0]
            pz = int(np.clip(size * 3 // 4 - ee[2] / 0.35 * (size * 3 // 4), 0, size - 1))
            img[max(pz - half, 0) : pz + half, max(px - half, 0) : px + half] = 255
        return img
    scale, center = (1.0, np.zeros(2)) if view == "image" else (2.5, ee_list[0][:2])
    for name, xy in objects:
        c = _to_px((np.asarray(xy) - center) * scale, size)
        h = int(half * scale)
        img[max(c[1] - h, 0) : c[1] + h + 1, max(c[0] - h, 0) : c[0] + h + 1] = COLORS[name]
    for ee in ee_list:
        c = _to_px((ee[:2] - center) * scale, size)
        r = max(int(half * (0.5 + ee[2])), 1)
        img[max(c[1] - r, 0) : c[1] + r, max(c[0] - r, 0) : c[0] + r] = 255
    return img


def _episode(dom, rng: np.random.Generator, size: int, fmt: str):
    T = int(rng.integers(dom["length"][0], dom["length"][1] + 1))
    names = list(rng.choice(list(COLORS), size=3, replace=False))
    pos = [rng.uniform(-0.38, 0.38, size=2)]
    while len(pos) < 3:  # keep objects apart so the instruction is unambiguous in the image
        p = rng.uniform(-0.38, 0.38, size=2)
        if min(np.linalg.norm(p - q) for q in pos) > 0.18:
            pos.append(p)
    objects = list(zip(names, pos))
    arms = []
    if dom["arms"] == 1:
        k = int(rng.integers(3))
        text = f"pick up the {names[k]} block"
        targets = [k]
    else:
        k, j = rng.choice(3, size=2, replace=False)
        text = f"left arm takes the {names[k]} block and right arm the {names[j]} block"
        targets = [int(k), int(j)]
    for a, k in enumerate(targets):
        start = np.array([-0.25 + 0.5 * a, -0.3, _Z_HOVER]) + rng.normal(scale=0.03, size=3)
        tgt = np.array([*pos[k], _Z_GRASP])
        yaw1 = float(np.arctan2(pos[k][1], pos[k][0] + 1.0))  # orientation set by where the object is
        arms.append(_arm_path(T, start, tgt, float(rng.uniform(-0.3, 0.3)), yaw1))
    steps = []
    for s in range(T):
        ees = [arm[0][s] for arm in arms]
        raw = []
        for xyz, yaw, grip in arms:
            euler = np.array([np.pi, 0.0, yaw[s]])  # gripper pointing down
            if dom["kind"] == "quat":
                raw += [*xyz[s], *_rot6d.matrix_to_quat(_rot6d.euler_to_matrix(euler)), grip[s]]
            elif dom["kind"] == "euler":
                raw += [*xyz[s], *euler, 1.0 - grip[s]]  # this robot reports 1 = open
            elif dom["kind"] == "rotmat":
                raw += [*xyz[s], *_rot6d.euler_to_matrix(euler).reshape(9), grip[s]]
            else:  # "joint": a fixed nonlinear map of the pose, 7 values
                x, y, z = xyz[s]
                raw += [np.arctan2(y, x + 0.6), z * 2 - 0.3, x + y, np.sin(yaw[s]), np.cos(yaw[s]), x * y, grip[s]]
        raw = np.asarray(raw, np.float32)
        obs = {cam: _encode(_render(size, objects, ees, cam), fmt) for cam in dom["cams"]}
        obs["state"] = raw
        steps.append(
            {
                "observation": obs,
                "action": raw,
                "language_instruction": text,
                "reward": np.float32(s == T - 1),
                "is_first": s == 0,
                "is_last": s == T - 1,
                "is_terminal": s == T - 1,
            }
        )
    return steps


def _encode(img, fmt):

    return _images.encode(img, fmt)


def _raw_dim(dom):
    per = {"quat": 8, "euler": 7, "rotmat": 13, "joint": 7}[dom["kind"]]
    return per * dom["arms"]


def rlds_features(
    cams, raw_dim: int, image_size: int, fmt: str = "png", *, state_dim: int | None = None, action_dtype=np.float32
):
    """TFDS FeaturesDict of an RLDS episode: observation/{cams..., state}, action, language_instruction, flags."""
    import tensorflow_datasets as tfds

    F = tfds.features
    obs = {cam: F.Image(shape=(image_size, image_size, 3), dtype=np.uint8, encoding_format=fmt) for cam in cams}
    obs["state"] = F.Tensor(shape=(state_dim or raw_dim,), dtype=np.float32)
    return rlds_episode_features(obs, {"action": F.Tensor(shape=(raw_dim,), dtype=action_dtype)}, "episode_id")


def rlds_episode_features(observation: dict, step: dict, metadata_key: str):
    """TFDS FeaturesDict of an RLDS episode: `steps` = observation features + `step` fields + the instruction and
    the standard RLDS reward / is_first / is_last / is_terminal; `episode_metadata` = {metadata_key: int64}."""
    import tensorflow_datasets as tfds

    F = tfds.features
    steps = {
        "observation": F.FeaturesDict(observation),
        **step,
        "language_instruction": F.Text(),
        "reward": F.Scalar(dtype=np.float32),
        "is_first": F.Scalar(dtype=np.bool_),
        "is_last": F.Scalar(dtype=np.bool_),
        "is_terminal": F.Scalar(dtype=np.bool_),
    }
    return F.FeaturesDict(
        {"steps": F.Dataset(steps), "episode_metadata": F.FeaturesDict({metadata_key: F.Scalar(dtype=np.int64)})}
    )


def write_rlds(out_dir: str, name: str, features, splits: dict, version: str = VERSION) -> str:
    """Writes an array_record RLDS dataset with TFDS (no TF): `splits` = {split: () -> iterable of (key, episode)}.

    Images in episodes must be encoded bytes (or PIL images). Returns the version directory.
    """
    import tensorflow_datasets as tfds

    tfds.disable_progress_bar()

    def body(ns):
        ns["VERSION"] = tfds.core.Version(version)
        ns["name"] = name
        ns["_info"] = lambda self: tfds.core.DatasetInfo(builder=self, features=features)
        ns["_split_generators"] = lambda self, dl: {k: g() for k, g in splits.items()}
        ns["_generate_examples"] = lambda self, *a: iter(())

    cls = types.new_class(f"Rlds_{name}", (tfds.core.GeneratorBasedBuilder,), {"skip_registration": True}, body)
    cls(data_dir=out_dir, file_format="array_record").download_and_prepare(
        download_dir=os.path.join(out_dir, ".downloads")
    )
    return os.path.join(out_dir, name, version)


def _write_domain(dom, out_dir, *, train_eps, val_eps, size, seed, fmt):
    def gen(n, offset):
        def g():
            rng = np.random.default_rng([seed, offset, sum(map(ord, dom["name"]))])
            for i in range(n):
                yield (
                    f"ep{offset + i}",
                    {"steps": _episode(dom, rng, size, fmt), "episode_metadata": {"episode_id": offset + i}},
                )

        return g

    write_rlds(
        out_dir,
        dom["name"],
        rlds_features(dom["cams"], _raw_dim(dom), size, fmt),
        {"train": gen(train_eps, 0), "val": gen(val_eps, 1_000_000)},
    )


def domain_dicts(out_dir: str, *, with_auto: bool = False) -> list[dict]:
    """The `DomainSpec` dicts of the synthetic domains under `out_dir`."""
    specs = []
    for i, dom in enumerate(_domain_table(with_auto)):
        std = {"quat": "ee_quat", "euler": "ee_euler", "rotmat": "bimanual_rotmat", "joint": "auto"}[dom["kind"]]
        kwargs = {"gripper_invert": True} if dom["kind"] == "euler" else {}
        specs.append(
            dict(
                name=dom["name"],
                tfds_name=dom["name"],
                data_dir=out_dir,
                version=VERSION,
                domain_id=i,
                split="train",
                eval_split="val",
                weight=1.0,
                control_hz=dom["hz"],
                qdur=dom["qdur"],
                action_mode="auto" if dom["kind"] == "joint" else "ee6d",
                real_action_dim=_raw_dim(dom) if dom["kind"] == "joint" else 20,
                main_camera=dom["cams"][0],
                aux_cameras=list(dom["cams"][1:]),
                standardize=std,
                standardize_kwargs=kwargs,
            )
        )
    return specs


def write_synthetic(
    out_dir: str,
    *,
    episodes_per_domain: int = 48,
    eval_episodes: int | None = None,
    image_size: int = 64,
    seed: int = 0,
    with_auto: bool = False,
    image_format: str = "png",
    compute_stats: bool = True,
    domains: list[str] | None = None,
) -> dict:
    """Writes the dataset, tokenizer, stats and `data_config.json`; returns the `DataConfig` dict."""

    os.makedirs(out_dir, exist_ok=True)
    eval_episodes = max(2, episodes_per_domain // 8) if eval_episodes is None else eval_episodes
    table = [d for d in _domain_table(with_auto) if domains is None or d["name"] in domains]
    for dom in table:
        _write_domain(
            dom,
            out_dir,
            train_eps=episodes_per_domain,
            val_eps=eval_episodes,
            size=image_size,
            seed=seed,
            fmt=image_format,
        )
    words = [f"pick up the {c} block" for c in COLORS]
    words += [f"left arm takes the {a} block and right arm the {b} block" for a in COLORS for b in COLORS]
    tok_dir = os.path.join(out_dir, "tokenizer")
    _tokenizer.train_word_level(words, tok_dir)
    specs = [s for s in domain_dicts(out_dir, with_auto=with_auto) if s["name"] in {d["name"] for d in table}]
    cfg = dict(domains=specs, tokenizer_path=tok_dir, image_size=224, text_len=50, num_views=3, seed=seed)
    with open(os.path.join(out_dir, "data_config.json"), "w") as f:
        json.dump(cfg, f, indent=1)
    if compute_stats:
        for spec in _config.DataConfig.from_dict(cfg).domains:
            _stats.get_stats(spec, recompute=True)
    return cfg


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--episodes", type=int, default=48, help="train episodes per domain")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out episodes per domain (default episodes/8)")
    p.add_argument("--image-size", type=int, default=64, help="stored image size (the pipeline resizes to 224)")
    p.add_argument("--format", default="png", choices=["png", "jpeg"])
    p.add_argument("--with-auto", action="store_true", help="add the 7-dim 'auto' domain synth_joint")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    cfg = write_synthetic(
        a.out,
        episodes_per_domain=a.episodes,
        eval_episodes=a.eval_episodes,
        image_size=a.image_size,
        seed=a.seed,
        with_auto=a.with_auto,
        image_format=a.format,
    )
    print(
        json.dumps(
            {
                "out": a.out,
                "domains": [d["name"] for d in cfg["domains"]],
                "data_config": os.path.join(a.out, "data_config.json"),
            }
        )
    )


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
