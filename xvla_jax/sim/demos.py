"""Scripted Fetch demonstrations written as a standard RLDS dataset (TFDS array_record), like any user's data.

    python -m xvla_jax.sim.demos --tasks reach,push,pick_and_place --episodes 50 --size 128 --out DATA_DIR
    python -m xvla_jax.sim.demos ... --views image,image_side   # a second camera, an aux view of the domain

writes `DATA_DIR/fetch/1.0.0/` (splits `train`: seeds 0.., `val`: seeds 5000..; eval seeds are 10000+) that
plain `tfds.builder_from_directory(...)` reads, and `DATA_DIR/data_config.json` with the `DomainSpec` of the
dataset (commands at step t: `action_kind="delta"`; proprio = hand xyz + gripper = `state[0:4]`, normalized).
Each step holds `observation/image` (PNG; with `--views`, one PNG per view under its name), `observation/state`
[13] (`fetch.STATE_FIELDS`), `action` [4], `language_instruction` (one per task) and the RLDS flags;
`episode_metadata` holds the seed and the task.
Episodes run the expert until success and then `--hold` more steps (so the policy learns to stay); seeds whose
expert fails are skipped and counted, and the next seed is tried until `--episodes` demos per task exist.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from xvla_jax import allocator
from xvla_jax.sim import experts as _experts
from xvla_jax.sim import fetch as _fetch

DATASET = "fetch"
VAL_SEED0 = 5000
MAX_TRIES = 4  # seeds tried per requested demo before giving up


def domain_spec(
    data_dir: str, *, domain_id: int = 0, name: str = DATASET, views: tuple[str, ...] = (_fetch.MAIN_VIEW,)
) -> dict:
    """The `DomainSpec` dict of a dataset written by `write_demos` (views after the first are aux cameras)."""
    views = _fetch.parse_views(views)
    return {
        "name": name,
        "tfds_name": DATASET,
        "data_dir": os.path.abspath(data_dir),
        "domain_id": domain_id,
        "split": "train",
        "eval_split": "val",
        "control_hz": _fetch.CONTROL_HZ,
        "action_mode": "auto",
        "real_action_dim": _fetch.ACTION_DIM,
        "standardize": "auto",
        "action_kind": "delta",
        "proprio_key": "state",
        "proprio_dims": [0, 1, 2, 3],
        "normalize": True,
        "main_camera": views[0],
        "aux_cameras": list(views[1:]),
    }


def run_expert(env: _fetch.FetchEnv, seed: int, *, hold: int = 5, record: bool = True):
    """One expert episode -> (steps list or None, success); images PNG-encoded when `record`."""
    from xvla_jax.data import images as _images

    ex = _experts.expert(env.task.name)
    ex.reset()
    obs = env.reset(seed)
    steps, success, after = [], False, 0
    while not env.done and after <= hold:
        act = ex.act(obs["state"]).astype(np.float32)
        if record:
            steps.append(
                {
                    "observation": {
                        **{v: _images.encode(obs[v], "png") for v in env.views},
                        "state": obs["state"],
                    },
                    "action": act,
                    "language_instruction": env.task.instruction,
                }
            )
        obs, ok = env.step(act)
        success |= ok
        after += success
    if record and steps:
        for i, s in enumerate(steps):
            last = i == len(steps) - 1
            s.update(reward=np.float32(success and last), is_first=i == 0, is_last=last, is_terminal=last and success)
    return (steps if record else None), success


def _episodes(tasks, n: int, seed0: int, size: int, hold: int, report: dict, views=(_fetch.MAIN_VIEW,)):
    """Yields (key, episode) for `n` successful demos per task, round-robin over tasks."""
    envs = {t: _fetch.FetchEnv(t, image_size=size, views=views) for t in tasks}
    try:
        next_seed = {t: seed0 for t in tasks}
        for _episode in range(n):
            for t in tasks:
                for _ in range(MAX_TRIES):
                    seed = next_seed[t]
                    next_seed[t] += 1
                    steps, ok = run_expert(envs[t], seed, hold=hold)
                    report.setdefault(t, {"kept": 0, "failed_seeds": []})
                    if ok:
                        report[t]["kept"] += 1
                        meta = {"episode_id": seed, "seed": seed, "task": t}
                        yield f"{t}_{seed}", {"steps": steps, "episode_metadata": meta}
                        break
                    report[t]["failed_seeds"].append(seed)
                else:
                    raise RuntimeError(
                        f"the {t} expert failed {MAX_TRIES} seeds in a row (last {seed}); not writing "
                        f"a dataset with fewer than {n} demos of it"
                    )
    finally:
        for e in envs.values():
            e.close()


def features(size: int, views: tuple[str, ...] = (_fetch.MAIN_VIEW,)):
    import tensorflow_datasets as tfds

    from xvla_jax.data import synthetic as _synthetic

    base = _synthetic.rlds_features(tuple(views), _fetch.ACTION_DIM, size, "png", state_dim=_fetch.STATE_DIM)
    d = dict(base.items())
    F = tfds.features
    d["episode_metadata"] = F.FeaturesDict(
        {"episode_id": F.Scalar(dtype=np.int64), "seed": F.Scalar(dtype=np.int64), "task": F.Text()}
    )
    return F.FeaturesDict(d)


def write_demos(
    out_dir: str,
    tasks=_fetch.DEFAULT_TASKS,
    *,
    episodes: int = 50,
    val_episodes: int | None = None,
    size: int = 128,
    hold: int = 5,
    views=(_fetch.MAIN_VIEW,),
) -> dict:
    """Writes the dataset + `data_config.json`; returns {"data_config": dict, "report": {split: {task: ...}}}."""
    from xvla_jax.data import synthetic as _synthetic

    tasks = _fetch.parse_tasks(tasks)
    views = _fetch.parse_views(views)
    val_episodes = max(2, episodes // 10) if val_episodes is None else val_episodes
    report = {"train": {}, "val": {}}
    os.makedirs(out_dir, exist_ok=True)
    _synthetic.write_rlds(
        out_dir,
        DATASET,
        features(size, views),
        {
            "train": lambda: _episodes(tasks, episodes, 0, size, hold, report["train"], views),
            "val": lambda: _episodes(tasks, val_episodes, VAL_SEED0, size, hold, report["val"], views),
        },
    )
    cfg = {"domains": [domain_spec(out_dir, views=views)], "tokenizer_path": ""}
    with open(os.path.join(out_dir, "data_config.json"), "w") as f:
        json.dump(cfg, f, indent=1)
    return {"data_config": cfg, "report": report, "tasks": list(tasks)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output data_dir")
    p.add_argument("--tasks", default=",".join(_fetch.DEFAULT_TASKS), help=f"comma list of {sorted(_fetch.TASKS)}")
    p.add_argument("--episodes", type=int, default=50, help="training demos per task")
    p.add_argument("--val-episodes", type=int, default=None, help="held-out demos per task (default episodes/10)")
    p.add_argument("--size", type=int, default=128, help="stored image size (pixels)")
    p.add_argument("--hold", type=int, default=5, help="expert steps recorded after success")
    p.add_argument(
        "--views", default=_fetch.MAIN_VIEW, help=f"cameras to record, main first (of {sorted(_fetch.VIEWS)})"
    )
    a = p.parse_args(argv)
    t = time.time()
    opts = {k: getattr(a, k) for k in ("episodes", "val_episodes", "size", "hold")}
    res = write_demos(a.out, a.tasks, views=_fetch.parse_views(a.views), **opts)
    for split, rep in res["report"].items():
        for task, r in rep.items():
            print(
                f"{split} {task}: {r['kept']} demos, expert failed on {len(r['failed_seeds'])} seeds", file=sys.stderr
            )
    print(
        json.dumps(
            {
                "out": os.path.abspath(a.out),
                "tasks": res["tasks"],
                "seconds": round(time.time() - t, 1),
                "data_config": os.path.join(os.path.abspath(a.out), "data_config.json"),
            }
        )
    )


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
