"""Episode readers by `DomainSpec.format`: "rlds" (`data.rlds`) or "lerobot" (`data.lerobot`), one interface.

A reader has `spec`, `split`, `where`, `len()` and `read(i, with_images=True) -> rlds.Episode`; bad data raises
`rlds.BadEpisode`. `source` names the directory and files that stats are cached against.
"""

from __future__ import annotations

import os

from xvla_jax.data import config as _config
from xvla_jax.data import lerobot as _lerobot
from xvla_jax.data import rlds as _rlds


def open_reader(spec: _config.DomainSpec, split: str | None = None):
    """The reader for `spec`'s format over `split` (default `spec.split`)."""
    if spec.format == "lerobot":
        return _lerobot.DomainReader(spec, split)
    return _rlds.DomainReader(spec, split)


def source(spec: _config.DomainSpec) -> tuple[str, list[str]]:
    """(directory for a stats cache, the data files of `spec.split` whose sizes key that cache)."""
    if spec.format == "lerobot":
        meta = _lerobot.Meta(_lerobot.root_dir(spec))
        return os.path.join(meta.root, "meta"), meta.data_files()
    import tensorflow_datasets as tfds

    vdir = _rlds.resolve_version_dir(spec)
    return vdir, [str(f) for f in tfds.builder_from_directory(vdir).info.splits[spec.split].filepaths]
