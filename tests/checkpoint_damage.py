"""Damage a saved checkpoint step the way disks and interrupted copies do (the reliability tests)."""

from __future__ import annotations

import glob
import os
import shutil

DAMAGE = ("truncate", "zero", "no_meta", "no_params")


def damage(step_dir: str, kind: str) -> None:
    """`kind` in `DAMAGE`: the largest params data file cut in half or zeroed in the middle, or an item removed."""
    if kind in ("truncate", "zero"):
        files = sorted(glob.glob(os.path.join(step_dir, "params", "ocdbt.process_0", "d", "*")), key=os.path.getsize)
        big = files[-1]  # the largest params data file
        n = os.path.getsize(big)
        with open(big, "r+b") as f:
            if kind == "truncate":
                f.truncate(n // 2)
            else:  # a block in the middle: a read error, or numbers that fail the saved checksums
                f.seek(n // 3)
                f.write(b"\0" * min(4096, n - n // 3))
    elif kind in ("no_meta", "no_params"):
        shutil.rmtree(os.path.join(step_dir, kind[3:]))
    else:
        raise ValueError(f"damage kind {kind!r}: expected one of {DAMAGE}")
