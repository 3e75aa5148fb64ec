"""Pictures of a training run: curves, predicted vs ground-truth action chunks, the soft prompts; one HTML page.

    python -m xvla_jax.plot --workdir W [--step S] [--out W/plots] [--samples 3] [--seeds 4] [--dims 10]

Writes PNGs (matplotlib, Agg: no display needed) and `index.html` showing them, into `--out` (default
`<workdir>/plots`):
  curves.png      training curves from `metrics.jsonl`: loss parts, learning rates, grad/param norm, eval l1
                  per domain
  chunks_<d>.png  per domain, a few held-out samples: each action dim over the chunk, ground truth (black) and
                  `--seeds` sampled chunks (coloured), in the domain's aligned (unnormalized) action space
  prompts_tsne.png  every soft-prompt token of the trained domains in 2-D (t-SNE, scikit-learn), by domain
  prompts_cosine.png  domain x domain cosine similarity of the mean prompts
The rollout GIFs of `python -m xvla_jax.sim.eval` (`<workdir>/sim_eval/step_*/*.gif`) are shown on the page;
other outputs are linked under "Other outputs": `<workdir>/eval*.json` (e.g. `python -m xvla_jax.eval --json >
W/eval.json`) and anything a command adds with `register(workdir, path, title)`. Needs the `plot` extra:
`pip install 'xvla_jax[plot]'`.
"""

from __future__ import annotations

import argparse
import glob
import html
import json
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from xvla_jax import allocator
from xvla_jax import checkpoint as _checkpoint
from xvla_jax import loading as _loading
from xvla_jax import normalization as _normalization
from xvla_jax import sampler as _sampler
from xvla_jax.data import config as _dconfig
from xvla_jax.data import pipeline
from xvla_jax.registry import Domain

LINKS_FILE = "plot_links.json"
MAX_GIFS = 24
EE6D_NAMES = [f"{a}{n}" for a in ("", "R.") for n in ("x", "y", "z", "r0", "r1", "r2", "r3", "r4", "r5", "grip")]


def _plt():
    try:
        import matplotlib
    except ImportError as e:
        raise ImportError("python -m xvla_jax.plot needs matplotlib: pip install 'xvla_jax[plot]'") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_metrics(path: str) -> list[dict]:
    """The JSON lines of `metrics.jsonl` (a torn last line from a crash is skipped)."""
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def _series(rows: Sequence[Mapping], key: str) -> tuple[np.ndarray, np.ndarray]:
    pts = sorted((r["step"], r[key]) for r in rows if key in r and "step" in r)
    return np.asarray([p[0] for p in pts]), np.asarray([p[1] for p in pts], np.float64)


def curve_groups(rows: Sequence[Mapping]) -> dict[str, list[str]]:
    """{panel title: metric keys} for the keys present in `rows`."""
    keys = sorted({k for r in rows for k in r if k != "step"})
    groups = {
        "loss": [k for k in keys if k.startswith("train/") and "loss" in k],
        "learning rate": [k for k in keys if k.startswith("train/lr/")],
        "norms": [k for k in keys if k in ("train/grad_norm", "train/param_norm")],
        "eval l1 (sampled chunks)": [k for k in keys if k.startswith("eval/")],
    }
    used = {k for v in groups.values() for k in v}
    other = [k for k in keys if k.startswith("train/") and k not in used and not k.startswith("train/time")]
    if other:
        groups["other train metrics"] = other
    return {t: ks for t, ks in groups.items() if ks}


def plot_curves(rows: Sequence[Mapping], path: str) -> dict[str, list[str]]:
    """Training curves into `path`; returns the panels drawn ({title: keys})."""
    plt = _plt()
    groups = curve_groups(rows)
    if not groups:
        raise ValueError("metrics.jsonl has no train/ or eval/ metrics to plot")
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.2), squeeze=False)
    for ax, (title, keys) in zip(axes[0], groups.items()):
        for k in keys:
            x, y = _series(rows, k)
            ax.plot(x, y, label=k.split("/", 1)[1], marker="o" if len(x) < 20 else None, ms=3)
        if title in ("loss", "norms") and all(np.all(_series(rows, k)[1] > 0) for k in keys):
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return groups


