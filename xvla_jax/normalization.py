"""A domain's values between the robot and the model: standardized, normalized proprio in; un-normalized actions out.

Training standardizes each dataset's raw state into the aligned 20-d layout (`data.standardize`) and, for domains
trained with `normalize`, z-scores (or bounds-scales) proprio and actions with the domain's statistics
(`data.normalize`); the model predicts in that space. These functions apply the same steps to one observation at
serving time and undo the normalization on the predicted chunk, for a `domains.Domain` of the checkpoint.
"""

from __future__ import annotations

import numpy as np

from xvla_jax.data import normalize as _normalize
from xvla_jax.data import standardize as _standardize
from xvla_jax.domains import Domain
from xvla_jax.input_errors import PolicyInputError


def _mask(domain: Domain) -> np.ndarray:
    return _normalize.default_mask(domain.action_mode, domain.real_action_dim)


def proprio(x: np.ndarray, domain: Domain, dim: int, where: str = "") -> np.ndarray:
    """A 1-D proprio (the domain's raw layout or the aligned `dim`-d one) → the model's input, float32 `[dim]`.

    Standardized as the training data was whenever the width is the standardization's raw width (this includes
    the 20-d ee6d passthrough, which may reorder the Rotate6D layout); a `dim`-d state for a domain with another
    raw width is taken as already aligned. Then normalized when the domain was trained normalized.
    """
    st = domain.standardize or ("auto" if domain.action_mode == "auto" else None)
    raw = _standardize.get(st).raw_dim if st is not None else None
    if st is not None and (raw == x.shape[0] or (raw is None and x.shape[0] <= dim)):
        try:
            x = _standardize.apply(st, x, domain.standardize_kwargs, where=f"{where}proprio: ")
        except ValueError as e:
            raise PolicyInputError(str(e)) from None
    elif x.shape[0] != dim:
        want = f"[{dim}] (aligned)" + (f" or [{raw}] (raw {st})" if raw else "")
        raise PolicyInputError(f"{where}proprio: expected shape {want} for domain {domain.name!r}, got {list(x.shape)}")
    x = np.asarray(x, np.float32)
    if domain.normalize:
        x = _normalize.normalize(x, domain.stats["proprio"], _mask(domain), domain.normalize)
    return x


def actions(a: np.ndarray, domain: Domain) -> np.ndarray:
    """Model outputs `[..., t, dim]` → the domain's aligned action space (un-normalized), all dims kept."""
    a = np.asarray(a, np.float32)
    if domain.normalize:
        a = _normalize.unnormalize(a, domain.stats["actions"], _mask(domain), domain.normalize)
    return a
