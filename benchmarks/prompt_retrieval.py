"""Prompt retrieval on a synthetic mixture: a new domain that is a near copy of a pretrained one.

    python -m xvla_jax.train --config configs/demo.py --workdir workdir/demo          # the pretrained run
    python benchmarks/prompt_retrieval.py --pretrained workdir/demo --out workdir/retrieval [--steps 200]

The new domain ("new_euler", domain id 3, a row the pretrained run never trained) is the synthetic `synth_euler`
robot (same 30 Hz rate, action layout and gripper convention, same three cameras) with new episodes (another
seed), stored as a LeRobot v3.0 dataset (H.264 video) so it also exercises `data.lerobot`. Then:
  1. `prompts.retrieve` ranks the pretrained domains (and the fresh row) by flow-matching loss on 8 episodes;
  2. two fine-tuning runs of `configs/finetune.py:demo` on the new domain, identical but for the new domain's
     rows: `init_from=retrieved` (copied from the top-ranked domain) and fresh (`new_domain=3`);
  3. prints the ranking, the steps each run needs to reach a few training-loss levels, and writes
     `<out>/retrieval_curves.png` (training loss and eval l1 over steps, both runs) and `<out>/result.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from xvla_jax import config_defaults, plot, prompts, train
from xvla_jax.data import images, lerobot_writer, synthetic

NEW_ID = 3
CAMS = ("image", "wrist", "side")


def write_new_domain(out: str, tokenizer: str, *, episodes: int = 24, size: int = 32, seed: int = 7) -> str:
    """synth_euler episodes from a new seed as a LeRobot v3.0 dataset; returns its data_config.json."""
    dom = next(d for d in synthetic._domain_table(False) if d["name"] == "synth_euler")
    rng = np.random.default_rng(seed)
    eps = []
    for _ in range(episodes):
        steps = synthetic._episode(dom, rng, size, "png")
        a = np.stack([s["action"] for s in steps])
        ep = {"action": a, "observation.state": a, "task": steps[0]["language_instruction"]}
        for c in CAMS:
            ep[f"observation.images.{c}"] = np.stack([np.asarray(images.decode(s["observation"][c])) for s in steps])
        eps.append(ep)
    root = os.path.join(out, "new_euler")
    lerobot_writer.write_dataset(root, eps, version="v3.0", fps=30, codec="libx264", episodes_per_file=8)
    spec = {
        "name": "new_euler",
        "tfds_name": "new_euler",
        "data_dir": out,
        "format": "lerobot",
        "domain_id": NEW_ID,
        "control_hz": 30.0,
        "qdur": 1.0,
        "main_camera": "observation.images.image",
        "aux_cameras": [f"observation.images.{c}" for c in CAMS[1:]],
        "action_key": "action",
        "standardize": "ee_euler",
        "standardize_kwargs": {"gripper_invert": True},
        "eval_fraction": 0.15,
    }
    path = os.path.join(out, "data_config.json")
    with open(path, "w") as f:
        json.dump({"domains": [spec], "tokenizer_path": tokenizer}, f, indent=1)
    return path


def finetune(pretrained: str, data: str, workdir: str, steps: int, extra: str) -> list[dict]:
    c = config_defaults.finetune_config(f"demo,init={pretrained},data={data},{extra}")
    c.synthetic.dir = ""  # the new domain's data only
    c.num_steps, c.log_every, c.progress_bar = steps, 10, False
    c.eval.every, c.checkpoint.every = 50, steps
    train.main(c, workdir)
    return plot.read_metrics(os.path.join(workdir, "metrics.jsonl"))


def steps_to(rows: list[dict], level: float, key: str = "train/loss") -> int | None:
    for r in sorted((r for r in rows if key in r), key=lambda r: r["step"]):
        if r[key] <= level:
            return int(r["step"])
    return None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", required=True, help="a demo-config run (3 synthetic domains, 4 domain rows)")
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--shots", type=int, default=8)
    p.add_argument("--with-worst", action="store_true", help="a third run copying the last-ranked trained domain")
    a = p.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    data = write_new_domain(a.out, os.path.join(a.pretrained, "synthetic", "tokenizer"))
    res = prompts.retrieve(a.pretrained, data, shots=a.shots, out=os.path.join(a.out, "retrieval.json"))
    print(prompts.format_table(res), flush=True)
    runs = {
        "retrieved": finetune(
            a.pretrained,
            data,
            os.path.join(a.out, "ft_retrieved"),
            a.steps,
            f"init_from=retrieved,retrieval={res['path']}",
        ),
        "fresh": finetune(a.pretrained, data, os.path.join(a.out, "ft_fresh"), a.steps, f"new_domain={NEW_ID}"),
    }
    if a.with_worst:  # does the ranking matter, or does copying any trained domain's rows help as much?
        worst = [r for r in res["ranking"] if r["domain"] != prompts.FRESH][-1]
        runs[f"copy {worst['domain']}"] = finetune(
            a.pretrained,
            data,
            os.path.join(a.out, "ft_worst"),
            a.steps,
            f"new_domain={NEW_ID},copy_from={worst['domain_id']}",
        )
    fresh_losses = [r["train/loss"] for r in runs["fresh"] if "train/loss" in r]
    levels = sorted({round(float(np.quantile(fresh_losses, q)), 4) for q in (0.1, 0.3, 0.5)}, reverse=True)
    table = {lvl: {n: steps_to(rows, lvl) for n, rows in runs.items()} for lvl in levels}
    plt = plot._plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, rows in runs.items():
        for ax, key in zip(axes, ("train/loss", "eval/l1/new_euler")):
            x, y = plot._series(rows, key)
            ax.plot(x, y, label=name, marker="o" if key.startswith("eval") else None, ms=3)
    axes[0].set_yscale("log")
    for ax, t in zip(axes, ("training loss (new domain)", "held-out l1 of sampled chunks")):
        ax.set_title(t)
        ax.set_xlabel("fine-tuning step")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    png = os.path.join(a.out, "retrieval_curves.png")
    fig.savefig(png, dpi=110)
    out = {
        "ranking": res["ranking"],
        "best": res["best"],
        "steps_to_loss": {str(k): v for k, v in table.items()},
        "curves": {n: [(r["step"], r["train/loss"]) for r in rows if "train/loss" in r] for n, rows in runs.items()},
        "eval_l1": {
            n: [(r["step"], r["eval/l1/new_euler"]) for r in rows if "eval/l1/new_euler" in r]
            for n, rows in runs.items()
        },
        "plot": png,
    }
    with open(os.path.join(a.out, "result.json"), "w") as f:
        json.dump(out, f, indent=1)
    print("steps to reach a training loss (fine-tuning the new domain):")
    for lvl, v in table.items():
        print(f"  loss <= {lvl:<8} " + "  ".join(f"{n} {v[n]}" for n in runs))
    print(json.dumps({k: out[k] for k in ("best", "steps_to_loss", "plot")}))


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
