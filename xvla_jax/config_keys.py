"""Unknown-key checks for config dicts turned into frozen dataclasses (a typo fails at start-up, by name)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any


def check_keys(cls, d: Mapping[str, Any], where: str, *, extra: Iterable[str] = ()) -> None:
    """Raise if `d` has keys that are not fields of dataclass `cls` (or in `extra`), naming both sets."""
    if not isinstance(d, Mapping):
        raise TypeError(f"{where}: expected a mapping, got {type(d).__name__}")
    known = {f.name for f in dataclasses.fields(cls)} | set(extra)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known keys are {sorted(known)}")
