"""Initialising a run from a pretrained checkpoint (X-VLA's two-step adaptation; docs/xvla.md).

Parameters are taken from the checkpoint by path. The per-domain tables (soft prompts, action encoder/decoder:
`models.domain.DOMAIN_MODULES`) may differ in their number of rows (the fine-tuning config adds domains): overlapping rows come from the
checkpoint and the others from the fresh init. Then, per config, some domains' rows are reset to the fresh init
(`fresh_domains`) or copied from another domain's pretrained rows (`copy_domains`, e.g. a new robot starting
from a similar one). Any other shape difference is an error listing the parameters.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from xvla_jax import checkpoint as _checkpoint
from xvla_jax import pytree
from xvla_jax.models import domain as _domain


def _unflatten_like(flat: Mapping[str, Any], like: Any) -> Any:
    return jax.tree_util.tree_map_with_path(lambda p, _: flat[pytree.path_str(p)], like)


def needs_fresh_values(path: str) -> bool:
    """Whether `adapt` reads this parameter's fresh-init values (the per-domain tables) or only its shape."""
    return _domain.domain_module(path) is not None


def adapt(
    fresh: Any,
    pretrained: Any,
    *,
    fresh_domains: Sequence[int] = (),
    copy_domains: Mapping[int, int] | None = None,
    where: str = "init checkpoint",
) -> Any:
    """Host numpy pure dict: `pretrained` values mapped onto the structure/shapes of `fresh`.

    Only the per-domain tables of `fresh` are read for their values (rows the checkpoint lacks, `fresh_domains`);
    its other leaves may be shapes (`jax.ShapeDtypeStruct`, see `needs_fresh_values`).
    """
    f = pytree.tree_paths(fresh)
    p = {k: np.asarray(v) for k, v in pytree.tree_paths(pretrained).items()}
    tables = [k for k in f if needs_fresh_values(k)]
    f.update({k: np.asarray(f[k]) for k in tables})
    bad, missing = [], sorted(set(f) - set(p))
    out = {}
    for k, fv in f.items():
        if k not in p:
            continue
        pv = p[k]
        if pv.shape == fv.shape:
            out[k] = pv.copy()
        elif k in tables and pv.shape[1:] == fv.shape[1:]:
            v = fv.copy()
            n = min(pv.shape[0], fv.shape[0])
            v[:n] = pv[:n]
            out[k] = v
        else:
            bad.append(f"  {k}: checkpoint {pv.shape} vs config {fv.shape}")
    if bad or missing:
        msg = [f"{where} does not fit the model built from the config:"]
        if bad:
            msg += [f"{len(bad)} parameter(s) with different shapes:"] + bad
        if missing:
            msg += [f"{len(missing)} parameter(s) missing from the checkpoint: {missing[:20]}"]
        raise _checkpoint.ShapeMismatchError("\n".join(msg))
    num_rows = f[tables[0]].shape[0] if tables else 0
    for d in fresh_domains:
        if not 0 <= int(d) < num_rows:
            raise ValueError(f"init.fresh_domains: domain id {d} is outside 0..{num_rows - 1}")
        for k in tables:
            if k in out:
                out[k][int(d)] = f[k][int(d)]
    for dst, src in (copy_domains or {}).items():
        dst, src = int(dst), int(src)
        if not (0 <= dst < num_rows and 0 <= src < num_rows):
            raise ValueError(f"init.copy_domains: {dst} <- {src} is outside 0..{num_rows - 1}")
        for k in tables:
            if k in out:
                src_rows = p[k]
                if src >= src_rows.shape[0]:
                    raise ValueError(
                        f"init.copy_domains: source domain {src} is not in the checkpoint "
                        f"({k} has {src_rows.shape[0]} rows)"
                    )
                out[k][dst] = src_rows[src]
    return _unflatten_like(out, fresh)
