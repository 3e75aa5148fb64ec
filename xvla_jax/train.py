"""Training entry point.

    python -m xvla_jax.train --config configs/demo.py --workdir /tmp/demo
    python -m xvla_jax.train --config configs/finetune.py:init=/ckpt/pretrained --workdir /tmp/ft \\
        --config.batch_size=64 --config.optimizer.freeze_steps=1000

Re-running the same command with the same workdir resumes from the latest checkpoint (params, optimizer,
step, rng and each process's data iterator), so a resumed run reproduces the uninterrupted one exactly.
`main(config, workdir)` is importable (tests, notebooks).

Order (STYLE §16): typed configs → mesh → data → state (fresh | init checkpoint | resume) → compile → loop.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import sys
import time
from typing import Any

import jax
import ml_collections
import numpy as np

from xvla_jax import checkpoint as _checkpoint
from xvla_jax import distributed as _distributed
from xvla_jax import sharding as _sharding
from xvla_jax.data import skips as _skips
from xvla_jax.models import config as _model_config
from xvla_jax.models import xvla as _xvla
from xvla_jax.training import compile_cache as _compile_cache
from xvla_jax.training import config_values as _config_values
from xvla_jax.training import fake_data as _fake_data
from xvla_jax.training import finetune as _finetune
from xvla_jax.training import metrics as _metrics
from xvla_jax.training import optimizer as _optimizer
from xvla_jax.training import startup_guard as _startup_guard
from xvla_jax.training import state as _state
from xvla_jax.training import step as _step
from xvla_jax.training import workdir_lock as _workdir_lock

log = logging.getLogger("xvla_jax.train")


def _say(msg: str) -> None:
    if _distributed.is_main_process():
        print(msg, flush=True)


# ----------------------------------------------------------------------------------------------- typed configs
def model_config(config) -> _model_config.XVLAConfig:
    return _model_config.XVLAConfig.from_dict(_plain(config.model))


def optimizer_config(config) -> _optimizer.OptimizerConfig:
    d = _plain(config.optimizer)
    if not d.get("total_steps"):
        d["total_steps"] = int(config.num_steps)
    return _optimizer.from_dict(d)


def _plain(x):
    if isinstance(x, ml_collections.ConfigDict):
        x = x.to_dict()
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_plain(v) for v in x)
    return x


def data_config(config, mcfg: _model_config.XVLAConfig, workdir: str = "."):
    """The resolved `DataConfig` (None with fake data); generates the synthetic dataset when configured."""
    if config.fake_data:
        return None
    from xvla_jax.data import config as _data_config

    d = _plain(config.data)
    d.pop("prefetch", None)
    d.pop("num_shards", None)
    syn = _plain(config.synthetic)
    own = domains_from_json(d.pop("domains_json", ""))
    if own is not None:  # the user's datasets from the command line replace the config's (and the synthetic set)
        d["domains"] = own["domains"]
        d["tokenizer_path"] = d["tokenizer_path"] or own.get("tokenizer_path", "")
        syn["dir"] = ""
    if syn.get("dir"):
        syn["dir"] = os.path.join(workdir, syn["dir"])  # a relative dir lives in the workdir
        path = os.path.join(syn["dir"], "data_config.json")
        if not os.path.exists(path):
            from xvla_jax.data import synthetic

            if _distributed.is_main_process():
                _say(f"writing the synthetic dataset to {syn['dir']} ({syn['episodes']} episodes per domain)")
                synthetic.write_synthetic(
                    syn["dir"], episodes_per_domain=int(syn["episodes"]), image_size=int(syn["image_size"])
                )
            _barrier("synthetic")
        with open(path) as f:
            gen = json.load(f)
        d["domains"] = d["domains"] or gen["domains"]
        d["tokenizer_path"] = d["tokenizer_path"] or gen["tokenizer_path"]
    if not d["domains"]:
        raise ValueError(
            "config.data.domains is empty: list DomainSpec dicts, set config.synthetic.dir, or set "
            "config.fake_data=True"
        )
    d["mixture"] = d.get("mixture") or None
    n_act = mcfg.transformer.num_actions
    if d.get("chunk_len") not in (None, n_act):  # the model predicts num_actions steps: one number, two names
        raise ValueError(
            f"config.data.chunk_len={d['chunk_len']} != model.transformer.num_actions={n_act}; set "
            f"only model.transformer.num_actions (data.chunk_len follows it)"
        )
    d.update(
        image_size=mcfg.image_size,
        text_len=mcfg.text_len,
        num_views=mcfg.num_views,
        num_domains=mcfg.transformer.num_domains,
        seed=int(config.seed),
        chunk_len=n_act,
    )
    dcfg = _data_config.DataConfig.from_dict(d)
    if not dcfg.tokenizer_path:
        dcfg = dcfg.replace(tokenizer_path=auto_tokenizer(dcfg, workdir))
    check_vocab(dcfg.tokenizer_path, mcfg)
    return dcfg


def auto_tokenizer(dcfg, workdir: str) -> str:
    """No tokenizer named: a word-level one built from the datasets' instructions, kept in `<workdir>/auto_tokenizer`."""
    from xvla_jax.data import tokenizer as _tokenizer

    out = os.path.join(workdir, "auto_tokenizer")
    if _distributed.is_main_process():
        path, n = _tokenizer.build_from_datasets(dcfg, out)
        _say(
            f"tokenizer: none named (data.tokenizer_path); using a word-level tokenizer of the datasets' "
            f"instructions ({n} tokens), stored in {path}"
        )
    _barrier("auto_tokenizer")
    return out


