"""Closed-loop success of a checkpoint on the Fetch tasks, through the public `Policy` API.

    python -m xvla_jax.sim.eval --workdir W [--step S] --tasks reach,push,pick_and_place --episodes 20 \\
        [--exec 4] [--executor none|interpolate|ensemble|blend] [--num-steps 10] [--json]

Episodes use unseen seeds 10000, 10001, ... (demos use 0..9999), run every task's episodes in lock-step (one
batched policy call per re-plan), re-plan every `--exec` env steps, and count an episode as a success as soon
as the task's success test passes (it then stops; otherwise after the task's 50 steps). The chunks become env
actions through `serving.executor.ChunkExecutor` (`--executor`): `none` executes the first `--exec` actions of
each chunk (the plain chunked loop), `ensemble` averages every chunk still covering the step (ACT; `--exec 1`
re-plans every step), `blend` cross-fades the previous chunk into the new one over `--blend-steps`, and
`interpolate` equals `none` here (one env step per anchor, see `executor_config`). Prints success per task and the mean, writes the first `--gifs` episodes of each
task to `W/sim_eval/step_<S>/<task>_seed<seed>_<success|fail>.gif`; with `--json` the last line is
`{"success": {task: rate}, "mean": x, ...}`. `run_episodes(act_fn, ...)` scores any policy (the CNN baseline).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from xvla_jax import allocator
from xvla_jax.serving import executor as _executor
from xvla_jax.sim import fetch as _fetch

EVAL_SEED0 = 10_000

# act_fn(observations) -> one action chunk [n, 4] per observation ({"image", "state", "instruction"} dicts, plus
# the other cameras it names in an optional `views` attribute, e.g. ("image", "image_side"); default the main one)
ActFn = Callable[[Sequence[dict]], Sequence[np.ndarray]]


def actor_views(act_fn: ActFn) -> tuple[str, ...]:
    """The cameras `act_fn` reads (its `views` attribute; the main view when it has none)."""
    return _fetch.parse_views(getattr(act_fn, "views", (_fetch.MAIN_VIEW,)))


def _frame(obs: dict, views: tuple[str, ...]) -> np.ndarray:
    """A GIF frame: the views side by side."""
    return np.concatenate([obs[v] for v in views], axis=1)


def _write_gif(path: str, frames: list[np.ndarray], fps: float = 12.5) -> None:
    import imageio.v2 as imageio

    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)


EXECUTORS = _executor.MODES
ENSEMBLE_DECAY = 0.01  # ACT's m (weights exp(-m * i), i = 0 the oldest chunk)


def executor_config(mode: str, chunk_len: int, exec_steps: int, *, blend_steps: int = 2) -> _executor.ExecutorConfig:
    """The executor for Fetch's 4-d *delta* actions: one env step per anchor (`control_hz` 1, anchor k due k + 1
    steps after its observation), so the executor only chooses or mixes anchors: a delta is a displacement per
    anchor interval, and interpolating between anchors at another rate would not rescale it. `none` with a
    horizon of `exec_steps` steps is exactly `chunk[:exec_steps]`; the continuous gripper passes through."""
    if exec_steps < 1:
        raise ValueError(f"exec_steps={exec_steps} must be >= 1")
    return _executor.ExecutorConfig(
        mode=mode,
        control_hz=1.0,
        qdur=float(chunk_len),
        horizon_s=float(min(exec_steps, chunk_len)),  # a chunk shorter than --exec runs whole, then re-plans
        ensemble_decay=ENSEMBLE_DECAY,
        blend_s=float(blend_steps),
        gripper_threshold=None,
        layout=_executor.ActionLayout.linear(),
    )


def _check_chunk(chunk: np.ndarray) -> np.ndarray:
    chunk = np.asarray(chunk)
    if chunk.ndim != 2 or chunk.shape[-1] < _fetch.ACTION_DIM:
        raise ValueError(
            f"act_fn returned a chunk of shape {list(chunk.shape)}; expected [steps, >= {_fetch.ACTION_DIM}]"
        )
    return chunk[:, : _fetch.ACTION_DIM]


def run_task(
    act_fn: ActFn,
    task_name: str,
    episodes: int,
    *,
    exec_steps: int,
    executor: str = "none",
    blend_steps: int = 2,
    image_size: int = 128,
    seed0: int = EVAL_SEED0,
    record: int = 0,
    on_done: Callable[[bool], None] | None = None,
) -> dict:
    """`episodes` lock-step episodes of one task -> {"success": rate, "successes": [bool], "seeds", "steps",
    "frames", "replans"}; `executor` is a `serving.executor` mode (see `executor_config`)."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor={executor!r}; expected one of {EXECUTORS}")
    if exec_steps < 1:
        raise ValueError(f"exec_steps={exec_steps} must be >= 1")
    views = actor_views(act_fn)
    envs = [_fetch.FetchEnv(task_name, image_size=image_size, views=views) for _ in range(episodes)]
    seeds = [seed0 + i for i in range(episodes)]
    try:
        obs = [e.reset(s) for e, s in zip(envs, seeds)]
        frames = [[_frame(o, views)] if i < record else None for i, o in enumerate(obs)]
        done = [False] * episodes
        success = [False] * episodes
        exs: list[_executor.ChunkExecutor] = []
        replans, tick = 0, 0
        while not all(done):
            # Lock-step: every episode re-plans at the same steps; the executors share one horizon.
            if not exs or exs[0].needs_chunk(tick):
                # Every episode's latest observation (finished ones too): a constant batch compiles the policy once.
                chunks = [_check_chunk(c) for c in act_fn(obs)]
                if not exs:
                    cfg = executor_config(executor, len(chunks[0]), exec_steps, blend_steps=blend_steps)
                    exs = [_executor.ChunkExecutor(cfg) for _ in envs]
                    dtype = chunks[0].dtype  # the executor computes in float64; commands go out as the policy's
                for ex, chunk in zip(exs, chunks):
                    ex.add_chunk(chunk, t_obs=tick)
                replans += 1
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                obs[i], ok = env.step(exs[i].command(tick).astype(dtype))
                if frames[i] is not None:
                    frames[i].append(_frame(obs[i], views))
                if ok or env.done:
                    success[i], done[i] = ok, True
                    if on_done is not None:
                        on_done(ok)
            tick += 1
        return {
            "replans": replans,
            "success": float(np.mean(success)),
            "successes": success,
            "seeds": seeds,
            "steps": [e.steps for e in envs],
            "frames": [f for f in frames if f is not None],
        }
    finally:
        for e in envs:
            e.close()