def prompt_maps(table: np.ndarray, names: Mapping[str, int], tsne_path: str, cosine_path: str, seed: int = 0) -> dict:
    """t-SNE of every prompt token of the named domains and the cosine similarity of their mean prompts.

    `table` is the soft-prompt table `[k, length, d]`; returns {"names", "cosine" [n, n], "xy" [n * length, 2],
    "labels"} (the numbers drawn).
    """
    from sklearn.manifold import TSNE

    plt = _plt()
    order = sorted(names, key=lambda n: names[n])
    rows = np.asarray(table, np.float64)[[names[n] for n in order]]  # [n, length, d]
    n, length, _ = rows.shape
    tokens = rows.reshape(n * length, -1)
    labels = np.repeat(np.arange(n), length)
    perplexity = float(min(30.0, max(1.0, (len(tokens) - 1) / 3)))
    xy = TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(tokens)
    mean = rows.mean(1)
    unit = mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    cos = unit @ unit.T
    fig, ax = plt.subplots(figsize=(5, 4.2))
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    for i, name in enumerate(order):
        ax.scatter(*xy[labels == i].T, s=18, color=cmap(i % cmap.N), label=name)
    ax.set_title(f"soft prompts, t-SNE ({length} tokens per domain)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(tsne_path, dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(1.2 + 0.6 * n, 1.0 + 0.55 * n))
    im = ax.imshow(cos, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(n), order, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(n), order, fontsize=7)
    for i in range(n):
        for j in range(n):
            ax.text(j, i, f"{cos[i, j]:.2f}", ha="center", va="center", fontsize=6)
    fig.colorbar(im, ax=ax, fraction=0.046)
    ax.set_title("cosine similarity of mean prompts", fontsize=9)
    fig.tight_layout()
    fig.savefig(cosine_path, dpi=110)
    plt.close(fig)
    return {"names": order, "cosine": cos, "xy": xy, "labels": labels}


def action_dim_names(action_mode: str, real_dim: int) -> list[str]:
    return EE6D_NAMES if action_mode == "ee6d" else [f"a{i}" for i in range(real_dim)]


def pick_dims(truth: np.ndarray, mask: np.ndarray, max_dims: int) -> list[int]:
    """Action dims worth drawing: real (masked in) dims whose ground truth moves, else the first real ones."""
    real = [i for i in range(truth.shape[-1]) if mask[..., i].any()]
    moving = [i for i in real if np.ptp(truth[..., i]) > 1e-6]
    return (moving or real)[:max_dims]


def plot_chunks(
    truth: np.ndarray, preds: np.ndarray, dims: Sequence[int], dim_names: Sequence[str], path: str, title: str
) -> dict:
    """Ground-truth chunks `[s, t, a]` and sampled ones `[seeds, s, t, a]`: one row per sample, one column per dim.

    Returns {"l1": [s] mean abs error of the seed-mean, "spread": [s] mean std over seeds} (the drawn numbers).
    """
    plt = _plt()
    s, t = truth.shape[:2]
    fig, axes = plt.subplots(s, len(dims), figsize=(1.9 * len(dims), 1.6 * s + 0.4), squeeze=False)
    steps = np.arange(1, t + 1)
    for i in range(s):
        for j, d in enumerate(dims):
            ax = axes[i, j]
            for k in range(preds.shape[0]):
                ax.plot(steps, preds[k, i, :, d], color=f"C{k % 10}", alpha=0.6, lw=1)
            ax.plot(steps, truth[i, :, d], color="black", lw=1.6)
            if i == 0:
                ax.set_title(dim_names[d] if d < len(dim_names) else f"a{d}", fontsize=8)
            ax.tick_params(labelsize=6)
        axes[i, 0].set_ylabel(f"sample {i}", fontsize=7)
    fig.suptitle(f"{title}: ground truth (black) vs {preds.shape[0]} sampled chunks", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    sel = (slice(None), slice(None), list(dims))
    l1 = np.abs(preds.mean(0)[sel] - truth[sel]).mean(axis=(1, 2))
    return {"l1": l1, "spread": preds.std(0)[sel].mean(axis=(1, 2))}


def _links(workdir: str) -> list[dict]:
    f = os.path.join(workdir, LINKS_FILE)
    if not os.path.isfile(f):
        return []
    with open(f) as fh:
        return json.load(fh)


def register(workdir: str, path: str, title: str) -> None:
    """Adds `path` (e.g. an eval JSON, a sim-eval video) to the run's page under "Other outputs"."""
    f = os.path.join(workdir, LINKS_FILE)
    links = _links(workdir)
    links = [x for x in links if x["path"] != path] + [{"path": path, "title": title}]
    with open(f + ".tmp", "w") as fh:
        json.dump(links, fh, indent=1)
    os.replace(f + ".tmp", f)


def _other_outputs(workdir: str) -> list[dict]:
    links = _links(workdir)
    known = {x["path"] for x in links}
    for p in sorted(glob.glob(os.path.join(workdir, "eval*.json"))):
        if p not in known:
            links.append({"path": p, "title": os.path.basename(p)})
    return links


def write_page(out_dir: str, title: str, sections: Sequence[tuple[str, Sequence[str], str]], links: Sequence[dict]):
    """`index.html` with `sections` = [(heading, [png names], note)] and the other outputs' links."""
    parts = [
        f"<!doctype html><meta charset=utf-8><title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1400px;margin:auto}img{max-width:100%}</style>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    for heading, images, note in sections:
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        if note:
            parts.append(f"<p>{html.escape(note)}</p>")
        parts += [f'<p><img src="{html.escape(im)}" alt="{html.escape(im)}"></p>' for im in images]
    if links:
        parts.append("<h2>Other outputs</h2><ul>")
        for x in links:
            rel = os.path.relpath(x["path"], out_dir)
            parts.append(f'<li><a href="{html.escape(rel)}">{html.escape(x["title"])}</a></li>')
        parts.append("</ul>")
    path = os.path.join(out_dir, "index.html")
    with open(path, "w") as f:
        f.write("\n".join(parts) + "\n")
    return path


SampleFn = Callable[[Any, int], np.ndarray]  # (Batch, seed) -> sampled chunks [b, t, a]


def restore(workdir: str, step: int | None):
    """(model, meta) of a checkpoint on the first device."""
    loaded = _loading.load(workdir, step)
    return loaded.model(), loaded.meta


def sampler(model, num_steps: int = 10) -> SampleFn:
    """The project's compiled sampler over the model's params (compiled once per batch size)."""
    import jax
    from flax import nnx

    graphdef, params = nnx.split(model, nnx.Param)
    smp = _sampler.Sampler(graphdef, params, model.cfg)
    return lambda batch, seed: smp.sample(batch.observation, jax.random.key(seed), num_steps=num_steps)


def chunk_section(meta: Mapping, sample: SampleFn, out_dir: str, *, samples: int, seeds: int, max_dims: int):
    """One chunks_<domain>.png per domain with held-out samples; returns ([png names], {domain: numbers})."""
    dcfg = _dconfig.DataConfig.from_dict(meta["data"])
    stats = meta.get("stats") or {}
    pngs, numbers = [], {}
    for spec in dcfg.domains:
        one = dcfg.replace(domains=(spec,))
        try:
            batch = next(pipeline.make_eval_iterator(one, batch_size=samples, frames_per_episode=samples))
        except (StopIteration, ValueError):
            continue  # no held-out episodes for this domain
        dom = Domain.from_spec(spec, stats.get(spec.name))
        truth = _normalization.actions(np.asarray(batch.actions), dom)
        preds = np.stack([_normalization.actions(sample(batch, s), dom) for s in range(seeds)])
        dims = pick_dims(truth, np.asarray(batch.action_mask), max_dims)
        name = f"chunks_{spec.name}.png"
        nums = plot_chunks(
            truth,
            preds,
            dims,
            action_dim_names(spec.action_mode, spec.real_action_dim),
            os.path.join(out_dir, name),
            spec.name,
        )
        pngs.append(name)
        numbers[spec.name] = {k: np.asarray(v).round(4).tolist() for k, v in nums.items()}
    return pngs, numbers


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--step", type=int, default=None, help="checkpoint step for chunks and prompts (default latest)")
    p.add_argument("--out", default=None, help="output folder (default <workdir>/plots)")
    p.add_argument("--samples", type=int, default=3, help="held-out samples per domain")
    p.add_argument("--seeds", type=int, default=4, help="sampled chunks per sample")
    p.add_argument("--dims", type=int, default=10, help="action dims drawn per sample")
    p.add_argument("--num-steps", type=int, default=10, help="denoising steps")
    a = p.parse_args(argv)
    out = a.out or os.path.join(a.workdir, "plots")
    os.makedirs(out, exist_ok=True)
    sections, summary = [], {"out": out}
    mpath = os.path.join(a.workdir, "metrics.jsonl")
    if os.path.isfile(mpath):
        summary["curves"] = plot_curves(read_metrics(mpath), os.path.join(out, "curves.png"))
        sections.append(("Training curves", ["curves.png"], f"from {mpath}"))
    if _checkpoint.latest_step(a.workdir) is not None:
        model, meta = restore(a.workdir, a.step)
        step = meta.get("step")
        if meta.get("data"):
            pngs, nums = chunk_section(
                meta, sampler(model, a.num_steps), out, samples=a.samples, seeds=a.seeds, max_dims=a.dims
            )
            summary["chunks"] = nums
            sections.append(
                (
                    f"Predicted vs ground-truth chunks (step {step})",
                    pngs,
                    f"held-out samples, {a.seeds} seeds each, {a.num_steps} denoising steps",
                )
            )
        names = {n: int(d["domain_id"]) for n, d in (meta.get("domains") or {}).items()}
        if not names:  # fake-data runs: every row of the table
            names = {f"domain_{i}": i for i in range(model.cfg.transformer.num_domains)}
        table = np.asarray(model.transformer.soft_prompts.table[...], np.float64)
        res = prompt_maps(table, names, os.path.join(out, "prompts_tsne.png"), os.path.join(out, "prompts_cosine.png"))
        summary["prompt_cosine"] = {"names": res["names"], "matrix": res["cosine"].round(4).tolist()}
        sections.append((f"Soft prompts (step {step})", ["prompts_tsne.png", "prompts_cosine.png"], ""))
    gifs = sorted(glob.glob(os.path.join(a.workdir, "sim_eval", "step_*", "*.gif")))  # `python -m xvla_jax.sim.eval`
    if gifs:
        rel = [os.path.relpath(g, out) for g in gifs[-MAX_GIFS:]]
        sections.append(("Simulation rollouts (sim_eval)", rel, f"{len(gifs)} GIFs, the newest {len(rel)} shown"))
    if not sections:
        raise FileNotFoundError(f"{a.workdir}: neither metrics.jsonl nor a checkpoint to plot")
    summary["page"] = write_page(out, f"xvla_jax run {os.path.abspath(a.workdir)}", sections, _other_outputs(a.workdir))
    print(json.dumps({"page": summary["page"], "images": sorted(os.listdir(out))}))
    return summary


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