def check_vocab(tokenizer_path: str, mcfg) -> None:
    """Every id the tokenizer can emit must index the model's token embedding (an id past it trains on NaN)."""
    from xvla_jax.data import tokenizer as _tokenizer

    have, rows = _tokenizer.load(tokenizer_path, mcfg.text_len).vocab_size, _fake_data.vocab_size(mcfg)
    if rows is not None and have > rows:
        raise ValueError(
            f"tokenizer {tokenizer_path} has {have} tokens but the model's token embedding has {rows} "
            f"rows (model.encoder vocab_size); ids >= {rows} would be out of range: use a larger "
            f"vocab_size or a smaller tokenizer"
        )


def schedule_notice(prev_config, config, ocfg) -> str | None:
    """A start-up line when a resumed run's LR schedule differs from the one the checkpoint was trained with."""
    if not prev_config:
        return None
    prev_opt = dict(prev_config.get("optimizer") or {})
    prev_total = int(prev_opt.get("total_steps") or prev_config.get("num_steps") or 0)
    now = ocfg.schedule
    keys = ("lr", "learning_coef", "warmup_steps", "freeze_steps", "use_cosine_decay", "min_lr_ratio")
    changed = {k: (prev_opt[k], getattr(now, k)) for k in keys if k in prev_opt and prev_opt[k] != getattr(now, k)}
    cosine = now.use_cosine_decay or bool(prev_opt.get("use_cosine_decay"))  # a constant LR has no length
    if cosine and prev_total and prev_total != now.total_steps:
        changed["total_steps"] = (prev_total, now.total_steps)
    if not changed:
        return None
    what = ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changed.items())
    return (
        f"WARNING: LR schedule changed on resume ({what}): the learning rate from here on follows the new "
        f"schedule, not the one this checkpoint was trained with (set optimizer.total_steps to keep it)"
    )


def startup_skips(config, dcfg) -> dict | None:
    """Skip totals of a first pass over each dataset (`data/skips.py`), printed; loud past skips.max_share."""
    _skips.COUNTS.reset()  # the running counts of this run (one process may run main several times)
    n = int(config.skips.scan_episodes)
    if dcfg is None or n == 0 or not _distributed.is_main_process():
        return None
    report = _skips.scan(dcfg, n)
    for line in _skips.lines(report, "start-up scan of " + (f"the first {n} episodes" if n > 0 else "all episodes")):
        _say(line)
    for line in _skips.warnings(report, float(config.skips.max_share)):
        _say(line)
    return report


def report_running_skips(dcfg, watch, step: int) -> dict | None:
    """This process's skip totals so far: printed at each save (with new loud warnings), kept in the meta."""
    if dcfg is None:
        return None
    report = _skips.COUNTS.report()
    for line in [_skips.line(report, f"read so far, step {step}")] + watch.new_warnings(report):
        _say(line)
    return report


