"""A domain's values between the robot and the model: standardized, normalized proprio in; un-normalized actions out.

Training standardizes each dataset's raw state into the aligned 20-d layout (`data.standardize`) and, for domains
trained with `normalize`, z-scores (or bounds-scales) proprio and actions with the domain's statistics
(`data.normalize`); the model predicts in that space. These functions apply the same steps to one observation at
serving time and undo the normalization on the predicted chunk, for a `registry.Domain` of the checkpoint.
"""

from __future__ import annotations

import numpy as np

from xvla_jax.data import normalize as _normalize
from xvla_jax.data import rlds as _rlds
from xvla_jax.data import standardize as _standardize
from xvla_jax.input_errors import PolicyInputError
from xvla_jax.registry import Domain


def _mask(domain: Domain) -> np.ndarray:
    return _normalize.default_mask(domain.action_mode, domain.real_action_dim)


def proprio(x: np.ndarray, domain: Domain, dim: int, where: str = "") -> np.ndarray:
    """A 1-D proprio (the domain's raw layout or the aligned `dim`-d one) → the model's input, float32 `[dim]`.

    Standardized as the training data was whenever the width is the standardization's raw width (this includes
    the 20-d ee6d passthrough, which may reorder the Rotate6D layout); a `dim`-d state for a domain with another
    raw width is taken as already aligned. A domain with its own proprio (`proprio_dims` / `proprio_standardize`)
    takes its raw state through the reader's `rlds.standardize_proprio`. Then normalized (with the proprio's own
    mask, `data.normalize.proprio_mask`) when the domain was trained normalized.
    """
    st = domain.standardize or ("auto" if domain.action_mode == "auto" else None)
    raw = _standardize.get(st).raw_dim if st is not None else None
    if domain.proprio_spec is not None and x.shape[0] != dim:  # the raw state of a domain with its own proprio
        try:
            x = _rlds.standardize_proprio(domain.proprio_spec, x, where=f"{where}proprio: ")
        except ValueError as e:
            raise PolicyInputError(str(e)) from None
    elif st is not None and (raw == x.shape[0] or (raw is None and x.shape[0] <= dim)):
        try:
            x = _standardize.apply(st, x, domain.standardize_kwargs, where=f"{where}proprio: ")
        except ValueError as e:
            raise PolicyInputError(str(e)) from None
    elif x.shape[0] != dim:
        want = f"[{dim}] (aligned)" + (f" or [{raw}] (raw {st})" if raw else "")
        raise PolicyInputError(f"{where}proprio: expected shape {want} for domain {domain.name!r}, got {list(x.shape)}")
    x = np.asarray(x, np.float32)
    if domain.normalize:
        mask = _normalize.proprio_mask(domain.proprio_spec or domain)
        x = _normalize.normalize(x, domain.stats["proprio"], mask, domain.normalize)
    return x


def actions(a: np.ndarray, domain: Domain) -> np.ndarray:
    """Model outputs `[..., t, dim]` → the domain's aligned action space (un-normalized), all dims kept."""
    a = np.asarray(a, np.float32)
    if domain.normalize:
        a = _normalize.unnormalize(a, domain.stats["actions"], _mask(domain), domain.normalize)
    return a
