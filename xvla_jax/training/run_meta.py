"""What a training run records about itself: the checkpoint `meta` and the notice when a resume changes the LR.

`meta` carries what evaluation and serving need to rebuild the run without its config file: the model config,
the resolved data config, the domain registry (id, action space, standardization, normalization stats), the
tokenizer (copied into the workdir), package versions, the full trainer config and the LoRA recipe.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from typing import Any

from xvla_jax import checkpoint as _checkpoint
from xvla_jax import distributed as _distributed
from xvla_jax.data import config as _data_config
from xvla_jax.data import pipeline as _pipeline
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import optimizer as _optimizer

SCHEDULE_KEYS = ("lr", "learning_coef", "warmup_steps", "freeze_steps", "use_cosine_decay", "min_lr_ratio")


def build_meta(exp: _experiment.Experiment, dcfg: _data_config.DataConfig | None, workdir: str) -> dict[str, Any]:
    domains = None
    tok = None
    if dcfg is not None:
        need = any(d.normalize for d in dcfg.domains)
        stats = _pipeline.domain_stats(dcfg) if need else {}
        domains = _pipeline.describe(dcfg)  # id, action space, standardize(+kwargs), normalize, hz, qdur, ...
        for name, entry in domains.items():
            entry["stats"] = stats.get(name)
        tok = copy_tokenizer(dcfg.tokenizer_path, workdir)
    meta = {
        "model": exp.model.to_dict(),
        "data": dcfg.to_dict() if dcfg is not None else None,
        "domains": domains,
        "tokenizer": tok,
        "versions": _checkpoint.versions(),
        "source": "train",
        "config": dict(exp.config),
    }
    if exp.lora is not None:
        meta["lora"] = {
            "rank": exp.lora.config.rank,
            "alpha": exp.lora.config.alpha,
            "adapters_only": exp.lora.adapters_only,
            "base": {
                "workdir": os.path.abspath(exp.init.workdir) if exp.init.workdir else None,
                "step": -1 if exp.init.step is None else exp.init.step,
            },
        }
    return meta


def copy_tokenizer(path: str, workdir: str) -> str | None:
    """Copy the tokenizer files to `<workdir>/assets/tokenizer`; returns that path relative to the workdir."""
    if not path:
        return None
    rel = os.path.join("assets", "tokenizer")
    dst = os.path.join(workdir, rel)
    if _distributed.is_main_process():
        os.makedirs(dst, exist_ok=True)
        src_files = [path] if os.path.isfile(path) else [os.path.join(path, f) for f in os.listdir(path)]
        for f in src_files:
            if os.path.isfile(f):
                shutil.copy2(f, os.path.join(dst, os.path.basename(f)))
    return rel


def schedule_notice(prev_config: Mapping[str, Any] | None, ocfg: _optimizer.OptimizerConfig) -> str | None:
    """A start-up line when a resumed run's LR schedule differs from the one the checkpoint was trained with."""
    if not prev_config:
        return None
    prev_opt = dict(prev_config.get("optimizer") or {})
    prev_total = int(prev_opt.get("total_steps") or prev_config.get("num_steps") or 0)
    now = ocfg.schedule
    changed = {
        k: (prev_opt[k], getattr(now, k)) for k in SCHEDULE_KEYS if k in prev_opt and prev_opt[k] != getattr(now, k)
    }
    cosine = now.use_cosine_decay or bool(prev_opt.get("use_cosine_decay"))  # a constant LR has no length
    if cosine and prev_total and prev_total != now.total_steps:
        changed["total_steps"] = (prev_total, now.total_steps)
    if not changed:
        return None
    what = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items())
    return (
        f"WARNING: LR schedule changed on resume ({what}): the learning rate from here on follows the new "
        f"schedule, not the one this checkpoint was trained with (set optimizer.total_steps to keep it)"
    )