def domains_from_json(text: str) -> dict | None:
    """`config.data.domains_json`: a JSON list of DomainSpec dicts, or `{"domains": [...], "tokenizer_path": ...}`
    (the shape of a `data_config.json`), inline or as a path to a .json file; None when empty."""
    text = (text or "").strip()
    if not text:
        return None
    where = "config.data.domains_json"
    if not text.startswith(("[", "{")):
        if not os.path.isfile(text):
            raise FileNotFoundError(f"{where}={text!r}: neither inline JSON (starting with [ or {{) nor a file")
        where = f"{where} file {text}"
        with open(text) as f:
            text = f.read()
    try:
        value = json.loads(text)
    except ValueError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from None
    if isinstance(value, list):
        value = {"domains": value}
    if not isinstance(value, dict) or not isinstance(value.get("domains"), list) or not value["domains"]:
        raise ValueError(
            f"{where}: expected a non-empty list of DomainSpec dicts (name, tfds_name, data_dir, "
            f'domain_id, standardize, ...) or an object with such a "domains" list'
        )
    if not all(isinstance(x, dict) for x in value["domains"]):
        raise ValueError(f"{where}: every entry of the domains list must be a JSON object (a DomainSpec dict)")
    return value


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


# ----------------------------------------------------------------------------------------------- data
def train_iterator(config, mcfg, dcfg, local_batch: int, num_shards: int = 1):
    if dcfg is None:
        return _fake_data.FakeIterator(
            mcfg,
            local_batch,
            seed=int(config.seed),
            process_index=jax.process_index(),
            process_count=jax.process_count(),
        )
    from xvla_jax.data import pipeline, sharded

    global_batch = local_batch * jax.process_count()
    if global_batch % num_shards:
        raise ValueError(f"batch_size={global_batch} is not divisible by data.num_shards={num_shards}")
    prefetch = int(config.data.prefetch)

    def shard(s: int, n: int):
        return pipeline.make_train_iterator(
            dcfg, batch_size=global_batch // n, process_index=s, process_count=n, prefetch=prefetch
        )

    return sharded.ShardedIterator(
        shard, num_shards=num_shards, process_index=jax.process_index(), process_count=jax.process_count()
    )


def data_num_shards(config, mgr) -> int:
    """`config.data.num_shards`; 0 = the resumed checkpoint's value, else the process count."""
    n = int(config.data.num_shards)
    if n > 0:
        return n
    for step in sorted(mgr.all_steps(), reverse=True):  # newest readable: a damaged latest step is skipped
        try:
            saved = mgr.data_state(step)
        except _checkpoint.CheckpointDamagedError:
            continue
        if saved and saved.get("kind") == "sharded":
            return int(saved["num_shards"])
        break
    return jax.process_count()


def eval_iterator(config, mcfg, dcfg, local_batch: int):
    ev = config.eval
    if dcfg is None:
        it = _fake_data.FakeIterator(
            mcfg,
            local_batch,
            seed=int(config.seed) + 10_000,
            process_index=jax.process_index(),
            process_count=jax.process_count(),
        )
        return [next(it) for _ in range(int(ev.num_batches))]
    from xvla_jax.data import pipeline

    return pipeline.make_eval_iterator(
        dcfg,
        batch_size=local_batch,
        max_batches=int(ev.num_batches),
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        frames_per_episode=int(ev.frames_per_episode),
        drop_remainder=False,
    )


def probe_eval_data(config, mcfg, dcfg, local_batch: int) -> None:
    """Fails at start-up, not at the first evaluation hours later, when there is nothing to evaluate."""
    it = eval_iterator(config, mcfg, dcfg, local_batch)
    try:
        next(iter(it))
    except StopIteration:
        raise ValueError(
            "eval: no held-out samples (every held-out episode was skipped or has no moving frames, "
            "or there are none); give the domains held-out episodes (eval_fraction / eval_split) or "
            "set eval.num_batches=0"
        ) from None
    finally:
        if hasattr(it, "close"):
            it.close()


