"""Our train step and sampler against the PyTorch X-VLA (transformers Florence-2 + torch action transformer).

    python benchmarks/peer_speed.py [--shapes a,b] [--dtype float32,bfloat16] [--rounds 2] [--steps 3] [--json]

Both sides hold the same weights (the torch model's state dict through our converter) and run the same inputs.
Shapes (benchmarks/shapes.py): a = a small Florence-2 policy (8.9M parameters, one 224-px view, batch `--batch`,
default 8); b = the released 0.9B, batch `--b-batch` (default 2: two fp32 train states of 0.9B do not fit 24 GiB
together, so at b the two sides run one after the other in the same process, ours first, instead of alternating;
on a 24 GiB machine batch 2 is killed for memory, `--b-batch 1` runs). At b our step rematerializes its blocks
above batch 1 only (`--b-remat`): the PyTorch reference never does, and at batch 1 our step fits without.

Train step = forward + backward + clip + AdamW (both sides in train mode, dropout on); times are medians of
`--steps` steady-state steps per round, `--rounds` rounds alternating ours / torch. Compile time is jit lowering +
XLA compile of the train step. Both sides run on the process's allocator: mimalloc by default (the entry
point re-executes itself on it, xvla_jax/allocator.py), glibc's malloc with `XVLA_JAX_MALLOC=system`. MFU = XLA
cost-analysis FLOPs of the step with its layer stacks unrolled and no rematerialization (`shapes.train_step_flops`:
model FLOPs; the compiled step's own analysis counts each scanned stack's body once) ÷ step time ÷ the peak of a
jitted 2048² fp32 matmul measured before each of our rounds (median; a shared machine's peak moves with its load,
110–190 GFLOP/s here). The same peak is measured before each torch round and each side's sampling too:
`ratio_load_adjusted` = (ours × our peak) / (torch × torch's peak) compares the two sides as if both had run at
the same machine speed (what the 0.9B rows need, whose sides run minutes apart), and `ratio_floor` = the ratio
our step would have at 100 % MFU (model FLOPs ÷ the peak measured next to torch's steps ÷ torch's time): no
formulation of the same FLOPs gets below it on this machine. Sampling (a 10-step chunk at each of
`--sample-batches`): at a the two sides' calls interleave, `max(2 × steps, 6)` each with the order reversed every
round, one peak measured for both, and the row adds `paired_ratio` (the median of per-round ratios) and
`ours_faster_in`; at b one side samples after the other, each after its own peak. With `--json` each result is
one JSON line. Needs the `parity` extra.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from shapes import host_batch, model_config, one_device_setup, train_step_flops


def _args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shapes", default="a,b", help="comma list of a (small Florence-2) and b (0.9B)")
    p.add_argument("--dtype", default="float32", help="our compute dtypes to time (comma list: float32,bfloat16)")
    p.add_argument("--batch", type=int, default=8, help="train batch at shape a")
    p.add_argument("--b-batch", type=int, default=2, help="train batch at shape b")
    p.add_argument(
        "--b-remat",
        choices=("auto", "on", "off"),
        default="auto",
        help="rematerialize blocks at shape b; auto = off at batch 1 (the fp32 step fits 24 GiB without: 10.6 GB "
        "of state + 7.9 GB of temporaries by XLA's memory analysis; the PyTorch reference does not checkpoint "
        "either), on above",
    )
    p.add_argument(
        "--unroll-layers",
        action="store_true",
        help="at shape b, our train step with transformer.unroll_layers (stacks deeper than 4 layers unrolled "
        "instead of scanned; shape a has none)",
    )
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--sample-batches", default="1,8")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = all cores)")
    p.add_argument("--json", action="store_true")
    return p.parse_args()


def _emit(res: dict, as_json: bool) -> None:
    print(json.dumps(res) if as_json else "  ".join(f"{k}={v}" for k, v in res.items()), flush=True)


def matmul_peak_flops(n: int = 2048, reps: int = 10) -> float:
    """FLOP/s of a jitted n×n fp32 matmul (best of `reps`): the roof the MFU figures are measured against."""
    import jax
    import jax.numpy as jnp

    x = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    f(x).block_until_ready()
    best = min(_timed(lambda: f(x).block_until_ready()) for _ in range(reps))
    return 2 * n**3 / best


def load_adjusted_ratio(ours_s: float, torch_s: float, ours_peak: float, torch_peak: float) -> float:
    """ours / torch as if both had run at the same machine speed: each time scaled by the matmul peak measured
    next to it (a side timed while the machine ran at 60 % of its speed counts 0.6 of its wall time)."""
    return (ours_s * ours_peak) / (torch_s * torch_peak)


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def alternate_timings(fns: dict, reps: int) -> dict:
    """Wall times of `reps` calls of each callable, the calls interleaved and the order reversed every round, so a
    load that comes and goes during the measurement falls on both sides alike."""
    names = list(fns)
    ts = {n: [] for n in names}
    for r in range(reps):
        for n in names if r % 2 == 0 else names[::-1]:
            ts[n].append(_timed(fns[n]))
    return ts


def paired_ratio(ours: list, theirs: list) -> tuple[float, int]:
    """The median of the per-round ratios ours / theirs (calls of one round ran back to back), and in how many
    rounds ours was faster."""
    if len(ours) != len(theirs) or not ours:
        raise ValueError(f"paired_ratio needs two equally long non-empty lists, got {len(ours)} and {len(theirs)}")
    return _median([a / b for a, b in zip(ours, theirs)]), sum(a < b for a, b in zip(ours, theirs))


def _median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])


class Ours:
    """Our compiled train step and sampler on one device, from given params."""

    def __init__(self, cfg, params, batch: int):
        import jax

        from xvla_jax import xla_compile
        from xvla_jax.training import state, step

        self.cfg = cfg
        self.s = one_device_setup(cfg)
        self.state = state.create(self.s, jax.device_put(params, self.s.model_param_shardings), 0)
        t = time.perf_counter()
        lowered = step.lower_train_step(self.s, batch)
        self.compiled = xla_compile.compile(lowered)
        self.compile_s = time.perf_counter() - t
        self.flops = train_step_flops(cfg, batch)
        self.batch = step.put_batch(self.s, host_batch(cfg, batch))
        self.total_steps = step.total_steps_input(self.s)
        self._samplers = {}
        # no warm-up step here: the caller first drops its host copy of the params (0.9B: 3.5 GB of 24)

    def step(self):
        import jax

        self.state, m = self.compiled(self.state, self.batch, self.total_steps)
        jax.block_until_ready(m["loss"])
        return float(m["loss"])

    def sampler(self, b: int):
        """(compile seconds, a callable timing one 10-step chunk at batch b)."""
        import jax
        import numpy as np
        from flax import nnx

        from xvla_jax import xla_compile
        from xvla_jax.models import xvla
        from xvla_jax.training import state

        graphdef = nnx.graphdef(xvla.abstract(self.cfg))
        params = state.model_params(self.s, self.state)
        obs = jax.tree.map(jax.numpy.asarray, host_batch(self.cfg, b, seed=1).observation)

        def sample(p, o, key):
            return nnx.merge(graphdef, p).sample_actions(key, o, num_steps=10)

        t = time.perf_counter()
        fn = xla_compile.compile(jax.jit(sample).lower(params, obs, jax.random.key(0)))
        compile_s = time.perf_counter() - t
        key = jax.random.key(0)
        fn(params, obs, key).block_until_ready()
        return compile_s, lambda: np.asarray(fn(params, obs, key))


class Torch:
    """The PyTorch reference: AdamW(0.9, 0.95) + clip_grad_norm_(1.0) on the same weights."""

    def __init__(self, cfg, model, batch: int):
        import torch

        self.torch, self.model, self.cfg = torch, model.train(), cfg
        self.opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.0)
        b = host_batch(cfg, batch)
        o = b.observation
        T = torch.from_numpy
        self.inputs = (T(o.images), T(o.image_mask), T(o.text_ids), T(o.proprio), T(o.domain_id), T(b.actions))
        self.step()  # warm-up

    def step(self):
        torch = self.torch
        b = self.inputs[0].shape[0]
        t = torch.remainder(torch.rand(()) + torch.arange(b) / b, 1 - 1e-5)
        noise = torch.randn_like(self.inputs[-1])
        loss = self.model.compute_loss(*self.inputs, t, noise)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
        self.opt.step()
        return float(loss)

    def sampler(self, b: int):
        torch = self.torch
        model = self.model
        o = host_batch(self.cfg, b, seed=1).observation
        T = torch.from_numpy
        args = (T(o.images), T(o.image_mask), T(o.text_ids), T(o.proprio), T(o.domain_id))
        noise = torch.randn(b, self.cfg.transformer.num_actions, self.cfg.transformer.dim_action)

        def run():
            model.eval()
            try:
                return model.sample_actions(*args, noise, num_steps=10)
            finally:
                model.train()

        run()
        return 0.0, run


def compare(
    shape: str,
    dtype: str,
    batch: int,
    rounds: int,
    steps: int,
    sample_batches,
    alternate: bool,
    remat: bool = False,
    unroll: bool = False,
) -> list[dict]:
    import jax
    import numpy as np
    import torch

    from xvla_jax.peers import torch_xvla

    # shape a's stacks are 4 layers or fewer, unrolled anyway
    over = {"transformer": {"remat": remat, "unroll_layers": unroll}} if shape == "b" else {}
    cfg = model_config(shape, dtype, **over)
    ref_cfg = model_config(shape, "float32")  # the reference runs fp32 (its CPU bf16 path is not what users run)
    model, params = torch_xvla.build(ref_cfg)
    params = jax.tree.map(np.asarray, params)
    n_params = int(sum(x.size for x in jax.tree.leaves(params)))
    weights_file = None
    if not alternate:  # 0.9B: the torch weights wait on disk while our train state is in memory
        weights_file = os.path.join(tempfile.mkdtemp(prefix="peer_speed_"), "torch_xvla.pt")
        torch.save(model.state_dict(), weights_file)
        del model
        gc.collect()
    ours = Ours(cfg, params, batch)
    del params
    gc.collect()
    ours.step()  # warm-up
    ours_flops, ours_compile = ours.flops, ours.compile_s
    sides = {"ours": ours}
    if alternate:
        sides["torch"] = Torch(ref_cfg, model, batch)
    times = {k: [] for k in ("ours", "torch")}
    cpu = {k: [0.0, 0.0] for k in ("ours", "torch")}  # process CPU seconds, wall seconds over the timed steps
    samp = {}

    def measure(name, side):
        for _ in range(steps):
            c0 = time.process_time()
            times[name].append(_timed(side.step))
            cpu[name][0] += time.process_time() - c0
            cpu[name][1] += times[name][-1]

    def measure_sampling(name, side):
        for b in sample_batches:
            c, fn = side.sampler(b)
            ts = [_timed(fn) for _ in range(max(steps, 3))]
            samp[(name, b)] = (c, _median(ts))

    peaks = {"ours": [], "torch": []}  # each side's roof, measured right before its train-step rounds
    sample_peaks = {}  # ... and before its sampling

    def sampling_with_peak(name, side):
        sample_peaks[name] = matmul_peak_flops()
        measure_sampling(name, side)

    sample_reps = max(2 * steps, 6)  # alternating sampling calls per side

    def sampling_alternating(sides):  # both sides in memory: their calls interleaved, one peak for both
        peak = matmul_peak_flops()
        for b in sample_batches:
            made = {name: side.sampler(b) for name, side in sides.items()}
            ts = alternate_timings({name: fn for name, (_, fn) in made.items()}, sample_reps)
            for name, (c, _) in made.items():
                samp[(name, b)] = (c, _median(ts[name]))
            samp[("paired", b)] = paired_ratio(ts["ours"], ts["torch"])
        sample_peaks.update(ours=peak, torch=peak)

    for _ in range(rounds):
        for name, side in sides.items():
            peaks[name].append(matmul_peak_flops())
            measure(name, side)
    if alternate:
        sampling_alternating(sides)
    else:
        sampling_with_peak("ours", ours)
        # free our state before building the torch optimizer state (0.9B: memory)
        del sides, ours.state, ours
        gc.collect()
        model = torch_xvla.XVLA(ref_cfg)
        model.load_state_dict(torch.load(weights_file))
        shutil.rmtree(os.path.dirname(weights_file), ignore_errors=True)
        tside = Torch(ref_cfg, model, batch)
        for _ in range(rounds):
            peaks["torch"].append(matmul_peak_flops())
            measure("torch", tside)
        sampling_with_peak("torch", tside)
    del model
    gc.collect()
    o, t = _median(times["ours"]), _median(times["torch"])
    peak, tpeak = _median(peaks["ours"]), _median(peaks["torch"])
    res = [
        {
            "shape": shape,
            "what": "train_step",
            "dtype": dtype,
            "batch": batch,
            "remat": bool(cfg.transformer.remat),
            "unroll_layers": bool(cfg.transformer.unroll_layers),
            "params": n_params,
            "ours_s": round(o, 4),
            "torch_s": round(t, 4),
            "ratio": round(o / t, 3),
            "ratio_load_adjusted": round(load_adjusted_ratio(o, t, peak, tpeak), 3),
            "ratio_floor": round(ours_flops / tpeak / t, 3),
            "ours_all_s": [round(x, 3) for x in times["ours"]],
            "torch_all_s": [round(x, 3) for x in times["torch"]],
            "compile_s": round(ours_compile, 1),
            "step_gflop": round(ours_flops / 1e9, 2),
            "mfu": round(ours_flops / o / peak, 3),
            "peak_gflops": round(peak / 1e9, 1),
            "peak_all_gflops": [round(x / 1e9, 1) for x in peaks["ours"]],
            "torch_peak_all_gflops": [round(x / 1e9, 1) for x in peaks["torch"]],
            "alternating": alternate,
            # cores kept busy during the steps (CPU seconds / wall seconds); os.cpu_count() is the ceiling
            "ours_cores_busy": round(cpu["ours"][0] / max(cpu["ours"][1], 1e-9), 2),
            "torch_cores_busy": round(cpu["torch"][0] / max(cpu["torch"][1], 1e-9), 2),
            "cpu_count": os.cpu_count(),
            "device": jax.devices()[0].device_kind,
            "torch_threads": torch.get_num_threads(),
        }
    ]
    for b in sample_batches:
        (c, so), (_, st) = samp[("ours", b)], samp[("torch", b)]
        res.append(
            {
                "shape": shape,
                "what": "sample_10_steps",
                "dtype": dtype,
                "batch": b,
                "ours_s": round(so, 4),
                "torch_s": round(st, 4),
                "ratio": round(so / st, 3),
                "ratio_load_adjusted": round(
                    load_adjusted_ratio(so, st, sample_peaks["ours"], sample_peaks["torch"]), 3
                ),
                "peak_gflops": round(sample_peaks["ours"] / 1e9, 1),
                "torch_peak_gflops": round(sample_peaks["torch"] / 1e9, 1),
                "compile_s": round(c, 1),
                "alternating": alternate,
            }
        )
        if alternate:
            ratio, won = samp[("paired", b)]
            res[-1].update(paired_ratio=round(ratio, 3), ours_faster_in=f"{won} of {sample_reps}")
    return res


def main():
    a = _args()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        import torch
        import transformers  # noqa: F401
    except ImportError as e:
        print(
            f"peer_speed: skipped, the PyTorch side needs the 'parity' extra (pip install -e '.[parity]'): {e}",
            file=sys.stderr,
        )
        sys.exit(0)
    import torch

    if a.threads:
        torch.set_num_threads(a.threads)
    from xvla_jax import allocator

    # both sides run in this process, so on the same allocator (the entry point's default: mimalloc)
    _emit(
        {
            "what": "matmul_peak",
            "n": 2048,
            "gflops": round(matmul_peak_flops() / 1e9, 1),
            "allocator": allocator.loaded(),
        },
        a.json,
    )
    sample_batches = [int(x) for x in a.sample_batches.split(",") if x]
    for shape in filter(None, a.shapes.split(",")):
        for dtype in filter(None, a.dtype.split(",")):
            batch = a.batch if shape == "a" else a.b_batch
            remat = a.b_remat == "on" or (a.b_remat == "auto" and batch > 1)
            for r in compare(
                shape, dtype, batch, a.rounds, a.steps, sample_batches, shape == "a", remat, a.unroll_layers
            ):
                _emit(r, a.json)


if __name__ == "__main__":
    from xvla_jax import allocator

    allocator.use_mimalloc()  # first: re-executes this command once on mimalloc (xvla_jax/allocator.py)
    main()