def run_episodes(
    act_fn: ActFn,
    tasks: Sequence[str],
    episodes: int,
    *,
    exec_steps: int,
    executor: str = "none",
    blend_steps: int = 2,
    image_size: int = 128,
    seed0: int = EVAL_SEED0,
    gif_dir: str | None = None,
    gifs: int = 2,
    progress: bool = True,
) -> dict:
    """Every task's episodes -> {"success": {task: rate}, "mean": x, "episodes": n, "exec": k, "executor": mode,
    "details": ...}."""
    tasks = _fetch.parse_tasks(tasks)
    pbar = None
    if progress:
        from tqdm import tqdm

        pbar = tqdm(total=len(tasks) * episodes, desc="sim eval", unit="ep", dynamic_ncols=True, file=sys.stderr)
    res, details = {}, {}
    wins = [0]
    t0 = time.time()
    try:
        for name in tasks:

            def on_done(ok, name=name):
                wins[0] += ok
                if pbar is not None:
                    pbar.update(1)
                    pbar.set_postfix(task=name, success=f"{wins[0]}/{pbar.n}")

            out = run_task(
                act_fn,
                name,
                episodes,
                exec_steps=exec_steps,
                executor=executor,
                blend_steps=blend_steps,
                image_size=image_size,
                seed0=seed0,
                record=gifs if gif_dir else 0,
                on_done=on_done,
            )
            res[name] = out["success"]
            details[name] = {
                "successes": [int(x) for x in out["successes"]],
                "steps": out["steps"],
                "replans": out["replans"],
            }
            if gif_dir:
                os.makedirs(gif_dir, exist_ok=True)
                for i, fr in enumerate(out["frames"]):
                    tag = "success" if out["successes"][i] else "fail"
                    _write_gif(os.path.join(gif_dir, f"{name}_seed{out['seeds'][i]}_{tag}.gif"), fr)
    finally:
        if pbar is not None:
            pbar.close()
    return {
        "success": res,
        "mean": float(np.mean(list(res.values()))),
        "episodes": episodes,
        "exec": exec_steps,
        "executor": executor,
        "views": list(actor_views(act_fn)),
        "seconds": round(time.time() - t0, 1),
        "details": details,
    }


