"""Soft-prompt retrieval for a new embodiment (the paper's suggested next step, §4 discussion).

    python -m xvla_jax.prompts retrieve --workdir PRETRAINED --data CONFIG_OR_DATASET [--domain NAME] [--shots 8]
        [--frames 8] [--seeds 4] [--step S] [--out PATH] [--json]

For one new domain (a `DomainSpec` of the data config `--data`: a `data_config.json`, or a directory holding
one), every domain the pretrained run trained is scored by the pretrained model's flow-matching loss on `--shots`
episodes of the new data (`--frames` evenly spaced frames each) with that domain's id, i.e. with its soft prompts
and its domain-aware action encoder/decoder. Every candidate sees the same samples, flow times and noise (`--seeds`
draws per batch), so the ranking compares domains, not draws. The new domain's own, untrained row (when the
model has one) is scored too, as the "fresh" baseline. The new data is processed with the pretrained run's image
size, views, text length and tokenizer.

Prints the ranking and writes the fine-tuning initialisation (default `<workdir>/retrieval-<domain>.json`):
`{"init_workdir", "init_step", "new_domain": {name, domain_id}, "ranking": [{domain, domain_id, loss}, ...],
"best": {...}, "copy_domains": {"<new id>": <best id>}}`, which `configs/finetune.py:init_from=retrieved,
retrieval=PATH` reads: the new domain's prompt rows and action encoder/decoder rows start as the best domain's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from xvla_jax import allocator, xla_compile
from xvla_jax import loading as _loading
from xvla_jax.data import config as _dconfig
from xvla_jax.data import pipeline

FRESH = "(fresh row)"


def load_data_config(data: str) -> dict:
    """A DataConfig dict from a `data_config.json` path or a directory containing one."""
    path = os.path.join(data, "data_config.json") if os.path.isdir(data) else data
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"--data {data!r}: no data config (a DataConfig JSON such as <dir>/data_config.json that "
            f"`python -m xvla_jax.data.synthetic` writes; LeRobot datasets need one naming format='lerobot')"
        )
    with open(path) as f:
        return json.load(f)


def new_domain_config(data: Mapping[str, Any], meta: Mapping[str, Any], workdir: str, domain: str | None = None):
    """(DataConfig of the new domain, processed like the pretrained run, reading every episode of its split)."""
    doms = list(data.get("domains") or [])
    if domain is not None:
        doms = [d for d in doms if d.get("name") == domain]
        if not doms:
            raise KeyError(
                f"--domain {domain!r} is not in the data config; domains: {[d.get('name') for d in data['domains']]}"
            )
    elif len(doms) != 1:
        raise ValueError(
            f"the data config has {len(doms)} domains {[d.get('name') for d in doms]}; pick one with --domain"
        )
    spec = dict(doms[0])
    spec["eval_split"] = spec.get("split", "train")  # the shots come from the training split, in order
    pre = meta.get("data") or {}
    model = meta["model"]
    tok = meta.get("tokenizer") or pre.get("tokenizer_path")
    if tok and not os.path.isabs(tok):
        tok = os.path.join(workdir, tok)
    return _dconfig.DataConfig(
        domains=(_dconfig.DomainSpec.from_dict(spec),),
        tokenizer_path=tok or data["tokenizer_path"],
        image_size=model["image_size"],
        num_views=model["num_views"],
        text_len=model["text_len"],
        chunk_len=pre.get("chunk_len", 30),
        color_jitter=False,
    )


def shot_batches(dcfg, shots: int, frames: int) -> list:
    """`shots` batches of `frames` samples: the first episodes of the split, evenly spaced frames each."""
    it = pipeline.make_eval_iterator(dcfg, batch_size=frames, frames_per_episode=frames, max_batches=shots)
    batches = list(it)
    if not batches:
        raise ValueError(f"domain {dcfg.domains[0].name!r}: no samples ({frames} frames per episode wanted)")
    return batches


def loss_fn(model):
    """jitted (batch, domain_id, rng) -> mean flow-matching loss with every sample's domain id replaced."""
    import jax.numpy as jnp
    from flax import nnx

    graphdef, state = nnx.split(model)

    def f(state, batch, domain_id, rng):
        m = nnx.merge(graphdef, state)
        obs = batch.observation.replace(domain_id=jnp.full_like(batch.observation.domain_id, domain_id))
        loss, _ = m.compute_loss(rng, batch.replace(observation=obs), train=False)
        return jnp.mean(loss)

    f = xla_compile.jit(f)
    return lambda batch, domain_id, rng: float(f(state, batch, domain_id, rng))


