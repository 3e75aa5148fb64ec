"""Convert a released Hugging Face X-VLA checkpoint into an Orbax checkpoint of this port.

    python -m xvla_jax.convert --checkpoint DIR_OR_FILE --out WORKDIR [--num-views 3] [--step 0]

DIR holds `config.json`, `model.safetensors` (or a sharded `model.safetensors.index.json`), tokenizer files and
`preprocessor_config.json`; a FILE is a `.safetensors` next to its `config.json`. Both layouts are read (official
`2toINF/X-VLA-*` and LeRobot's `model.`-prefixed native-Florence layout; see models/weights.py). The result is
`WORKDIR/checkpoints/<step>/{params, meta}` (what eval, fine-tuning and serving restore) plus the tokenizer and
preprocessor files under `WORKDIR/assets/tokenizer/`. No torch is needed.

The conversion refuses, listing every problem at once, when a tensor is missing, left unmapped, or has another
shape than the model built from `config.json` expects.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from xvla_jax import allocator, checkpoint, domains
from xvla_jax.models import config as _config
from xvla_jax.models import hf_config, weights
from xvla_jax.models.weights import convert_tensors  # the library half; kept here under its old name

TOKENIZER_FILES = (
    "tokenizer.json",
    "tokenizer_config.json",
    "vocab.json",
    "merges.txt",
    "special_tokens_map.json",
    "added_tokens.json",
    "preprocessor_config.json",
    "config.json",
)


class SafetensorsReader(Mapping[str, np.ndarray]):
    """Lazy read-only view of one or more safetensors files (numpy API; BF16 via ml_dtypes)."""

    def __init__(self, files: list[str]):
        import safetensors

        self.files = files
        self._where: dict[str, str] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.dtypes: dict[str, str] = {}
        for f in files:
            with safetensors.safe_open(f, framework="numpy") as h:
                for k in h.keys():
                    if k in self._where:
                        raise ValueError(f"tensor {k!r} appears in both {self._where[k]} and {f}")
                    sl = h.get_slice(k)
                    self._where[k], self.shapes[k], self.dtypes[k] = f, tuple(sl.get_shape()), sl.get_dtype()

    def __getitem__(self, key: str) -> np.ndarray:
        import safetensors

        path = self._where[key]
        if self.dtypes[key] == "BF16":
            return _read_raw(path, key)
        with safetensors.safe_open(path, framework="numpy") as h:
            return h.get_tensor(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._where)

    def __len__(self) -> int:
        return len(self._where)


def _read_raw(path: str, key: str) -> np.ndarray:
    """A BF16 tensor (numpy has no bfloat16; safetensors' numpy API refuses it) → float32."""
    import ml_dtypes

    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        info = json.loads(f.read(n))[key]
        start, end = info["data_offsets"]
        f.seek(8 + n + start)
        buf = f.read(end - start)
    return np.frombuffer(buf, ml_dtypes.bfloat16).reshape(info["shape"]).astype(np.float32)


def resolve(checkpoint: str) -> tuple[str, list[str]]:
    """(directory with config.json, safetensors files) of a checkpoint dir or file."""
    path = os.path.abspath(os.path.expanduser(checkpoint))
    if os.path.isfile(path):
        if not path.endswith(".safetensors"):
            raise ValueError(f"--checkpoint {path}: expected a directory or a .safetensors file")
        return os.path.dirname(path), [path]
    if not os.path.isdir(path):
        raise FileNotFoundError(f"--checkpoint {path}: no such file or directory")
    index = os.path.join(path, "model.safetensors.index.json")
    if os.path.isfile(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
        return path, [os.path.join(path, x) for x in files]
    single = os.path.join(path, "model.safetensors")
    if os.path.isfile(single):
        return path, [single]
    found = sorted(x for x in os.listdir(path) if x.endswith(".safetensors"))
    if len(found) == 1:
        return path, [os.path.join(path, found[0])]
    raise FileNotFoundError(f"--checkpoint {path}: no model.safetensors (or index) found; .safetensors files: {found}")


def load_hf_config(directory: str) -> dict[str, Any]:
    p = os.path.join(directory, "config.json")
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{p}: missing; the converter builds the model config from it")
    with open(p) as f:
        return json.load(f)


def preprocessor_image_size(directory: str) -> int | None:
    """Square input size from `preprocessor_config.json` (CLIPImageProcessor `size`), if the file has one."""
    p = os.path.join(directory, "preprocessor_config.json")
    if not os.path.isfile(p):
        return None
    with open(p) as f:
        size = json.load(f).get("size")
    if isinstance(size, int):
        return size
    if isinstance(size, Mapping) and size.get("height") is not None and size.get("height") == size.get("width"):
        return int(size["height"])
    if isinstance(size, Mapping) and "shortest_edge" in size:
        return int(size["shortest_edge"])
    return None


def domains_meta(cfg: _config.XVLAConfig) -> dict[str, dict[str, Any]]:
    """The released domain table (`xvla_jax.domains`), for a model whose domain table is large enough."""
    return {
        name: dict(
            d,
            action_mode=cfg.action_mode,
            real_action_dim=cfg.real_action_dim if cfg.action_mode == "auto" else 20,
            normalize=None,
            stats=None,
            standardize=None,
        )
        for name, d in domains.table(cfg.transformer.num_domains).items()
    }


def write(out: str, step: int, params: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
    """Orbax `<out>/checkpoints/<step>/{params, meta}` through the shared checkpoint module."""
    checkpoint.save_inference(out, step, params, dict(meta))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m xvla_jax.convert", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="HF checkpoint directory or .safetensors file")
    ap.add_argument("--out", required=True, help="workdir to write checkpoints/<step>/ and assets/ into")
    ap.add_argument("--step", type=int, default=0, help="checkpoint step number to write (default 0)")
    ap.add_argument("--layout", choices=weights.LAYOUTS, default=None, help="override layout detection")
    ap.add_argument("--num-views", type=int, default=None, help="camera views (default: config or 3)")
    ap.add_argument("--text-len", type=int, default=None, help="instruction tokens (default: config or 50)")
    ap.add_argument("--image-size", type=int, default=None, help="input resolution (default 224)")
    ap.add_argument("--action-mode", default=None, help="override config.json action_mode")
    ap.add_argument("--domains", default=None, help="JSON file {name: {domain_id, ...}} replacing the built-in table")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --step")
    args = ap.parse_args(argv)

    directory, files = resolve(args.checkpoint)
    hf = load_hf_config(directory)
    overrides = {
        k: v
        for k, v in (
            ("num_views", args.num_views),
            ("text_len", args.text_len),
            ("image_size", args.image_size),
            ("action_mode", args.action_mode),
        )
        if v is not None
    }
    if "image_size" not in overrides:
        size = preprocessor_image_size(directory)
        if size is not None:
            overrides["image_size"] = size
    cfg = hf_config.config_from_hf(hf, **overrides)
    step_dir = os.path.join(os.path.abspath(args.out), "checkpoints", str(args.step))
    if os.path.exists(step_dir):
        if not args.overwrite:
            raise FileExistsError(f"{step_dir} already exists; pass --overwrite or another --step")
        shutil.rmtree(step_dir)
    reader = SafetensorsReader(files)
    print(f"converting {len(reader)} tensors from {', '.join(files)}", flush=True)
    params, how = convert_tensors(reader, cfg, where=", ".join(files), layout=args.layout)

    assets = os.path.join(os.path.abspath(args.out), "assets", "tokenizer")
    copied = []
    for name in TOKENIZER_FILES:
        src = os.path.join(directory, name)
        if os.path.isfile(src):
            os.makedirs(assets, exist_ok=True)
            shutil.copy2(src, os.path.join(assets, name))
            copied.append(name)
    if args.domains:
        with open(args.domains) as f:
            domains = json.load(f)
    else:
        domains = domains_meta(cfg)
    meta = {
        "model": cfg.to_dict(),
        "data": None,
        "domains": domains,
        "tokenizer": "assets/tokenizer" if any(n in copied for n in ("tokenizer.json", "vocab.json")) else None,
        "versions": checkpoint.versions(),
        "step": args.step,
        "source": "convert",
        "converted_from": {
            "checkpoint": os.path.abspath(args.checkpoint),
            "files": files,
            **how,
            "num_tensors": len(reader),
            "assets": copied,
        },
    }
    write(args.out, args.step, params, meta)
    n = sum(int(np.prod(v.shape)) for v in weights.flatten(params).values())
    print(
        f"wrote {step_dir} ({n / 1e6:.1f}M parameters, layout {how['layout']!r}, prefix {how['prefix']!r}); "
        f"assets: {copied or 'none'}"
    )
    return 0


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    try:
        sys.exit(main())
    except (weights.ConversionError, ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