def domain_names(mcfg, dcfg) -> dict[int, str]:
    if dcfg is None:
        return {i: f"domain_{i}" for i in range(mcfg.transformer.num_domains)}
    return {d.domain_id: d.name for d in dcfg.domains}


def _to_host(x) -> np.ndarray:
    if jax.process_count() > 1 and not x.is_fully_replicated:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))


def _pad_batch(b, size: int):
    """(batch padded to `size` rows by repeating its last row, mask of the real rows): one compiled eval shape."""
    n = int(b.actions.shape[0])
    if n > size:
        raise ValueError(f"eval batch has {n} samples, more than the compiled local batch size {size}")
    pad = jax.tree.map(lambda x: np.pad(np.asarray(x), [(0, size - n)] + [(0, 0)] * (np.ndim(x) - 1), mode="edge"), b)
    return pad, np.arange(size) < n


def evaluate(
    setup, eval_fn, model_params, batches, names: dict[int, str], seed: int, *, batch_size: int | None = None
) -> dict[str, float]:
    """Mean l1 per domain of sampled chunks over the eval batches, plus "mean" (over domains).

    `batch_size` (local): a smaller last batch is padded to it and its padding masked out. Raises ValueError
    when there is nothing to evaluate (no held-out samples at all).
    """
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    rng = jax.device_put(
        np.asarray(jax.random.key_data(jax.random.key(seed)), np.uint32), _sharding.replicated(setup.mesh)
    )
    for b in batches:
        b, valid = _pad_batch(b, batch_size or int(b.actions.shape[0]))
        out = eval_fn(model_params, _step.put_batch(setup, b), rng)
        l1, dom = _to_host(out["l1"]), _to_host(out["domain_id"])
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            valid = np.asarray(multihost_utils.process_allgather(valid, tiled=True))
        for v, d, ok in zip(l1, dom, valid):
            if not ok:
                continue
            n = names.get(int(d), f"domain_{int(d)}")
            sums[n] = sums.get(n, 0.0) + float(v)
            counts[n] = counts.get(n, 0) + 1
    if not counts:
        raise ValueError(
            "evaluation has nothing to evaluate: no held-out samples (every held-out episode was "
            "skipped or has no moving frames, or there are none); give the domains more held-out "
            "episodes (eval_fraction / eval_split) or set eval.num_batches=0"
        )
    res = {n: sums[n] / counts[n] for n in sorted(sums)}
    res["mean"] = float(np.mean(list(res.values())))
    return res


# ----------------------------------------------------------------------------------------------- meta
def build_meta(config, mcfg, dcfg, workdir: str) -> dict[str, Any]:
    domains = None
    tok = None
    if dcfg is not None:
        from xvla_jax.data import pipeline

        need = any(d.normalize for d in dcfg.domains)
        stats = pipeline.domain_stats(dcfg) if need else {}
        domains = pipeline.describe(dcfg)  # id, action space, standardize(+kwargs), normalize, hz, qdur, ...
        for name, entry in domains.items():
            entry["stats"] = stats.get(name)
        tok = copy_tokenizer(dcfg.tokenizer_path, workdir)
    meta = {
        "model": mcfg.to_dict(),
        "data": dcfg.to_dict() if dcfg is not None else None,
        "domains": domains,
        "tokenizer": tok,
        "versions": _checkpoint.versions(),
        "source": "train",
        "config": json.loads(config.to_json_best_effort()),
    }
    if config.lora.enabled:
        meta["lora"] = {
            "rank": int(config.lora.rank),
            "alpha": float(config.lora.alpha),
            "adapters_only": bool(config.lora.adapters_only),
            "base": {
                "workdir": os.path.abspath(config.init.workdir) if config.init.workdir else None,
                "step": int(config.init.step),
            },
        }
    return meta


def copy_tokenizer(path: str, workdir: str) -> str | None:
    """Copy the tokenizer files to `<workdir>/assets/tokenizer`; returns that path relative to the workdir."""
    if not path:
        return None
    rel = os.path.join("assets", "tokenizer")
    dst = os.path.join(workdir, rel)
    if _distributed.is_main_process():
        os.makedirs(dst, exist_ok=True)
        src_files = [path] if os.path.isfile(path) else [os.path.join(path, f) for f in os.listdir(path)]
        for f in src_files:
            if os.path.isfile(f):
                shutil.copy2(f, os.path.join(dst, os.path.basename(f)))
    return rel