def score(loss, batches: Sequence, candidates: Mapping[str, int], seeds: int = 4) -> dict[str, float]:
    """{candidate: mean loss} over batches x seeds; candidate-independent (common) rngs per (batch, seed)."""
    import jax

    keys = [[jax.random.key(1000 * b + s) for s in range(seeds)] for b in range(len(batches))]
    return {
        name: float(np.mean([loss(batch, did, k) for batch, ks in zip(batches, keys) for k in ks]))
        for name, did in candidates.items()
    }


def retrieve(
    workdir: str,
    data: str,
    *,
    domain: str | None = None,
    shots: int = 8,
    frames: int = 8,
    seeds: int = 4,
    step: int | None = None,
    out: str | None = None,
) -> dict:
    """Ranks the pretrained domains for the new domain; writes and returns the initialisation dict."""
    loaded = _loading.load(workdir, step)
    model, meta = loaded.model(), loaded.meta
    dcfg = new_domain_config(load_data_config(data), meta, workdir, domain)
    spec = dcfg.domains[0]
    trained = {n: int(d["domain_id"]) for n, d in (meta.get("domains") or {}).items()}
    if not trained:
        raise ValueError(f"{workdir}: the checkpoint's meta lists no trained domains (a fake-data run?)")
    candidates = dict(sorted(trained.items(), key=lambda kv: kv[1]))
    num_rows = model.cfg.transformer.num_domains
    if spec.domain_id >= num_rows:
        raise ValueError(
            f"new domain {spec.name!r} has domain_id {spec.domain_id}; the model has {num_rows} rows "
            f"(0..{num_rows - 1}): pick a free row for fine-tuning"
        )
    if spec.domain_id not in trained.values():
        candidates[FRESH] = spec.domain_id
    batches = shot_batches(dcfg, shots, frames)
    losses = score(loss_fn(model), batches, candidates, seeds)
    ranking = [
        {"domain": n, "domain_id": candidates[n], "loss": round(losses[n], 6)} for n in sorted(losses, key=losses.get)
    ]
    best = next(r for r in ranking if r["domain"] != FRESH)
    res = {
        "init_workdir": os.path.abspath(workdir),
        "init_step": int(meta.get("step", -1)),
        "new_domain": {"name": spec.name, "domain_id": spec.domain_id},
        "shots": {"batches": len(batches), "samples": int(sum(b.actions.shape[0] for b in batches)), "seeds": seeds},
        "ranking": ranking,
        "best": best,
        "copy_domains": {str(spec.domain_id): best["domain_id"]},
    }
    out = out or os.path.join(workdir, f"retrieval-{spec.name}.json")
    with open(out + ".tmp", "w") as f:
        json.dump(res, f, indent=1)
    os.replace(out + ".tmp", out)
    res["path"] = out
    return res


def format_table(res: Mapping[str, Any]) -> str:
    nd = res["new_domain"]
    lines = [
        (
            f"prompt retrieval for {nd['name']!r} (id {nd['domain_id']}), {res['shots']['samples']} samples x "
            f"{res['shots']['seeds']} seeds:"
        ),
        f"  {'rank':<5}{'domain':<24}{'id':>4}{'loss':>12}",
    ]
    for i, r in enumerate(res["ranking"], 1):
        lines.append(f"  {i:<5}{r['domain']:<24}{r['domain_id']:>4}{r['loss']:>12.5f}")
    lines.append(
        f"init: copy domain {res['best']['domain_id']} ({res['best']['domain']!r}) -> {nd['domain_id']}; "
        f"fine-tune with configs/finetune.py:init_from=retrieved,retrieval={res.get('path', 'PATH')}"
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("retrieve", help="rank pretrained domains' prompts for a new domain")
    r.add_argument("--workdir", required=True, help="the pretrained run (checkpoint with meta)")
    r.add_argument("--data", required=True, help="data_config.json (or its directory) naming the new domain")
    r.add_argument("--domain", default=None, help="which domain of --data (needed when it lists several)")
    r.add_argument("--shots", type=int, default=8, help="episodes of the new data")
    r.add_argument("--frames", type=int, default=8, help="frames per episode")
    r.add_argument("--seeds", type=int, default=4, help="flow-time/noise draws per batch")
    r.add_argument("--step", type=int, default=None)
    r.add_argument("--out", default=None, help="output JSON (default <workdir>/retrieval-<domain>.json)")
    r.add_argument("--json", action="store_true", help="print the result as JSON (last line)")
    a = p.parse_args(argv)
    res = retrieve(
        a.workdir, a.data, domain=a.domain, shots=a.shots, frames=a.frames, seeds=a.seeds, step=a.step, out=a.out
    )
    print(format_table(res))
    if a.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    sys.exit(main())
