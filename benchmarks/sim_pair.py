"""One paired closed-loop comparison: X-VLA (configs/sim_fetch.py) and the CNN baseline on the same demos.

    python benchmarks/sim_pair.py --data DATA_DIR --out RUNS/pair1 --minutes 15 --episodes 50 --size 128 --json \
        --cnn-args "--views all --image-size 64"
    python benchmarks/sim_pair.py ... --xvla-args "keypoints=32"

Both policies train at the same time, each in its own process, for the same wall-clock budget (set-up and
compile included), so on a shared machine they see the same load, and each gets about half of the cores.
`--one-at-a-time` trains them one after the other instead (`--first` picks the order), each with the whole
machine for its budget, as a user training one policy would; before each training a one-second numpy matmul
probe measures the GFLOP/s left by other jobs, printed beside the row, since the two halves can see different
load. Then both are scored by `xvla_jax.sim.eval` on the same unseen seeds (10000+) with the same `--exec` /
`--executor`. Logs go to `OUT/{xvla,cnn}.*.log`, the
checkpoint to `OUT/xvla`, the CNN's weights to `OUT/cnn`. Prints a table row per policy; with `--json` the last
line is `{"xvla": {...}, "cnn": {...}, "gap": x}` (gap = X-VLA's mean success minus the CNN's).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _last_json(path: str) -> dict:
    with open(path) as f:
        rows = [line for line in f if line.startswith("{")]
    if not rows:
        raise RuntimeError(f"{path}: no JSON result line (see the log)")
    return json.loads(rows[-1])


def _run_all(cmds: dict[str, list[str]], out: str, stage: str, env: dict) -> None:
    """Starts every command at once, waits for all; a failure names its log."""
    procs = {}
    for name, cmd in cmds.items():
        log = open(os.path.join(out, f"{name}.{stage}.log"), "w")
        procs[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env), log)
    failed = []
    for name, (p, log) in procs.items():
        if p.wait() != 0:
            failed.append(f"{name} (exit {p.returncode}, {log.name})")
        log.close()
    if failed:
        raise RuntimeError(f"sim_pair {stage}: failed: {', '.join(failed)}")


def machine_gflops(seconds: float = 1.0, n: int = 1024) -> float:
    """fp32 GFLOP/s of repeated n x n numpy matmuls for about `seconds`: what other jobs left of the machine."""
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    a @ a  # warm the BLAS threads
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ a
        calls += 1
    return round(2 * n**3 * calls / (time.perf_counter() - t0) / 1e9, 1)


def train_policies(train: dict[str, list[str]], out: str, env: dict, order: list[str] | None) -> dict:
    """Trains at once (`order` None) or one after the other in `order`; returns the machine probe per policy."""
    if order is None:
        probe = machine_gflops()
        _run_all(train, out, "train", env)
        return {name: probe for name in train}
    probes = {}
    for name in order:
        probes[name] = machine_gflops()
        print(f"sim_pair: training {name} alone (machine probe {probes[name]} GFLOP/s)", file=sys.stderr, flush=True)
        _run_all({name: train[name]}, out, "train", env)
    return probes


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="the demos' data_dir (python -m xvla_jax.sim.demos --out)")
    p.add_argument("--out", required=True, help="a directory for both runs and their logs")
    p.add_argument("--minutes", type=float, default=15.0, help="wall-clock training budget of each policy")
    p.add_argument("--episodes", type=int, default=50, help="eval episodes per task")
    p.add_argument("--size", type=int, default=128, help="rendered image size at eval")
    p.add_argument("--exec", type=int, default=2, dest="exec_steps", help="re-plan every this many env steps")
    p.add_argument("--executor", default="none")
    p.add_argument("--tasks", default="reach,push,pick_and_place")
    p.add_argument("--xvla-args", default="", help="extra configs/sim_fetch.py arguments, e.g. 'keypoints=32'")
    p.add_argument("--cnn-args", default="", help="extra benchmarks/cnn_bc.py flags, e.g. '--views all'")
    p.add_argument("--one-at-a-time", action="store_true", help="train one policy after the other, not both at once")
    p.add_argument("--first", choices=("xvla", "cnn"), default="xvla", help="with --one-at-a-time: which trains first")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    out = os.path.abspath(a.out)
    os.makedirs(out, exist_ok=True)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    py = sys.executable
    cfg = f"configs/sim_fetch.py:data={os.path.abspath(a.data)},minutes={a.minutes:g}"
    cfg += f",{a.xvla_args}" if a.xvla_args else ""
    scoring = ["--episodes", str(a.episodes), "--size", str(a.size), "--exec", str(a.exec_steps)]
    scoring += ["--executor", a.executor, "--tasks", a.tasks, "--json"]
    cnn = [py, "benchmarks/cnn_bc.py", "--data", os.path.abspath(a.data), "--workdir", os.path.join(out, "cnn")]
    cnn += ["--minutes", f"{a.minutes:g}", "--gifs", "0", *a.cnn_args.split()]
    train = {"xvla": [py, "-m", "xvla_jax.train", "--config", cfg, "--workdir", os.path.join(out, "xvla")]}
    train["cnn"] = cnn + ["--episodes", "0"]  # train only: the scoring stage below scores the saved weights
    order = [a.first, "cnn" if a.first == "xvla" else "xvla"] if a.one_at_a_time else None
    how = f"one at a time ({', '.join(order)})" if order else "both at once"
    print(f"sim_pair: training {how} for {a.minutes:g} min each -> {out}", file=sys.stderr, flush=True)
    probes = train_policies(train, out, env, order)
    score = {"xvla": [py, "-m", "xvla_jax.sim.eval", "--workdir", os.path.join(out, "xvla"), "--gifs", "1"] + scoring}
    score["cnn"] = cnn + ["--eval-only"] + scoring
    print(f"sim_pair: scoring both on {a.episodes} episodes per task", file=sys.stderr, flush=True)
    _run_all(score, out, "eval", env)
    res = {name: _last_json(os.path.join(out, f"{name}.eval.log")) for name in score}
    res["xvla"]["train_steps"] = res["xvla"].get("step")  # the scored checkpoint: the last one
    with open(os.path.join(out, "cnn", "cnn_train.json")) as f:
        res["cnn"]["train_steps"] = json.load(f)["train_steps"]
    for name in ("xvla", "cnn"):
        res[name]["machine_gflops"] = probes[name]
    res["gap"] = round(res["xvla"]["mean"] - res["cnn"]["mean"], 4)
    res["one_at_a_time"] = bool(order)
    for name in ("cnn", "xvla"):
        r = res[name]
        per_task = " / ".join(f"{r['success'][t]:.2f}" for t in r["success"])
        steps = f"{r['train_steps']} steps, views {r['views']}, machine probe {r['machine_gflops']} GFLOP/s"
        print(f"{name:5s} {per_task}  mean {r['mean']:.3f}  ({steps})")
    print(f"gap (X-VLA - CNN): {res['gap']:+.3f}")
    if a.json:
        keep = ("success", "mean", "train_steps", "views", "machine_gflops")
        rows = {n: {k: res[n][k] for k in keep} for n in ("xvla", "cnn")}
        print(json.dumps({**rows, "gap": res["gap"], "one_at_a_time": res["one_at_a_time"]}))
    return res


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main(sys.argv[1:])