# ----------------------------------------------------------------------------------------------- state
def _split_for(config, mcfg):
    """LoRA hooks for `state.setup` / `state.create` (None, None for full training)."""
    if not config.lora.enabled:
        return None, None
    from xvla_jax.training import lora as _lora

    lcfg = _lora.LoraConfig(rank=int(config.lora.rank), alpha=float(config.lora.alpha))
    specs = _state.model_abstract(mcfg)[2]
    return _lora.make_split(lcfg, specs), lambda p: _lora.to_trainable(p, lcfg, specs, seed=int(config.seed))


def init_params(config, setup) -> tuple[Any, str]:
    """Model params: fresh, or from `config.init.workdir` (domain rows adapted); returns (params, description)."""
    fresh = _state.init_model_params(setup, int(config.seed))
    ini = config.init
    if not ini.workdir:
        return fresh, "fresh init"
    step = None if int(ini.step) < 0 else int(ini.step)
    pre, meta = _checkpoint.restore_params(ini.workdir, step)
    host = _finetune.adapt(
        jax.device_get(fresh),
        pre,
        fresh_domains=list(ini.fresh_domains),
        copy_domains={int(k): int(v) for k, v in dict(ini.copy_domains).items()},
        where=f"init checkpoint {ini.workdir} step {meta.get('step')}",
    )
    return jax.device_put(host, setup.model_param_shardings), f"init from {ini.workdir} step {meta.get('step')}"


def train_state_item(state: _state.TrainState, lora: bool) -> dict:
    item = {"step": state.step, "rng": state.rng, "opt_state": state.opt_state}
    if lora:
        item["trainable"] = state.params
    if state.ema:  # the `params` item holds the EMA (what eval/serving use); the optimizer's weights live here
        item["online_params"] = state.params
    return item


def params_item(config, setup, state):
    if setup.ema_decay:
        return state.ema
    if not config.lora.enabled:
        return state.params
    if config.lora.adapters_only:
        from xvla_jax.training import lora as _lora

        return _lora.adapter_params(state.params)
    return _state.model_params(setup, state)


def _abstract_params_item(config, setup):
    if not config.lora.enabled:
        return setup.abstract.params
    if config.lora.adapters_only:
        from xvla_jax.training import lora as _lora

        return _lora.adapter_params(setup.abstract.params)
    return jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
        setup.model_param_shapes,
        setup.model_param_shardings,
    )


# ----------------------------------------------------------------------------------------------- main
class _Preempted:
    """SIGTERM → finish the current step, save, exit (preemption)."""

    def __init__(self):
        self.flag = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _handle(self, signum, frame):
        del signum, frame
        self.flag = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


def _stop_requested(flag: bool, step: int, log_every: int) -> bool:
    """SIGTERM seen here (one process), or by any process (several: agreed at log steps, so all save together)."""
    if jax.process_count() == 1:
        return flag
    if step % log_every:
        return False
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag], np.bool_))))


