"""Input-pipeline throughput: 3 views at 224 px from JPEG- and PNG-encoded RLDS and from LeRobot v3.0 video (AV1,
H.264), with/without augmentation.

    python benchmarks/data_throughput.py [--json] [--batches 20] [--batch-size 32] [--workers 0] [--repeats 1]
                                         [--formats jpeg,png,lerobot_av1,lerobot_h264]

Writes a temporary 3-camera RLDS dataset with textured 224x224 images (smooth noise + pixel noise, so the
encoded sizes are photo-like, ~20-40 KB JPEG), then times `make_train_iterator` after a warm-up. "per core"
divides by the CPU time the process actually used (threads and worker processes included), which is the
honest figure on a shared machine; `cores` is CPU-seconds / wall-seconds. `--repeats N` times each variant N times
(fresh iterator each) and reports the median run (min..max printed alongside): on a busy host single runs
swing by +-20%. With `--json` the last line is
`{"samples_per_s": ..., "samples_per_s_per_core": ..., "cores": ..., "variants": {...}}` for the JPEG +
augmentation (training) variant.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from xvla_jax.data import config, images, pipeline, synthetic, tokenizer

CAMS = ("image", "wrist", "side")


def _texture(rng, size):
    low = rng.normal(size=(8, 8, 3))
    img = np.kron(low, np.ones((size // 8 + 1, size // 8 + 1, 1)))[:size, :size]
    img = 128 + 40 * img + rng.normal(scale=8, size=(size, size, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def write_dataset(out: str, fmt: str, episodes: int, steps: int, size: int = 224) -> dict:
    rng = np.random.default_rng(0)

    def gen():
        for e in range(episodes):
            base = [_texture(rng, size) for _ in CAMS]
            eps = []
            for s in range(steps):
                a = np.r_[0.01 * s, 0.02 * s, 0.3, np.pi, 0, 0.01 * s, float(s > steps // 2)].astype(np.float32)
                obs = {c: images.encode(np.roll(b, s, axis=1), fmt) for c, b in zip(CAMS, base)}
                obs["state"] = a
                eps.append(
                    {
                        "observation": obs,
                        "action": a,
                        "language_instruction": "pick up the red block",
                        "reward": np.float32(0),
                        "is_first": s == 0,
                        "is_last": s == steps - 1,
                        "is_terminal": s == steps - 1,
                    }
                )
            yield f"ep{e}", {"steps": eps, "episode_metadata": {"episode_id": e}}

    name = f"bench_{fmt}"
    synthetic.write_rlds(out, name, synthetic.rlds_features(CAMS, 7, size, fmt), {"train": gen})
    tokenizer.train_word_level(["pick up the red block"], os.path.join(out, "tok"))
    return dict(
        name=name,
        tfds_name=name,
        data_dir=out,
        domain_id=0,
        control_hz=30.0,
        qdur=1.0,
        main_camera="image",
        aux_cameras=["wrist", "side"],
        standardize="ee_euler",
        eval_fraction=0.0,
    )


def write_lerobot_dataset(out: str, codec: str, episodes: int, steps: int, size: int = 224) -> dict:
    """The same episodes as LeRobot v3.0: 3 MP4 camera streams (LeRobot's g=2, crf 30), 8 episodes per file."""
    from xvla_jax.data import lerobot_writer

    rng = np.random.default_rng(0)
    eps = []
    for _ in range(episodes):
        base = [_texture(rng, size) for _ in CAMS]
        a = np.stack(
            [np.r_[0.01 * s, 0.02 * s, 0.3, np.pi, 0, 0.01 * s, float(s > steps // 2)] for s in range(steps)]
        ).astype(np.float32)
        views = {}
        for c, b in zip(CAMS, base):
            views[f"observation.images.{c}"] = np.stack([np.roll(b, s, axis=1) for s in range(steps)])
        eps.append({"action": a, "observation.state": a, "task": "pick up the red block", **views})
    name = f"bench_{codec}"
    root = os.path.join(out, name)
    lerobot_writer.write_dataset(root, eps, version="v3.0", fps=30, codec=codec, episodes_per_file=8)
    tokenizer.train_word_level(["pick up the red block"], os.path.join(out, "tok"))
    return {
        "name": name,
        "tfds_name": name,
        "data_dir": out,
        "domain_id": 0,
        "format": "lerobot",
        "control_hz": 30.0,
        "qdur": 1.0,
        "main_camera": "observation.images.image",
        "aux_cameras": ["observation.images.wrist", "observation.images.side"],
        "standardize": "ee_euler",
        "eval_fraction": 0.0,
    }


LEROBOT_CODECS = {"lerobot_av1": "libsvtav1", "lerobot_h264": "libx264"}


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def measure(dom: dict, *, jitter: bool, batches: int, batch_size: int, workers: int) -> dict:
    cfg = config.DataConfig(
        domains=(config.DomainSpec.from_dict(dom),),
        tokenizer_path=os.path.join(dom["data_dir"], "tok"),
        color_jitter=jitter,
        num_workers=workers,
        shuffle_window=256,
        frames_per_episode=8,
    )
    it = pipeline.make_train_iterator(cfg, batch_size=batch_size)
    for _ in range(3):  # warm-up: fills the shuffle window, starts workers
        next(it)
    t0, c0 = time.perf_counter(), _cpu()
    for _ in range(batches):
        b = next(it)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    assert b.observation.images.shape == (batch_size, 3, 224, 224, 3)
    it.close()
    n = batches * batch_size
    return {"samples_per_s": n / wall, "samples_per_cpu_s": n / max(cpu, 1e-9), "cores": cpu / wall}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true")
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--workers", type=int, default=0, help="grain mp_prefetch workers (0 = in-process)")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--repeats", type=int, default=1, help="runs per variant; the median run is reported")
    p.add_argument(
        "--formats", default="jpeg,png,lerobot_av1,lerobot_h264", help="RLDS jpeg/png, LeRobot v3.0 AV1/H.264 video"
    )
    a = p.parse_args(argv)
    if a.workers:
        from absl import flags

        flags.FLAGS.mark_as_parsed()  # grain 0.2.18 mp_prefetch reads an absl flag
    tmp = tempfile.mkdtemp(prefix="xvla_bench_")
    try:
        res = {}
        for fmt in a.formats.split(","):
            t = time.perf_counter()
            if fmt in LEROBOT_CODECS:
                dom = write_lerobot_dataset(os.path.join(tmp, fmt), LEROBOT_CODECS[fmt], a.episodes, a.steps)
            else:
                dom = write_dataset(os.path.join(tmp, fmt), fmt, a.episodes, a.steps)
            print(
                f"wrote {fmt} dataset ({a.episodes} episodes x {a.steps} steps x 3 views) in "
                f"{time.perf_counter() - t:.1f}s",
                flush=True,
            )
            for jitter in (True, False):
                runs = [
                    measure(dom, jitter=jitter, batches=a.batches, batch_size=a.batch_size, workers=a.workers)
                    for _ in range(max(a.repeats, 1))
                ]
                runs.sort(key=lambda r: r["samples_per_cpu_s"])
                r = runs[(len(runs) - 1) // 2]
                key = f"{fmt}_{'aug' if jitter else 'noaug'}"
                res[key] = r
                spread = (
                    f"  [{runs[0]['samples_per_cpu_s']:.1f}..{runs[-1]['samples_per_cpu_s']:.1f} over {len(runs)} runs]"
                    if len(runs) > 1
                    else ""
                )
                print(
                    f"{key:12s} {r['samples_per_s']:8.1f} samples/s  {r['samples_per_cpu_s']:8.1f} samples/CPU-s  "
                    f"({r['cores']:.2f} cores busy){spread}",
                    flush=True,
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    main_r = res.get("jpeg_aug") or next(iter(res.values()))
    out = {
        "samples_per_s": round(main_r["samples_per_s"], 1),
        "samples_per_s_per_core": round(main_r["samples_per_cpu_s"], 1),
        "cores": round(main_r["cores"], 2),
        "host_cpus": len(os.sched_getaffinity(0)),
        "batch_size": a.batch_size,
        "workers": a.workers,
        "repeats": max(a.repeats, 1),
        "variants": {k: {kk: round(vv, 1) for kk, vv in v.items()} for k, v in res.items()},
        "lerobot_av1_samples_per_s_per_core": round(res["lerobot_av1_aug"]["samples_per_cpu_s"], 1)
        if "lerobot_av1_aug" in res
        else None,
    }
    if a.json:
        print(json.dumps(out))


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