class PolicyActor:
    """`ActFn` over an X-VLA `Policy`: Fetch observations -> the domain's proprio layout -> `predict_batch`.

    Batches are padded to `batch_size` (repeating the last observation) so the sampler compiles once.
    """

    def __init__(self, policy, domain: str | int | None = None, *, num_steps: int = 10, batch_size: int = 1):
        from xvla_jax.data import config as _data_config

        self.policy, self.num_steps, self.batch_size = policy, int(num_steps), int(batch_size)
        dom = policy.domain(domain if domain is not None else min(d.domain_id for d in policy.domains.values()))
        self.domain = dom.name
        specs = {d["name"]: d for d in ((policy.meta.get("data") or {}).get("domains") or ())}
        if dom.name not in specs:
            raise ValueError(f"checkpoint meta has no data spec for domain {dom.name!r}; cannot build its proprio")
        self.spec = _data_config.DomainSpec.from_dict(specs[dom.name])
        self.views = _fetch.parse_views(self.spec.cameras)  # the cameras the domain was trained on

    def proprio(self, state: np.ndarray) -> np.ndarray:
        from xvla_jax.data import rlds as _rlds

        return _rlds.standardize_proprio(self.spec, np.asarray(state, np.float64), where="fetch state: ")

    def __call__(self, observations: Sequence[dict]) -> list[np.ndarray]:
        obs = [
            {
                "images": [o[v] for v in self.views],
                "instruction": o["instruction"],
                "proprio": self.proprio(o["state"]),
                "domain": self.domain,
            }
            for o in observations
        ]
        out = []
        for lo in range(0, len(obs), self.batch_size):
            part = obs[lo : lo + self.batch_size]
            pad = part + [part[-1]] * (self.batch_size - len(part))
            out += self.policy.predict_batch(pad, num_steps=self.num_steps)[: len(part)]
        return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--tasks", default=",".join(_fetch.DEFAULT_TASKS), help=f"comma list of {sorted(_fetch.TASKS)}")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task (seeds 10000..)")
    p.add_argument("--exec", type=int, default=4, dest="exec_steps", help="actions executed per predicted chunk")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="none",
        help="how chunks become env actions (serving.executor): none = first --exec actions of each chunk",
    )
    p.add_argument("--blend-steps", type=int, default=2, help="blend executor: cross-fade length in env steps")
    p.add_argument("--num-steps", type=int, default=10, help="flow-matching sampler steps")
    p.add_argument("--size", type=int, default=128, help="rendered image size (the policy resizes)")
    p.add_argument("--domain", default=None, help="domain name or id (default: the checkpoint's lowest id)")
    p.add_argument("--gifs", type=int, default=2, help="episodes per task written as GIFs (0: none)")
    p.add_argument("--seed", type=int, default=0, help="policy noise seed")
    p.add_argument(
        "--noise-scale", type=float, default=1.0, help="sampler noise multiplier (1 = the reference, 0 = deterministic)"
    )
    p.add_argument("--json", action="store_true", help="print the result as a JSON last line")
    a = p.parse_args(argv)
    from xvla_jax import policy as _policy

    pol = _policy.Policy.from_checkpoint(a.workdir, a.step, seed=a.seed, noise_scale=a.noise_scale)
    step = pol.meta.get("step")
    actor = PolicyActor(pol, a.domain, num_steps=a.num_steps, batch_size=a.episodes)
    tag = f"step_{step}" + (f"_{a.executor}" if a.executor != "none" else "")
    tag += f"_noise{a.noise_scale:g}" if a.noise_scale != 1.0 else ""
    gif_dir = os.path.join(os.path.abspath(a.workdir), "sim_eval", tag) if a.gifs > 0 else None
    res = run_episodes(
        actor,
        a.tasks,
        a.episodes,
        exec_steps=a.exec_steps,
        executor=a.executor,
        blend_steps=a.blend_steps,
        image_size=a.size,
        gif_dir=gif_dir,
        gifs=a.gifs,
    )
    res["step"], res["noise_scale"] = step, a.noise_scale
    for k, v in res["success"].items():
        print(f"step {step} success {k}: {v:.3f}")
    print(
        f"step {step} success mean: {res['mean']:.3f} ({a.episodes} episodes per task, exec {a.exec_steps}, "
        f"executor {a.executor}, noise scale {a.noise_scale:g})"
    )
    if gif_dir:
        print(f"GIFs: {gif_dir}")
    if a.json:
        print(json.dumps({k: v for k, v in res.items() if k != "details"}), flush=True)
    return res


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main(sys.argv[1:])
