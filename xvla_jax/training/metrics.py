"""Host-side metric averaging, the NaN/Inf guard and TensorBoard scalars.

The loop keeps the step's metric arrays on device and only reads them at log intervals (`Accumulator.flush`),
so there is no per-step host sync; the guard then names the step range in which a non-finite value appeared.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax
import numpy as np


class NonFiniteError(FloatingPointError):
    """Raised when the loss or gradient norm is NaN/Inf; the loop stops and keeps the last good checkpoint."""


class Accumulator:
    """Collects per-step device metrics; `flush()` fetches them, checks them and returns their means."""

    def __init__(self):
        self._items: list[tuple[int, Mapping[str, jax.Array]]] = []

    def add(self, step: int, metrics: Mapping[str, jax.Array]) -> None:
        self._items.append((step, metrics))

    def __len__(self) -> int:
        return len(self._items)

    def flush(self, *, check: tuple[str, ...] = ("loss", "grad_norm")) -> dict[str, float]:
        if not self._items:
            return {}
        steps = [s for s, _ in self._items]
        host = jax.device_get([m for _, m in self._items])
        self._items = []
        for s, m in zip(steps, host):
            bad = {k: float(m[k]) for k in check if k in m and not np.all(np.isfinite(m[k]))}
            if bad:
                raise NonFiniteError(
                    f"non-finite {bad} at step {s} (window: steps {steps[0]}..{steps[-1]}); "
                    f"stopping. The last good checkpoint is kept; lower the learning rate, check "
                    f"the data of this window, or resume from it with a different seed."
                )
        keys = host[0].keys()
        return {k: float(np.mean([np.asarray(m[k], np.float64) for m in host])) for k in keys}


class Writer:
    """TensorBoard scalars under `<workdir>/tb` and, if `jsonl` is given, one JSON line per call (process 0 only).

    The JSON lines (`{"step": s, "<prefix><name>": value, ...}`) are the machine-readable log: easy to grep, plot
    or compare across runs without a TensorBoard reader.
    """

    def __init__(self, logdir: str | None, *, enabled: bool = True, jsonl: str | None = None):
        self._w = None
        self._jsonl = jsonl if jax.process_index() == 0 else None
        if logdir and enabled and jax.process_index() == 0:
            from tensorboardX import SummaryWriter

            os.makedirs(logdir, exist_ok=True)
            self._w = SummaryWriter(logdir)

    def scalars(self, step: int, values: Mapping[str, float], prefix: str = "") -> None:
        if self._jsonl is not None:
            import json

            with open(self._jsonl, "a") as f:
                f.write(json.dumps({"step": int(step), **{f"{prefix}{k}": float(v) for k, v in values.items()}}) + "\n")
        if self._w is None:
            return
        for k, v in values.items():
            self._w.add_scalar(f"{prefix}{k}", v, step)

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None