def main(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
    """Train (or resume) in `workdir`; returns {"step", "train": last logged metrics, "eval": last eval}.

    Holds the workdir lock (`training/workdir_lock.py`) for the whole run. SIGTERM before the loop starts
    returns at once with `"interrupted": True` (nothing trained, nothing lost); in the loop it saves and stops.
    """
    with _startup_guard.StartupGuard() as guard:  # first: SIGTERM during set-up, restore or compile exits cleanly
        try:
            _config_values.check(config)
            info = _distributed.initialize()  # before any JAX computation; a no-op for one process
            workdir = os.path.abspath(workdir)
            os.makedirs(workdir, exist_ok=True)
            lock = _workdir_lock.acquire_for_run(workdir, say=_say)
            try:
                return _train(config, workdir, info, guard)
            finally:
                if lock is not None:
                    lock.release()
        except _startup_guard.StartupInterrupted:
            latest = _checkpoint.latest_step(workdir) if os.path.isdir(workdir) else None
            kept = f"the newest checkpoint is still step {latest}" if latest is not None else "no checkpoint yet"
            _say(f"SIGTERM during start-up, before training began: exiting; nothing was lost ({kept})")
            return {"step": latest or 0, "train": {}, "eval": {}, "interrupted": True}


def _train(config: ml_collections.ConfigDict, workdir: str, info, guard) -> dict[str, Any]:
    mcfg = model_config(config)
    ocfg = optimizer_config(config)
    rules = [tuple(r) for r in config.sharding_rules]
    act_rules = [tuple(r) for r in config.activation_rules]

    # -- mesh --
    n_dev = int(config.mesh_devices)
    if n_dev and jax.process_count() > 1:
        raise ValueError("config.mesh_devices is for single-process runs; leave it 0 with several processes")
    mesh = _sharding.make_mesh([tuple(a) for a in config.mesh], devices=jax.devices()[:n_dev] if n_dev else None)
    batch_size = int(config.batch_size)
    _sharding.check_batch_size(batch_size, mesh, rules)
    if batch_size % jax.process_count():
        raise ValueError(f"batch_size={batch_size} is not divisible by process_count={jax.process_count()}")
    local_batch = batch_size // jax.process_count()
    eval_bs = int(config.eval.batch_size)
    if int(config.eval.num_batches) > 0:
        _sharding.check_batch_size(eval_bs, mesh, rules, what="eval.batch_size")
    _say(f"{info.describe()}; platform {jax.devices()[0].platform}; mesh: {dict(mesh.shape)}")
    cache_dir = _compile_cache.enable(str(config.compile_cache), workdir, say=_say)
    _say(f"compile cache: {cache_dir} (--config.compile_cache=off to disable)" if cache_dir else "compile cache: off")

    # -- data --
    dcfg = data_config(config, mcfg, workdir)
    if dcfg is None:
        _say("data: fake batches (config.fake_data)")
    else:
        from xvla_jax.data import pipeline

        w = pipeline.mixture_weights(dcfg)
        _say("data mixture: " + ", ".join(f"{d.name} (id {d.domain_id}) {w[d.name]:.3f}" for d in dcfg.domains))
    skip_scan = startup_skips(config, dcfg)
    mgr = _checkpoint.Manager(
        workdir,
        keep=int(config.checkpoint.keep) or None,
        keep_period=int(config.checkpoint.keep_period) or None,
        async_save=bool(config.checkpoint.async_save),
    )
    num_shards = data_num_shards(config, mgr) if dcfg is not None else 1
    if dcfg is not None:
        _say(f"data shards: {num_shards} ({num_shards // jax.process_count()} per process)")
    it = train_iterator(config, mcfg, dcfg, local_batch, num_shards)
    if dcfg is not None and int(config.eval.num_batches) > 0:
        probe_eval_data(config, mcfg, dcfg, eval_bs // jax.process_count())
    names = domain_names(mcfg, dcfg)

    # -- state --
    split, to_trainable = _split_for(config, mcfg)
    setup = _state.setup(
        mcfg,
        ocfg,
        mesh,
        rules,
        activation_rules=act_rules,
        min_bytes=int(config.sharding_min_bytes),
        replicate=list(config.sharding_replicate),
        split=split,
        ema_decay=float(config.ema.decay),
    )
    counts = _xvla.param_counts(_xvla.abstract(mcfg), depth=2)
    _say(
        f"params: {counts['total']:,} total; "
        + ", ".join(
            f"{k} {v:,}"
            for k, v in counts.items()
            if k != "total"
            and k.count(".") <= 1
            and k.startswith(("encoder", "transformer"))
            and (k.count(".") == 0 or k.startswith("transformer."))
        )
    )
    trainable = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(setup.abstract.params))
    if trainable != counts["total"]:
        _say(f"trainable params: {trainable:,}")
    for line in _sharding.report(setup.model_param_shapes, setup.model_param_shardings):
        _say(line)
    _say(f"workdir: {workdir}")

    meta = build_meta(config, mcfg, dcfg, workdir)
    meta["data_skips"] = {"scan": skip_scan}
    latest = mgr.latest_step()
    lora = bool(config.lora.enabled)
    if latest is not None:
        # Resume: params + optimizer + step + rng + this process's data iterator, into this run's shardings,
        # from the newest step that restores completely (damaged newer steps are moved aside, never deleted).
        ab_ts = train_state_item(setup.abstract, lora)
        latest, params, ts, _, damaged = mgr.restore_newest(
            abstract_params=_abstract_params_item(config, setup), abstract_train_state=ab_ts, data_iter=it
        )
        _set_aside_damaged(mgr, damaged, latest)
        if lora:
            frozen_params, _ = init_params(config, setup)
            _, frozen = to_trainable(frozen_params)
            state = _state.TrainState(
                step=ts["step"],
                params=ts["trainable"],
                opt_state=ts["opt_state"],
                rng=ts["rng"],
                frozen=jax.device_put(frozen, setup.shardings.frozen),
            )
        else:
            ema, params = (params, ts["online_params"]) if setup.ema_decay else ({}, params)
            state = _state.TrainState(step=ts["step"], params=params, opt_state=ts["opt_state"], rng=ts["rng"], ema=ema)
        _say(f"resumed from {mgr.directory}/{latest}")
        try:
            notice = schedule_notice(mgr.meta(latest).get("config"), config, ocfg)
        except Exception:
            notice = None
        if notice:
            _say(notice)
    else:
        params, how = init_params(config, setup)
        state = _state.create(setup, params, int(config.seed), to_trainable=to_trainable)
        _say(f"start: {how}")
    start = int(jax.device_get(state.step))

    # -- compile --
    t0 = time.time()
    train_fn = _step.compile_train_step(setup, batch_size)
    _say(f"train step compiled in {time.time() - t0:.1f}s")
    eval_fn = None
    ev = config.eval
    do_eval = int(ev.num_batches) > 0

    def run_eval(step: int) -> dict[str, float]:
        nonlocal eval_fn
        if eval_fn is None:
            eval_fn = _step.compile_eval_step(setup, eval_bs, num_steps=int(ev.num_steps))
        res = evaluate(
            setup,
            eval_fn,
            _state.model_params(setup, state),
            eval_iterator(config, mcfg, dcfg, eval_bs // jax.process_count()),
            names,
            int(config.seed),
            batch_size=eval_bs // jax.process_count(),
        )
        _say(f"eval step {step}: l1 " + ", ".join(f"{k} {v:.4f}" for k, v in res.items()))
        writer.scalars(step, res, prefix="eval/l1/")
        return res

    # -- loop --
    guard.disarm()  # from here SIGTERM saves and stops (`_Preempted`), never interrupts a save
    skip_watch = _skips.Watch(float(config.skips.max_share))
    writer = _metrics.Writer(
        os.path.join(workdir, "tb"), enabled=bool(config.tensorboard), jsonl=os.path.join(workdir, "metrics.jsonl")
    )
    acc = _metrics.Accumulator()
    num_steps = int(config.num_steps)
    log_every = max(int(config.log_every), 1)
    ck_every = int(config.checkpoint.every)
    ev_every = int(ev.every)
    last_train: dict[str, float] = {}
    last_eval: dict[str, float] = {}
    pbar = None
    if bool(config.progress_bar) and _distributed.is_main_process():
        from tqdm import tqdm

        pbar = tqdm(total=num_steps, initial=start, desc="train", dynamic_ncols=True, file=sys.stderr)
    data_wait = 0.0
    t_log, n_log = time.time(), 0
    step = start
    try:
        if do_eval and ev_every and start == 0:
            last_eval = run_eval(0)  # the baseline the validation curve starts from
        with _Preempted() as preempt:
            while step < num_steps:
                t_data = time.time()
                batch = _step.put_batch(setup, next(it))
                data_wait += time.time() - t_data
                state, m = train_fn(state, batch)
                step += 1
                n_log += 1
                acc.add(step, m)
                stop = _stop_requested(preempt.flag, step, log_every)
                final = step == num_steps or stop
                save_now = final or (ck_every and step % ck_every == 0)
                if step % log_every == 0 or save_now:
                    vals = acc.flush()  # raises NonFiniteError before anything of this window is saved
                    dt = max(time.time() - t_log, 1e-9)
                    vals.update(
                        {
                            "steps_per_s": n_log / dt,
                            "samples_per_s": n_log * batch_size / dt,
                            "data_wait_s": data_wait / n_log,
                        }
                    )
                    writer.scalars(step, vals, prefix="train/")
                    if dcfg is not None:
                        writer.scalars(step, _skips.scalars(_skips.COUNTS.report()), prefix="data/skips/")
                    last_train = vals
                    if pbar is not None:
                        pbar.set_postfix(loss=f"{vals['loss']:.4f}", steps_s=f"{vals['steps_per_s']:.2f}")
                        pbar.update(n_log)
                    t_log, n_log, data_wait = time.time(), 0, 0.0
                if save_now:
                    running = report_running_skips(dcfg, skip_watch, step)
                    mgr.save(
                        step,
                        params=params_item(config, setup, state),
                        train_state=train_state_item(state, lora),
                        data_iter=it,
                        meta=dict(meta, data_skips=dict(meta["data_skips"], running=running)),
                    )
                if do_eval and not stop and ((ev_every and step % ev_every == 0) or step == num_steps):
                    last_eval = run_eval(step)
                if stop:
                    _say(f"SIGTERM: saved step {step}, exiting")
                    break
    finally:
        if pbar is not None:
            pbar.close()
        mgr.close()  # waits for in-flight (good) saves
        writer.close()
        if hasattr(it, "close"):
            it.close()
    return {"step": step, "train": last_train, "eval": last_eval}


def _set_aside_damaged(mgr, damaged, restored: int) -> None:
    """Warn about each damaged step newer than `restored` and move it out of the way of this run's saves."""
    if not damaged:
        return
    for e in damaged:
        _say(f"WARNING: {e}; resuming from step {restored} instead")
    if _distributed.is_main_process():
        moved = mgr.set_aside([e.step for e in damaged])
        _say(f"WARNING: damaged step(s) kept for inspection in {os.path.dirname(moved[0])} (not deleted)")
    _barrier("set_aside_damaged")
    mgr.reload()


def _cli(argv):
    del argv
    from absl import flags
    from absl import logging as absl_logging

    from xvla_jax import user_errors

    absl_logging.set_verbosity(absl_logging.WARNING)  # Orbax logs every save step at INFO

    cfg = flags.FLAGS.config
    workdir = flags.FLAGS.workdir
    user_errors.run(lambda: main(cfg, workdir), prog="xvla_jax.train", debug=flags.FLAGS.debug)


def _parse_flags(argv):
    """absl flag parsing, with a bad flag or config file reported as one line and exit code 2."""
    from absl import flags

    from xvla_jax import user_errors

    try:
        return flags.FLAGS(argv)
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError) as e:  # ml_collections: an unknown key
        if user_errors.debug_enabled("--debug" in argv):  # is an AttributeError, a bad value a TypeError
            raise
        what = (
            ""
            if isinstance(e, flags.Error)
            else (
                f"a --config.* override does not fit the config ({type(e).__name__}: {user_errors.message(e)}); every "
                f"key is listed in configs/common.py; "
            )
        )
        print(
            user_errors.report(ValueError(what or str(e)), "xvla_jax.train").rstrip("; "), file=sys.stderr, flush=True
        )
        sys.exit(user_errors.EXIT_USER_ERROR)


if __name__ == "__main__":
    # Config files outside the repo `from configs import common` too: put the checkout's root on the path.
    _root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if os.path.isdir(os.path.join(_root, "configs")) and _root not in sys.path:
        sys.path.insert(0, _root)

    from absl import app, flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file(
        "config", None, "experiment config file (configs/<name>.py[:<arg>])", lock_config=True
    )
    flags.DEFINE_string("workdir", None, "run directory: checkpoints, TensorBoard, assets")
    flags.DEFINE_bool(
        "debug", False, "show the full traceback of configuration / data / checkpoint errors (also XVLA_DEBUG=1)"
    )
    flags.mark_flags_as_required(["config", "workdir"])
    app.run(_cli, flags_parser=_parse_flags)
