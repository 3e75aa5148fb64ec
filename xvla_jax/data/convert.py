"""Convert a TFDS tfrecord RLDS dataset (the Open-X download format) to array_record for random access.

    python -m xvla_jax.data.convert --src DATA/bridge/1.0.0 --dst OUT [--method tf|bytes]
    python -m xvla_jax.data.convert --from lerobot LEROBOT_DIR --out DATA_DIR   # LeRobot v2.1/v3.0 datasets

Each tfrecord record (one serialized episode) is copied unchanged into an array_record shard of the same
name (`*.tfrecord-XXXXX-of-YYYYY` -> `*.array_record-XXXXX-of-YYYYY`); `features.json` is copied and
`dataset_info.json` gets `"fileFormat": "array_record"`, so `tfds.data_source` / `data.rlds` read the result
without TensorFlow.

  --method tf     (default) read the records with TensorFlow (CRC-checked; needs the `tf` extra:
                  `pip install 'xvla_jax[tf]'`)
  --method bytes  TF-free: parse the tfrecord framing directly (uncompressed files only; CRCs not checked)
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import struct
import sys
from collections.abc import Iterator

from xvla_jax import allocator
from xvla_jax.data import lerobot_convert as _lerobot_convert


class MissingTensorFlowError(ImportError):
    pass


def _tf_records(path: str) -> Iterator[bytes]:
    try:
        import tensorflow as tf
    except ImportError as e:
        raise MissingTensorFlowError(
            "python -m xvla_jax.data.convert --method tf needs TensorFlow, which is not installed: install the "
            "optional extra (`pip install 'xvla_jax[tf]'`, tensorflow-cpu) or use `--method bytes` (TF-free copy of "
            "uncompressed tfrecord files, no CRC check)"
        ) from e
    for r in tf.data.TFRecordDataset(path):
        yield r.numpy()


def _byte_records(path: str) -> Iterator[bytes]:
    with open(path, "rb") as f:
        off = 0
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise ValueError(f"{path}: truncated tfrecord header at byte {off} (got {len(head)} of 12 bytes)")
            (n,) = struct.unpack("<Q", head[:8])
            data = f.read(n)
            crc = f.read(4)
            if len(data) < n or len(crc) < 4:
                raise ValueError(
                    f"{path}: truncated tfrecord at byte {off}: record of {n} bytes, file ends early "
                    f"(compressed files need --method tf)"
                )
            off += 16 + n
            yield data


def _masked_crc(data: bytes) -> int:
    try:
        import google_crc32c  # optional

        crc = google_crc32c.value(data)
    except ImportError:
        return 0
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def write_tfrecord(path: str, records) -> None:
    """Writes tfrecord framing (CRCs only if google_crc32c is installed); used by tests and tools."""
    with open(path, "wb") as f:
        for r in records:
            head = struct.pack("<Q", len(r))
            f.write(head + struct.pack("<I", _masked_crc(head)) + r + struct.pack("<I", _masked_crc(r)))


def convert(src: str, dst: str, *, method: str = "tf") -> dict:
    """Converts one TFDS version directory `src` into `dst/<name>/<version>`; returns {shard: num_records}."""
    from array_record.python import array_record_module

    info_path = os.path.join(src, "dataset_info.json")
    if not os.path.isfile(info_path):
        raise FileNotFoundError(f"{src}: no dataset_info.json; pass a TFDS version directory (DATA/name/x.y.z)")
    with open(info_path) as f:
        info = json.load(f)
    if info.get("fileFormat", "tfrecord") == "array_record":
        raise ValueError(f"{src}: already array_record (dataset_info.json fileFormat)")
    shards = sorted(glob.glob(os.path.join(src, "*.tfrecord-*")))
    if not shards:
        raise FileNotFoundError(f"{src}: no '*.tfrecord-*' shards found")
    if method not in ("tf", "bytes"):
        raise ValueError(f"--method {method!r}; expected 'tf' or 'bytes'")
    reader = _tf_records if method == "tf" else _byte_records
    out_dir = os.path.join(dst, info["name"], info["version"])
    os.makedirs(out_dir, exist_ok=True)
    counts = {}
    for shard in shards:
        name = os.path.basename(shard).replace(".tfrecord-", ".array_record-")
        tmp = os.path.join(out_dir, name + ".tmp")
        w = array_record_module.ArrayRecordWriter(tmp, "group_size:1")
        n = 0
        try:
            for rec in reader(shard):
                w.write(rec)
                n += 1
        finally:
            w.close()
        os.replace(tmp, os.path.join(out_dir, name))
        counts[name] = n
    for extra in os.listdir(src):
        if extra.endswith(".json") and extra != "dataset_info.json":
            shutil.copy(os.path.join(src, extra), os.path.join(out_dir, extra))
    info["fileFormat"] = "array_record"
    with open(os.path.join(out_dir, "dataset_info.json"), "w") as f:
        json.dump(info, f, indent=2)
    return counts


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--src", help="TFDS version directory with tfrecord shards")
    p.add_argument("--dst", help="output data_dir (writes dst/<name>/<version>)")
    p.add_argument("--method", default="tf", choices=["tf", "bytes"])
    p.add_argument("--from", dest="from_format", choices=["lerobot"], help="convert another format: --from lerobot DIR")
    p.add_argument("dir", nargs="?", help="with --from: the source dataset directory")
    p.add_argument("--out", help="with --from: output data_dir (writes out/<name>/1.0.0)")
    p.add_argument("--name", help="with --from: RLDS dataset name (default: the directory name)")
    p.add_argument("--image-format", default="png", choices=["png", "jpeg"], help="with --from: stored frames")
    a = p.parse_args(argv)
    if a.from_format == "lerobot":
        if not a.dir or not a.out:
            p.error("--from lerobot needs the dataset directory and --out DATA_DIR")
        print(json.dumps(_lerobot_convert.convert(a.dir, a.out, name=a.name, image_format=a.image_format)))
        return 0
    if not a.src or not a.dst:
        p.error("--src and --dst are required (or --from lerobot DIR --out DATA_DIR)")
    try:
        counts = convert(a.src, a.dst, method=a.method)
    except MissingTensorFlowError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    sys.exit(main())
