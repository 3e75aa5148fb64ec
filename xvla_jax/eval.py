"""Validation l1 of sampled action chunks on held-out episodes, per domain (the paper's pretraining metric).

    python -m xvla_jax.eval --workdir /tmp/demo [--step N] [--batch-size 16] [--num-batches 8] [--json]

Restores params + meta only (no optimizer or data state) on the local devices, rebuilds the model and the data
config from `meta`, and samples 10-step chunks. With `--json` the last line is
`{"step": N, "l1": {"<domain>": x, ..., "mean": x}, "baselines": {"hold_pose": {...}, "mean_chunk": {...}}}`:
beside the model, two baselines on the same samples: hold the current pose (a zero command for `delta`
domains) and predict the training mean action at every step. Every held-out sample counts (the last, smaller batch is
padded and masked); no held-out samples at all is an error. Without `--step` a damaged newer checkpoint is
skipped with a warning; a damaged `--step` is an error naming the intact steps. Errors: one line, exit code 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from xvla_jax import allocator, distributed, user_errors
from xvla_jax import loading as _loading
from xvla_jax import sharding as _sharding
from xvla_jax.data import config as _data_config
from xvla_jax.data import normalize as _normalize
from xvla_jax.data import pipeline as _pipeline
from xvla_jax.models import config as _model_config
from xvla_jax.training import data_setup as _data_setup
from xvla_jax.training import evaluation as _evaluation
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import optimizer as _optimizer
from xvla_jax.training import state as _state
from xvla_jax.training import step as _step


def _eval_setup(mcfg: _model_config.XVLAConfig, meta: Mapping[str, Any], state=None, *, mesh=None) -> _state.Setup:
    """The sharded setup of a checkpoint's model on `mesh` (default: a data-parallel mesh of the run's devices),
    with the run's sharding rules (`meta["config"]`); the optimizer is never used.

    A `loading.Placement` (with `mesh` bound): `loading.load` places each step it tries in the setup built for
    that step, and hands back the loaded step's setup as `Loaded.placed`.
    """
    del state  # the setup derives the shapes from `mcfg`
    cfg = meta.get("config") or {}
    if mesh is None:
        n = int(cfg.get("mesh_devices") or 0)
        mesh = _sharding.make_mesh([("data", -1)], devices=jax.devices()[:n] if n else None)
    return _state.setup(
        mcfg,
        _optimizer.OptimizerConfig(),
        mesh,
        [tuple(r) for r in cfg.get("sharding_rules", _sharding.DEFAULT_RULES)],
        min_bytes=int(cfg.get("sharding_min_bytes", _sharding.DEFAULT_MIN_BYTES)),
        replicate=cfg.get("sharding_replicate", _sharding.DEFAULT_REPLICATE),
    )


def evaluate_workdir(
    workdir: str,
    step: int | None = None,
    *,
    batch_size: int | None = None,
    num_batches: int | None = None,
    num_steps: int = 10,
    mesh=None,
) -> dict:
    """`{"step": N, "l1": {domain: x, "mean": x}}` for a checkpoint in `workdir`."""
    loaded = _loading.load(workdir, step, place=functools.partial(_eval_setup, mesh=mesh))
    setup, meta, mcfg = loaded.placed, loaded.meta, loaded.cfg
    cfg = meta.get("config") or {}
    seed = int(cfg.get("seed", 0))
    ev = cfg.get("eval", {})
    batch_size = int(batch_size or ev.get("batch_size", 8))
    num_batches = int(num_batches or ev.get("num_batches", 4) or 4)
    if batch_size % setup.mesh.size:
        batch_size = max(setup.mesh.size, batch_size - batch_size % setup.mesh.size)
    local = batch_size // jax.process_count()
    eval_fn = _step.compile_eval_step(setup, batch_size, num_steps=num_steps)
    evc = _experiment.EvalConfig(
        batch_size=batch_size,
        num_batches=num_batches,
        num_steps=num_steps,
        frames_per_episode=ev.get("frames_per_episode"),  # None (a run without an eval config): the data's
    )
    dcfg = _data_config.DataConfig.from_dict(meta["data"]) if meta.get("data") is not None else None
    names = _data_setup.domain_names(mcfg, dcfg)
    batches = list(_data_setup.eval_iterator(evc, mcfg, dcfg, local, seed=seed))  # read once: model + baselines
    l1 = _evaluation.evaluate(setup, eval_fn, loaded.params, batches, names, seed, batch_size=local)
    res = {"step": loaded.step, "l1": l1}
    if dcfg is not None:
        res["baselines"] = baseline_l1(batches, dcfg, _pipeline.domain_stats(dcfg), mcfg)
    return res


def baseline_l1(batches, dcfg, stats: dict, mcfg) -> dict[str, dict[str, float]]:
    """Per-domain l1 (masked like the model's) of "hold_pose" and "mean_chunk" in the model's output space.

    hold_pose: the current proprio repeated over the chunk (absolute domains; it must share the action layout),
    a zero command for `action_kind="delta"` domains. mean_chunk: the training mean action at every step.
    """
    specs = {d.domain_id: d for d in dcfg.domains}
    sums: dict[str, dict[str, float]] = {"hold_pose": {}, "mean_chunk": {}}
    counts: dict[str, int] = {}
    for b in batches:
        acts, mask = np.asarray(b.actions, np.float32), np.asarray(b.action_mask, bool)
        if mcfg.action_mode == "auto":
            mask = mask & (np.arange(mask.shape[-1]) < mcfg.real_action_dim)
        for i, dom_id in enumerate(np.asarray(b.observation.domain_id)):
            spec = specs[int(dom_id)]
            st, mode = stats[spec.name], spec.normalize_mode
            nmask = _normalize.default_mask(spec.action_mode, spec.real_action_dim)

            def to_out(x, st=st, nmask=nmask, mode=mode):  # raw aligned values -> the model's output space
                return _normalize.normalize(x, st["actions"], nmask, mode) if mode else x

            if spec.action_kind == "delta":
                hold = to_out(np.zeros(acts.shape[-1], np.float32))
            else:
                p = np.asarray(b.observation.proprio[i], np.float32)
                hold = to_out(_normalize.unnormalize(p, st["proprio"], nmask, mode) if mode else p)
            guesses = {"hold_pose": hold, "mean_chunk": to_out(np.asarray(st["actions"]["mean"], np.float32))}
            m = mask[i].astype(np.float32)
            for k, g in guesses.items():
                err = float(np.sum(np.abs(g[None, :] - acts[i]) * m) / max(float(m.sum()), 1.0))
                sums[k][spec.name] = sums[k].get(spec.name, 0.0) + err
            counts[spec.name] = counts.get(spec.name, 0) + 1
    out = {}
    for k, per in sums.items():
        out[k] = {n: per[n] / counts[n] for n in sorted(per)}
        if out[k]:
            out[k]["mean"] = float(np.mean(list(out[k].values())))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest that restores)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the run's eval.batch_size")
    p.add_argument("--num-batches", type=int, default=None, help="default: the run's eval.num_batches")
    p.add_argument("--num-steps", type=int, default=10, help="sampler steps")
    p.add_argument("--json", action="store_true", help="print the result as a JSON last line")
    p.add_argument("--debug", action="store_true", help="full tracebacks for checkpoint/data errors (XVLA_DEBUG=1)")
    a = p.parse_args(argv)
    for name in ("batch_size", "num_batches", "num_steps"):
        v = getattr(a, name)
        if v is not None and v < 1:
            p.error(f"--{name.replace('_', '-')}={v}: expected >= 1")
    if not os.path.isdir(a.workdir):
        p.error(f"--workdir {a.workdir} does not exist")
    return user_errors.run(lambda: _run(a), prog="xvla_jax.eval", debug=a.debug)


def _run(a: argparse.Namespace) -> dict:
    distributed.initialize()
    res = evaluate_workdir(a.workdir, a.step, batch_size=a.batch_size, num_batches=a.num_batches, num_steps=a.num_steps)
    if jax.process_index() == 0:
        base = res.get("baselines") or {}
        for k, v in res["l1"].items():
            extra = "".join(f", {b} {base[b][k]:.4f}" for b in ("hold_pose", "mean_chunk") if k in base.get(b, {}))
            print(f"step {res['step']} l1 {k}: {v:.4f}" + (f" (baselines{extra[1:]})" if extra else ""))
        if a.json:
            print(json.dumps(res), flush=True)
    return res


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main(sys.argv[1:])
